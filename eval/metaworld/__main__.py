import sys

from eval.metaworld import main

sys.exit(main())
