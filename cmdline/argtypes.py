"""argparse `type=` checkers for the numeric flags of every command line.

A count of 0 or -1 where one is needed, a NaN learning rate or a negative seed is refused by
argparse itself, with its one-line usage error naming the flag ("argument --episodes: must
be an integer >= 1, got '0'") and exit status 2, before any work starts.
"""

from __future__ import annotations

import argparse
import math


def int_at_least(low: int):
    """An integer >= `low`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
        return value

    parse.__name__ = f"integer >= {low}"  # what argparse calls the type in its own messages
    return parse


def float_in(low: float, high: float = math.inf, *, low_open: bool = False, high_open: bool = False):
    """A finite float in [low, high] (`low_open` / `high_open`: the ends excluded)."""
    lo, hi = ("(" if low_open else "["), (")" if high_open or math.isinf(high) else "]")
    span = f"in {lo}{low:g}, {high:g}{hi}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number {span}, got {text!r}") from None
        ok = math.isfinite(value) and (value > low if low_open else value >= low)
        ok = ok and (value < high if high_open else value <= high)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be a number {span}, got {text!r}")
        return value

    parse.__name__ = f"number {span}"
    return parse


positive_float = float_in(0.0, low_open=True)
nonnegative_float = float_in(0.0)
