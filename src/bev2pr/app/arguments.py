"""What the argparse commands share: value types that name the bad value, and one-line errors."""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys

from bev2pr.errors import Bev2prError


def image_size(text: str) -> tuple[int, int]:
    """argparse type: ``WIDTHxHEIGHT`` in positive pixels → ``(width, height)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT in pixels, e.g. 800x450; got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT with positive sides, e.g. 800x450; got {text!r}")
    return w, h


def int_in(low: int, high: int | None = None):
    """argparse type: an integer in ``[low, high]`` (argparse prefixes the flag's name to the message)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v < low or (high is not None and v > high):
            raise argparse.ArgumentTypeError(f"must be ≥ {low}, got {v}" if high is None
                                             else f"must lie in [{low}, {high}], got {v}")
        return v

    return parse


def float_in(low: float, high: float | None = None, low_open: bool = False, high_open: bool = False):
    """argparse type: a finite number in the interval ``low … high`` (open or closed ends)."""
    if high is None:
        want = f"be {'>' if low_open else '≥'} {low:g}"
    else:
        want = f"lie in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        bad_low = v <= low if low_open else v < low
        bad_high = high is not None and (v >= high if high_open else v > high)
        if bad_low or bad_high:
            raise argparse.ArgumentTypeError(f"must {want}, got {text}")
        return v

    return parse


def check_device(device: str | None) -> None:
    """Refuse a ``--device`` this machine lacks before any work, by the flag's name
    (:func:`bev2pr.app.describe.resolve_device`; imported here only when one is given: ``--help`` loads no torch)."""
    if device is not None:
        from bev2pr.app.describe import resolve_device

        resolve_device(device, "--device")


#: Set (to anything but ``0`` or empty) to see the full traceback of an error instead of its one line.
TRACEBACK_ENV = "BEV2PR_TRACEBACK"


@contextlib.contextmanager
def one_line_errors(command: str, code: int = 1):
    """Turn a :class:`~bev2pr.errors.Bev2prError` or ``OSError`` inside into one line on stderr, ``bev2pr COMMAND:
    what is wrong``, and exit status ``code`` (1 for the argparse commands, 2 for the Lightning ones);
    ``BEV2PR_TRACEBACK=1`` lets the error through with its traceback."""
    try:
        yield
    except (Bev2prError, OSError) as err:
        if os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
            raise
        if code == 1:
            raise SystemExit(f"bev2pr {command}: {oserror_line(err)}") from None
        print(f"bev2pr {command}: {oserror_line(err)}", file=sys.stderr)
        raise SystemExit(code) from None


def oserror_line(err: Exception) -> str:
    """One line for an error; OS errors say which path and why (``Permission denied: 'data/x'``)."""
    if isinstance(err, OSError) and not isinstance(err, FileExistsError) and err.strerror:
        return f"{err.strerror}: {err.filename}" if err.filename is not None else err.strerror
    return str(err)
