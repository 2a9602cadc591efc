"""Progress of long work: a tqdm bar on a terminal, plain lines in a log file.

A bar redraws itself many times a second; written to a file (``make demo > log 2>&1``, CI, a cluster's job log)
each redraw stays, joined by carriage returns into one enormous line. :func:`progress_bar` gives tqdm's bar when
both stdout and stderr are terminals, else a :class:`LineProgress` that writes one plain line every tenth of the
work (and at the end) with the figures the bar shows. ``BEV2PR_PROGRESS=bar`` or ``=lines`` forces either.
"""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

#: ``bar`` or ``lines`` to choose the kind of progress output whatever the streams are; unset (or ``auto``):
#: a bar on a terminal, lines otherwise.
PROGRESS_ENV = "BEV2PR_PROGRESS"
PROGRESS_MODES = ("auto", "bar", "lines")


def on_terminal() -> bool:
    """Whether progress is drawn as a bar: stdout and stderr both terminals, unless :data:`PROGRESS_ENV` says."""
    mode = os.environ.get(PROGRESS_ENV, "auto").strip().lower() or "auto"
    if mode not in PROGRESS_MODES:
        from bev2pr.errors import Bev2prError

        raise Bev2prError(f"{PROGRESS_ENV}={os.environ[PROGRESS_ENV]!r}: valid values are {', '.join(PROGRESS_MODES)}")
    if mode != "auto":
        return mode == "bar"
    return all(getattr(s, "isatty", lambda: False)() for s in (sys.stdout, sys.stderr))


def clock(seconds: float) -> str:
    """``1:02:03`` or ``02:03``, as tqdm writes elapsed and remaining time."""
    s = int(round(max(seconds, 0.0)))
    h, m = divmod(s // 60, 60)
    return f"{h}:{m:02d}:{s % 60:02d}" if h else f"{m:02d}:{s % 60:02d}"


class LineProgress:
    """The part of tqdm's interface that bev2pr uses (``update``, ``set_postfix_str``, ``close``, iteration, a
    context manager), writing plain lines:
    ``bev2pr synth: rendering: 48/480 img (10%), 00:12 elapsed, 01:48 left, 4.0 img/s``.

    A line is written each time another ``every`` of ``total`` is done and at :meth:`close`; without a total, every
    ``interval`` seconds.

    Args:
        iterable: what to iterate over (optional, as for tqdm).
        total: the amount of work (default ``len(iterable)`` where it has one).
        desc: what is done; begins each line.
        unit: the unit of the counts.
        disable: write nothing.
        every: the share of ``total`` between lines, in (0, 1].
        interval: seconds between lines when there is no total.
        file: where to write (default stderr, as tqdm).
    """

    def __init__(self, iterable: Iterable | None = None, total: int | float | None = None, desc: str = "",
                 unit: str = "it", disable: bool = False, every: float = 0.1, interval: float = 60.0,
                 file: IO[str] | None = None, **_: Any) -> None:
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.disable, self.every, self.interval = disable, every, interval
        self.file = file
        self.n = 0
        self.postfix = ""
        self._start = self._last_time = time.monotonic()
        self._last_step = 0  # the last multiple of `every` written
        self._written_at: float | None = None  # the count of the last line

    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError("LineProgress without an iterable is not iterable")
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_postfix_str(self, text: str = "", refresh: bool = True) -> None:
        """Figures written after the counts (a loss, a metric)."""
        self.postfix = str(text)

    def set_description(self, desc: str = "", refresh: bool = True) -> None:
        """What is done, at the start of the next lines."""
        self.desc = str(desc)

    def update(self, n: int | float = 1) -> None:
        """``n`` more done; write a line when that completes another :attr:`every` of the total."""
        self.n += n
        if self.disable:
            return
        now = time.monotonic()
        if self.total:
            step = int(min(self.n, self.total) / self.total / self.every + 1e-9)
            if step > self._last_step:
                self._last_step = step
                self.write_line()
        elif now - self._last_time >= self.interval:
            self.write_line()

    def line(self) -> str:
        """The line for the work done so far."""
        elapsed = time.monotonic() - self._start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        count = f"{self.n:g}/{self.total:g} {self.unit}" if self.total else f"{self.n:g} {self.unit}"
        parts = [f"{count} ({100 * self.n / self.total:.0f}%)" if self.total else count, f"{clock(elapsed)} elapsed"]
        if self.total and 0 < self.n < self.total and rate > 0:
            parts.append(f"{clock((self.total - self.n) / rate)} left")
        if rate > 0:
            parts.append(f"{rate:.2f} {self.unit}/s" if rate >= 1 else f"{1 / rate:.2f} s/{self.unit}")
        if self.postfix:
            parts.append(self.postfix)
        return f"{self.desc}: " * bool(self.desc) + ", ".join(parts)

    def write_line(self) -> None:
        """Write :meth:`line` now."""
        if self.disable:
            return
        print(self.line(), file=self.file or sys.stderr, flush=True)
        self._last_time, self._written_at = time.monotonic(), self.n

    def close(self) -> None:
        """Write the final line (once), unless nothing was done or it was written already."""
        if not self.disable and self.n and self._written_at != self.n:
            self.write_line()
        self.disable = True


def progress_bar(iterable: Iterable | None = None, **kwargs: Any):
    """tqdm's bar (``tqdm.auto.tqdm(iterable, **kwargs)``) when :func:`on_terminal`, else a :class:`LineProgress`
    with the same arguments (``total``, ``desc``, ``unit``, ``disable``; others tqdm-only)."""
    if on_terminal():
        from tqdm.auto import tqdm

        return tqdm(iterable, **kwargs)
    return LineProgress(iterable, **kwargs)


def stage_line(text: str, file: IO[str] | None = None) -> None:
    """One line saying which stage of a long job begins (``bev2pr synth: rendering 480 images``); written only
    when progress is written as lines (a bar shows the stage itself)."""
    if not on_terminal():
        print(text, file=file or sys.stderr, flush=True)


__all__ = ["PROGRESS_ENV", "LineProgress", "clock", "on_terminal", "progress_bar", "stage_line"]
