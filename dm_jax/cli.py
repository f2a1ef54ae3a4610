"""What every command-line entry point of the project shares in its --help.

    ap = argparse.ArgumentParser(
        prog="python -m envs.maze.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m envs.maze.collect --preset tiny --out data/maze-tiny"),
    )

The raw formatter keeps the examples one per line (argparse would otherwise join them into
one paragraph). The progress flag is dm_jax.progress.add_progress_argument.
"""

from __future__ import annotations


def examples(*commands: str) -> str:
    """An argparse epilog listing example commands, one per line."""
    if not commands:
        raise ValueError("examples() needs at least one command")
    head = "example:" if len(commands) == 1 else "examples:"
    return "\n".join([head, *(f"  {c}" for c in commands)])
