"""Warnings attributed to the caller's code, not to a line inside bev2pr."""
from __future__ import annotations

import contextlib
import sys
import warnings
from pathlib import Path

_SKIP = (str(Path(__file__).resolve().parents[1]), str(Path(contextlib.__file__).resolve().parent / "contextlib"))


def warn(message: str, category: type[Warning] = UserWarning) -> None:
    """``warnings.warn`` with the stack level of the first frame outside bev2pr (and contextlib)."""
    level, frame = 1, sys._getframe(1)
    while frame is not None and str(Path(frame.f_code.co_filename).resolve()).startswith(_SKIP):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level + 1)
