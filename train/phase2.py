"""`python -m train.phase2 --help`: see train/cli.py."""

from train.cli import main

if __name__ == "__main__":
    main(2)
