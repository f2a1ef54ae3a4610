import sys

from eval.metaworld.cli import main

sys.exit(main())
