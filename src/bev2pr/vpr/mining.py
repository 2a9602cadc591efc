"""Hard negatives, NetVLAD-style: each query's hardest allowed negatives by the current model's descriptors.

Arandjelović et al. (NetVLAD, CVPR 2016) train their triplet loss on the hardest negatives of a random pool
of a query's allowed negatives, ranked by descriptors computed with the current weights and refreshed as
training goes: with uniform negatives most triplets already satisfy the margin and teach nothing. Here
:class:`HardNegativeSampler` is a negative sampler for :class:`bev2pr.data.VPRTupleDataset`
(``fn(query_row, candidate_rows, count, rng) -> rows``): the data's rules choose the candidates (not a
positive, not the query's scene), the sampler only ranks them. ``BEV2PRModule(negative_mining=…)`` re-describes
the training samples every ``refresh_every`` epochs and installs a new sampler.
"""
from __future__ import annotations

import numpy as np

from bev2pr.errors import Bev2prError


class HardNegativeSampler:
    """The ``count`` candidates nearest to the query (L2 on ``descriptors``) among a random pool of ``pool``.

    Args:
        descriptors: ``(N, D)`` descriptors of every index row (rows never asked for may hold anything).
        pool: candidates drawn uniformly per query and tuple before ranking (NetVLAD: 1000); all of them
            when the query has fewer.
    """

    def __init__(self, descriptors: np.ndarray, pool: int = 1000) -> None:
        _check_count("pool", pool)
        self.descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
        self.pool = int(pool)

    def __call__(self, query: int, candidates: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
        """``(count,)`` rows of ``candidates``: the hardest of the pool, nearest first (repeated if it is smaller)."""
        candidates = np.asarray(candidates)
        pool = candidates if len(candidates) <= self.pool else rng.choice(candidates, self.pool, replace=False)
        dist = ((self.descriptors[pool] - self.descriptors[query]) ** 2).sum(axis=1)
        hardest = pool[np.argsort(dist, kind="stable")[:count]]
        if len(hardest) < count:  # fewer candidates than negatives: repeat the hardest, as the uniform draw repeats
            hardest = np.resize(hardest, count)
        return hardest


def mining_options(options: dict | None) -> dict | None:
    """``{pool, refresh_every}`` with defaults (1000, 1), checked; ``None`` or empty: no mining."""
    if not options:
        return None
    valid = {"pool": 1000, "refresh_every": 1}
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise Bev2prError(f"negative_mining: unknown option {', '.join(unknown)}; valid: {', '.join(valid)}")
    out = {**valid, **options}
    for name, value in out.items():
        _check_count(name, value)
    return {k: int(v) for k, v in out.items()}


def _check_count(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise Bev2prError(f"negative_mining.{name} must be an integer ≥ 1, got {value!r}")
