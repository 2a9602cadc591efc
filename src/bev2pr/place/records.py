"""The rows of a place database: the ``places.npy`` record array, and descriptor blocks (the memory-mapped file and
the arrays added since) read as rows (see :mod:`bev2pr.place.database`)."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bev2pr.place.errors import PlaceDatabaseError

STRING_FIELDS = ("token", "scene", "location", "image")
NUMERIC_FIELDS = (("x", "<f8"), ("y", "<f8"), ("heading_deg", "<f8"), ("timestamp", "<i8"), ("source", "<i4"))
FIELD_ORDER = ("token", "x", "y", "heading_deg", "scene", "location", "timestamp", "image", "source")


def encode_strings(values: Sequence | np.ndarray | None, n: int, name: str) -> np.ndarray:
    """``(n,)`` bytes of one string field of the places added (``values`` ``None``: empty strings)."""
    if values is None:
        return np.zeros(n, "S1")
    arr = np.asarray(values)
    if arr.shape != (n,):
        raise PlaceDatabaseError(f"{name} must hold one value per descriptor: {n} descriptors, got shape {arr.shape}")
    if arr.dtype.kind == "S":
        return arr
    return np.array([str(v).encode() for v in arr.tolist()], dtype="S") if n else np.zeros(0, "S1")


def places_dtype(widths: dict[str, int]) -> np.dtype:
    """The structured dtype of ``places.npy`` with string fields of the given byte ``widths``."""
    kinds = dict(NUMERIC_FIELDS)
    return np.dtype([(f, f"S{max(1, widths.get(f, 1))}" if f in STRING_FIELDS else kinds[f]) for f in FIELD_ORDER])


def concat_places(parts: Sequence[np.ndarray]) -> np.ndarray:
    """Structured place arrays of possibly different string widths, one after the other."""
    widths = {f: max((p.dtype[f].itemsize for p in parts), default=1) for f in STRING_FIELDS}
    out = np.zeros(sum(len(p) for p in parts), places_dtype(widths))
    at = 0
    for p in parts:
        for f in FIELD_ORDER:
            out[f][at:at + len(p)] = p[f]
        at += len(p)
    return out


def as_float32_rows(descriptors, dim: int | None, what: str) -> np.ndarray:
    """``descriptors`` as a C-contiguous ``(N, D)`` float32 array (``D = dim`` when given), or one error naming
    ``what``."""
    arr = descriptors if isinstance(descriptors, np.memmap) else np.asarray(descriptors)
    if arr.ndim != 2:
        raise PlaceDatabaseError(f"{what} must be an (N, D) array, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise PlaceDatabaseError(f"{what} must be floating point (float32), got {arr.dtype}")
    if dim is not None and arr.shape[1] != dim:
        raise PlaceDatabaseError(f"{what} are {arr.shape[1]}-d but the database holds {dim}-d descriptors")
    if arr.dtype != np.float32 or not arr.flags.c_contiguous:
        arr = np.ascontiguousarray(arr, dtype=np.float32)
    return arr


def block_rows(parts: Sequence[np.ndarray], start: int, stop: int, dim: int) -> np.ndarray:
    """``(stop − start, dim)`` descriptors of consecutive rows of the blocks ``parts`` (a view when they lie in
    one block)."""
    out, at = [], 0
    for p in parts:
        lo, hi = max(start - at, 0), min(stop - at, len(p))
        if lo < hi:
            out.append(p[lo:hi])
        at += len(p)
    if len(out) == 1:
        return np.ascontiguousarray(out[0])
    return np.concatenate(out) if out else np.zeros((0, dim), np.float32)


def gather_rows(parts: Sequence[np.ndarray], ids: np.ndarray, dim: int) -> np.ndarray:
    """``(len(ids), dim)`` descriptors of any rows (``ids`` ≥ 0) of the blocks ``parts``."""
    out = np.empty((len(ids), dim), np.float32)
    at = 0
    for p in parts:
        sel = (ids >= at) & (ids < at + len(p))
        if sel.any():
            local = ids[sel] - at
            order = np.argsort(local, kind="stable")  # sorted reads of a memory map
            out[np.nonzero(sel)[0][order]] = p[local[order]]
        at += len(p)
    return out
