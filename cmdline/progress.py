"""Progress reporting that every CLI shares: one flag, one bar, log-friendly when redirected.

    from cmdline.progress import add_progress_argument, progress_bar

    add_progress_argument(parser)                        # --no-progress, the same everywhere
    with progress_bar(total=1000, desc="episodes", enabled=not args.no_progress) as bar:
        bar.update(1)
        bar.set_postfix(loss=0.25)

On a terminal this is tqdm's bar (carriage-return redraws). Where the bar's stream (stderr)
is a file or a pipe, a redrawn bar would write thousands of carriage-return updates into the
log, so a `LineProgress` prints one plain line instead each time another `every_percent` of
the total is done or `every_seconds` have passed since the last line, and a last line when
it closes:

    episodes: 300/1000 (30%), 41.2 s, 7.28/s, ETA 96.2 s, loss=0.25
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import IO, Any

EVERY_PERCENT = 10.0
EVERY_SECONDS = 60.0
NO_PROGRESS_HELP = "no progress bar or progress lines (errors and summaries are still printed)"


def add_progress_argument(parser: argparse.ArgumentParser) -> None:
    """`--no-progress` (dest no_progress), with the same meaning and help in every CLI."""
    parser.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def progress_bar(
    total: int | None = None,
    *,
    desc: str = "",
    enabled: bool = True,
    initial: int = 0,
    stream: IO[str] | None = None,
    every_percent: float = EVERY_PERCENT,
    every_seconds: float = EVERY_SECONDS,
):
    """A progress reporter with tqdm's update / set_postfix / close API (and `with`): tqdm's
    bar when `stream` (default stderr) is a terminal, else a LineProgress; a silent one when
    not `enabled`."""
    stream = sys.stderr if stream is None else stream
    if enabled and _is_terminal(stream):
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, file=stream, dynamic_ncols=True)
    return LineProgress(
        total,
        desc=desc,
        initial=initial,
        stream=stream,
        every_percent=every_percent,
        every_seconds=every_seconds,
        enabled=enabled,
    )


def _seconds(s: float) -> str:
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


class LineProgress:
    """Plain progress lines for logs (see the module doc). `total` None: lines by time only."""

    def __init__(
        self,
        total: int | None = None,
        *,
        desc: str = "",
        initial: int = 0,
        stream: IO[str] | None = None,
        every_percent: float = EVERY_PERCENT,
        every_seconds: float = EVERY_SECONDS,
        enabled: bool = True,
        clock=time.monotonic,
    ):
        if every_percent <= 0 or every_seconds <= 0:
            raise ValueError(f"every_percent and every_seconds must be > 0, got {every_percent}, {every_seconds}")
        self.total, self.desc, self.n = total, desc, initial
        self.stream = sys.stderr if stream is None else stream
        self.every_percent, self.every_seconds, self.enabled = every_percent, every_seconds, enabled
        self._clock = clock
        self._start = self._last_time = clock()
        self._initial = initial
        self._last_n = initial
        self._next_percent = self._percent_step_after(initial)
        self._postfix = ""
        self.closed = False

    def _percent(self, n: int) -> float | None:
        return 100.0 * n / self.total if self.total else None

    def _percent_step_after(self, n: int) -> float:
        """The next multiple of every_percent above n's percentage."""
        p = self._percent(n)
        if p is None:
            return float("inf")
        return (int(p // self.every_percent) + 1) * self.every_percent

    def update(self, n: int = 1) -> None:
        self.n += n
        now = self._clock()
        p = self._percent(self.n)
        if (p is not None and p >= self._next_percent) or now - self._last_time >= self.every_seconds:
            self._emit(now)

    def set_postfix(self, ordered_dict: dict | None = None, refresh: bool = True, **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self._postfix = s

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def line(self, now: float | None = None) -> str:
        """The progress line as it stands (what the next emitted line would say)."""
        now = self._clock() if now is None else now
        elapsed = now - self._start
        done = self.n - self._initial
        rate = done / elapsed if elapsed > 0 else None
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        parts = [f"{self.desc}: {count}" if self.desc else count]
        if self.total:
            parts[0] += f" ({self._percent(self.n):.0f}%)"
        parts.append(_seconds(elapsed))
        if rate:
            parts.append(f"{rate:.3g}/s")
            if self.total and self.n < self.total:
                parts.append(f"ETA {_seconds((self.total - self.n) / rate)}")
        if self._postfix:
            parts.append(self._postfix)
        return ", ".join(parts)

    def _emit(self, now: float) -> None:
        if self.enabled:
            print(self.line(now), file=self.stream, flush=True)
        self._last_time, self._last_n = now, self.n
        self._next_percent = self._percent_step_after(self.n)

    def close(self) -> None:
        """A last line with the final count, unless the last one already said it."""
        if self.closed:
            return
        self.closed = True
        if self.n != self._last_n:
            self._emit(self._clock())

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
