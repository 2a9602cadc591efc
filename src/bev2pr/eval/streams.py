"""Which stream finds what: per-query hits of a fused descriptor and of each of its streams alone.

Recall tells how many queries a descriptor finds; it does not tell whether two descriptors find the same ones.
:func:`stream_overlap` counts, per difficulty, the queries each finds within its first ``k``, those both streams
find and those either finds (the oracle that picks the better stream for each query, an upper bound on what any
fusion of the two could find with these streams).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from bev2pr.eval.recall import Rankings

#: The subsets :func:`stream_overlap` counts, in table order.
OVERLAP_SUBSETS = ("whole", "easy", "semi_hard", "hard")


def stream_overlap(fused: Rankings, visual: Rankings, structural: Rankings, k: int = 1) -> dict[str, dict[str, int]]:
    """Counts of queries found within the first ``k`` candidates, per subset of :data:`OVERLAP_SUBSETS`:
    ``queries``, ``fused``, ``visual``, ``structural``, ``both`` (both streams), ``either`` (the oracle),
    ``fused_only`` (the fused descriptor finds, neither stream does).

    The three rankings must rank the same queries in one order (:meth:`RecallAtK.rankings` of one split).

    Raises:
        ValueError: rankings of other queries, or ``k`` < 1.
    """
    if k < 1:
        raise ValueError(f"k must be ≥ 1, got {k}")
    for name, r in (("visual", visual), ("structural", structural)):
        if not np.array_equal(r.query, fused.query):
            raise ValueError(f"the {name} stream's rankings rank other queries than the fused descriptor's")
    found: Mapping[str, np.ndarray] = {n: r.hits[:, :k].any(axis=1) for n, r in
                                       (("fused", fused), ("visual", visual), ("structural", structural))}
    out = {}
    for subset in OVERLAP_SUBSETS:
        m = np.ones(len(fused.query), bool) if subset == "whole" else fused.difficulty == subset
        v, s, f = found["visual"][m], found["structural"][m], found["fused"][m]
        out[subset] = {"queries": int(m.sum()), "fused": int(f.sum()), "visual": int(v.sum()),
                       "structural": int(s.sum()), "both": int((v & s).sum()), "either": int((v | s).sum()),
                       "fused_only": int((f & ~v & ~s).sum())}
    return out


__all__ = ["OVERLAP_SUBSETS", "stream_overlap"]
