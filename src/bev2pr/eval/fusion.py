"""``FusionWeightSearch``: the weight of a second descriptor that a validation split prefers.

A two-stream descriptor ``L2([a, w·b])`` ranks by ``|a − a'|² + w²·|b − b'|²`` (``a``, ``b`` L2-normalised), so
``w`` sets how much each stream's distance counts. Learned by the triplet loss, ``w`` moves little in a short
training (the loss's gradient on one scalar is small beside the streams'); measured, it can be chosen where it
matters: the ``w`` of a fixed grid whose fused descriptor scores best on the validation queries.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from bev2pr.errors import Bev2prError
from bev2pr.eval.recall import RecallAtK, RetrievalGroundTruth


def fuse(a: Tensor, b: Tensor, weight: float) -> Tensor:
    """``(N, D_a)``, ``(N, D_b)`` → ``L2([a, weight · b])`` ``(N, D_a + D_b)``."""
    return torch.nn.functional.normalize(torch.cat([a, weight * b], dim=1), dim=1)


def check_weights(weights: Sequence[float]) -> tuple[float, ...]:
    """A non-empty grid of finite weights ≥ 0, sorted and unique."""
    try:
        out = tuple(sorted({float(w) for w in weights}))
    except (TypeError, ValueError):
        out = ()
    if not out or any(not np.isfinite(w) or w < 0 for w in out):
        raise Bev2prError(f"fusion weights must be a non-empty list of finite numbers ≥ 0, e.g. [0.5, 1, 2, 4]; "
                          f"got {weights!r}")
    return out


class FusionWeightSearch(Metric):
    """Collect two descriptors per sample; :meth:`compute` scores ``L2([a, w·b])`` for each ``w`` in ``weights``.

    Args:
        ground_truth: the protocol (as :class:`RecallAtK`).
        weights: the grid of ``w``.
        score: the key of :meth:`RecallAtK.compute` that chooses (default ``balanced/recall@1``, the mean of the
            easy, semi-hard and hard R@1; ``recall@1`` where the protocol has no difficulties).
        k: the ranks of recall@k.

    ``compute()`` returns ``{"weight": best w, "scores": {w: score}, "recall": RecallAtK's results at best w,
    "descriptors": the fused (N, D_a + D_b) at best w, "ids": (N,)}``; ties go to the smallest ``w``. States are
    concatenated across processes (DDP), as :class:`RecallAtK`'s.
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, ground_truth: RetrievalGroundTruth, weights: Sequence[float] = (0.5, 1.0, 2.0, 4.0),
                 score: str = "balanced/recall@1", k: Sequence[int] = (1, 5, 10), **kwargs) -> None:
        super().__init__(**kwargs)
        self.gt, self.weights, self.score, self.k = ground_truth, check_weights(weights), score, tuple(k)
        self.add_state("a", default=[], dist_reduce_fx="cat")
        self.add_state("b", default=[], dist_reduce_fx="cat")
        self.add_state("ids", default=[], dist_reduce_fx="cat")

    def update(self, a: Tensor, b: Tensor, ids: Tensor) -> None:
        """``(B, D_a)`` and ``(B, D_b)`` descriptors of the samples ``ids`` ``(B,)``."""
        if a.ndim != 2 or b.ndim != 2 or ids.ndim != 1 or not len(a) == len(b) == len(ids):
            raise Bev2prError(f"update expects (B, D_a), (B, D_b) and (B,), got {tuple(a.shape)}, {tuple(b.shape)} "
                              f"and {tuple(ids.shape)}")
        self.a.append(a.detach().float())
        self.b.append(b.detach().float())
        self.ids.append(ids.detach().long())

    def compute(self) -> dict:
        if isinstance(self.ids, list) and not self.ids:
            raise Bev2prError("FusionWeightSearch: no update() before compute()")
        a, b, ids = dim_zero_cat(self.a), dim_zero_cat(self.b), dim_zero_cat(self.ids)  # once: every w reads them
        scores, results, fused = {}, {}, {}
        for w in self.weights:
            fused[w] = fuse(a, b, w)
            metric = RecallAtK(self.gt, k=self.k, sync_on_compute=False)  # the states are synced already
            metric.update(fused[w], ids)
            res = {key: float(v) for key, v in metric.compute().items()}
            if self.score not in res:
                raise Bev2prError(f"FusionWeightSearch score {self.score!r} is not a recall result; choose one of "
                                  f"{', '.join(sorted(res))}")
            scores[w], results[w] = res[self.score], res
        best = max(self.weights, key=lambda w: (np.nan_to_num(scores[w], nan=-np.inf), -w))
        return {"weight": best, "scores": scores, "recall": results[best], "descriptors": fused[best], "ids": ids}

__all__ = ["FusionWeightSearch", "check_weights", "fuse"]
