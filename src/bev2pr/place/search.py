"""Exact search over descriptor blocks, and the result of a search (see :mod:`bev2pr.place.database`)."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import faiss
import numpy as np

from bev2pr.place.records import gather_rows


@dataclass
class SearchResult:
    """Nearest places of each query: ``distances`` ``(Q, k)`` float32 Euclidean (``inf`` where fewer than
    ``k`` places exist) and ``ids`` ``(Q, k)`` int64 database rows, nearest first (``-1`` where none)."""

    distances: np.ndarray
    ids: np.ndarray


def flat_search(parts: Sequence[np.ndarray], q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact squared distances and rows over every descriptor block (blocks merged by distance)."""
    best_d, best_i, at = [], [], 0
    for p in parts:
        kk = min(k, len(p))
        d, i = faiss.knn(q, p, kk)
        best_d.append(d)
        best_i.append(np.where(i >= 0, i + at, -1))
        at += len(p)
    d, i = np.concatenate(best_d, axis=1), np.concatenate(best_i, axis=1)
    if len(parts) == 1:
        return d, i
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, order, 1), np.take_along_axis(i, order, 1)

def exact_rerank(parts: Sequence[np.ndarray], q: np.ndarray, cand: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact squared distances of each query to its candidates (``-1`` padding dropped), best ``k``.

    faiss's ``fvec_L2sqr_by_idx`` reads the candidates' rows in place: straight from the memory map when the
    descriptors are one block, else from a gathered copy of the candidates.
    """
    valid = cand >= 0
    if len(parts) == 1:
        base, rows = parts[0], np.where(valid, cand, 0)
    else:
        uniq, inverse = np.unique(np.where(valid, cand, 0), return_inverse=True)
        base, rows = gather_rows(parts, uniq, q.shape[1]), inverse.reshape(cand.shape)
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    d2 = np.empty(cand.shape, np.float32)
    faiss.fvec_L2sqr_by_idx(faiss.swig_ptr(d2), faiss.swig_ptr(q), faiss.swig_ptr(base), faiss.swig_ptr(rows),
                            q.shape[1], len(q), cand.shape[1])
    d2[~valid] = np.inf
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    d2, found = np.take_along_axis(d2, order, 1), np.take_along_axis(cand, order, 1)
    return d2, np.where(np.isfinite(d2), found, -1)
