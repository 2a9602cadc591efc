"""Atomic writes: nothing half-written is ever left where a reader looks."""
from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np


@contextmanager
def atomic_directory(out: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling folder of ``out``; on success it replaces ``out`` in one rename.

    On any exception (interruptions included) the temporary folder is removed and ``out`` is untouched.
    """
    out = Path(out).absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, trash / "old")
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary sibling of ``path`` and rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_image_atomic(path: Path, image: np.ndarray, params: list[int] | None = None) -> bool:
    """Encode ``image`` (BGR or gray uint8) by the suffix of ``path`` and rename it into place.

    Returns False, with a warning, when the file cannot be written (full disk, read-only cache): callers
    that only cache go on without the cache.
    """
    ok, buf = cv2.imencode(path.suffix, image, params or [])
    if not ok:
        raise ValueError(f"cannot encode an image of shape {image.shape} as {path.suffix}")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(buf.tobytes())
        os.replace(tmp, path)
    except OSError as err:
        warnings.warn(f"could not write {path}: {err}; continuing without caching it", RuntimeWarning, stacklevel=2)
        tmp.unlink(missing_ok=True)
        return False
    return True
