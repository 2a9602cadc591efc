"""The multi-head triplet loss of BEV²PR (paper §III-F), from pytorch-metric-learning parts.

``L = α·L_F + β·L_V + γ·L_S``: one triplet margin loss (margin 0.5, Euclidean distance) on each of the
fused, visual and structural descriptors, over the same triplets. The paper averages the hinge over
every (positive, negative) pair of a tuple, so the default reducer is PML's ``MeanReducer`` (zero terms
count), not its ``AvgNonZeroReducer``.

Triplets come from a PML miner. The default, :class:`TupleMiner`, takes the data's tuples as they are
(query, positives, negatives → every ``(q, pᵢ, nⱼ)``); any other PML miner (``TripletMarginMiner``,
``BatchHardMiner``, ``MultiSimilarityMiner``…) mines the whole batch with labels that give a tuple's
query and positives one label and every negative its own. Whatever the miner, :class:`TripletFilter`
then keeps only triplets whose anchor–positive pair the index calls positive, whose negative the index
does not call a positive of the anchor, and that hold no frame of the anchor's own scene — across the
tuples of a batch too.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from pytorch_metric_learning import distances, losses, reducers
from pytorch_metric_learning import miners as pml_miners
from pytorch_metric_learning.miners import BaseMiner
from pytorch_metric_learning.utils import loss_and_miner_utils as lmu
from torch import Tensor, nn

from bev2pr.errors import Bev2prError


class TupleMiner(BaseMiner):
    """The data's own triplets: in each tuple of ``tuple_size`` consecutive embeddings (query, then
    ``n_positives`` positives, then negatives), every ``(query, positive, negative)``.

    ``labels`` are not read; the layout is. Returns ``(anchors, positives, negatives)`` index tensors.
    """

    def __init__(self, tuple_size: int = 8, n_positives: int = 1, **kwargs) -> None:
        super().__init__(**kwargs)
        if not 1 <= n_positives < tuple_size:
            raise Bev2prError(f"TupleMiner needs 1 ≤ n_positives < tuple_size, got {n_positives}, {tuple_size}")
        self.tuple_size, self.n_positives = tuple_size, n_positives

    def mine(self, embeddings: Tensor, labels: Tensor, ref_emb: Tensor, ref_labels: Tensor):
        """``(anchors, positives, negatives)`` index tensors, each ``(B · P · (T − 1 − P),)`` for ``B`` tuples of
        ``T = tuple_size`` rows of ``embeddings`` ``(B · T, D)``."""
        T, P = self.tuple_size, self.n_positives
        n = len(embeddings)
        if n % T:
            raise Bev2prError(f"TupleMiner: {n} embeddings are not whole tuples of {T}")
        start = torch.arange(0, n, T, device=embeddings.device)
        pos = torch.arange(1, 1 + P, device=embeddings.device)
        neg = torch.arange(1 + P, T, device=embeddings.device)
        p_idx, n_idx = torch.meshgrid(pos, neg, indexing="ij")
        a = start[:, None].expand(-1, p_idx.numel())
        return a.reshape(-1), (start[:, None] + p_idx.reshape(1, -1)).reshape(-1), \
            (start[:, None] + n_idx.reshape(1, -1)).reshape(-1)


def tuple_labels(n_tuples: int, tuple_size: int, n_positives: int, device=None) -> Tensor:
    """PML labels of a batch of tuples: query and positives of tuple ``b`` get ``b``; each negative its own."""
    labels = torch.arange(n_tuples * tuple_size, device=device) + n_tuples
    roles = torch.arange(n_tuples * tuple_size, device=device) % tuple_size
    same = roles <= n_positives
    labels[same] = (torch.arange(n_tuples * tuple_size, device=device) // tuple_size)[same]
    return labels


class TripletFilter(nn.Module):
    """Keeps the triplets that the VPR-NuScenes rules allow, given each embedding's index row.

    Args:
        positives: ``(P, 2)`` index rows of positive pairs (both directions or one; symmetrised here).
        scene: ``(N,)`` scene id of every index row.
    """

    def __init__(self, positives: np.ndarray, scene: np.ndarray) -> None:
        super().__init__()
        pos = np.asarray(positives, dtype=np.int64).reshape(-1, 2)
        n = len(scene)
        codes = np.unique(np.concatenate([pos[:, 0] * n + pos[:, 1], pos[:, 1] * n + pos[:, 0]]))
        self.register_buffer("codes", torch.from_numpy(codes), persistent=False)
        self.register_buffer("scene", torch.as_tensor(np.asarray(scene, dtype=np.int64)), persistent=False)
        self.n = n

    def is_positive(self, a: Tensor, b: Tensor) -> Tensor:
        """Elementwise whether index rows ``a`` and ``b`` (same shape) are a positive pair (bool, that shape)."""
        codes = a * self.n + b
        if not len(self.codes):
            return torch.zeros_like(codes, dtype=torch.bool)
        at = torch.searchsorted(self.codes, codes).clamp(max=len(self.codes) - 1)
        return self.codes[at] == codes

    def forward(self, triplets: tuple[Tensor, Tensor, Tensor], rows: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``triplets`` index the batch; ``rows`` ``(n,)`` are the index rows of the batch's embeddings."""
        a, p, n = triplets
        ra, rp, rn = rows[a], rows[p], rows[n]
        keep = self.is_positive(ra, rp) & ~self.is_positive(ra, rn)
        keep &= (self.scene[rn] != self.scene[ra]) & (self.scene[rp] != self.scene[ra])
        return a[keep], p[keep], n[keep]


class MultiHeadTripletLoss(nn.Module):
    """``α·L_F + β·L_V + γ·L_S`` over the same triplets (module doc).

    Args:
        margin: the triplet margin ``m`` (paper: 0.5).
        weights: ``(α, β, γ)`` (paper: 1, 1, 1).
        reducer: ``"mean"`` (paper: all triplets) or ``"nonzero"`` (PML's average over active triplets).
    """

    HEADS = ("fused", "visual", "structural")

    def __init__(self, margin: float = 0.5, weights: Sequence[float] = (1.0, 1.0, 1.0), reducer: str = "mean") -> None:
        super().__init__()
        if reducer not in ("mean", "nonzero"):
            raise Bev2prError(f"reducer must be 'mean' or 'nonzero', got {reducer!r}")
        self.margin, self.weights = float(margin), tuple(float(w) for w in weights)
        if len(self.weights) != 3:
            raise Bev2prError(f"weights are (alpha, beta, gamma), got {weights!r}")
        make = reducers.MeanReducer if reducer == "mean" else reducers.AvgNonZeroReducer
        self.losses = nn.ModuleList(
            losses.TripletMarginLoss(margin=margin, distance=distances.LpDistance(normalize_embeddings=False, p=2),
                                     reducer=make())
            for _ in self.HEADS)

    def forward(self, descriptors: Sequence[Tensor | None], labels: Tensor,
                triplets: tuple[Tensor, Tensor, Tensor]) -> dict[str, Tensor]:
        """``descriptors``: fused, visual, structural ``(n, D)``; a ``None`` head is left out of the loss. Returns
        the total ``loss``, each head's loss and ``active`` (triplets with a positive hinge on the first head
        given, the fused one unless it is left out)."""
        out: dict[str, Tensor] = {}
        given = [d for d in descriptors if d is not None]
        if not given:
            raise Bev2prError("MultiHeadTripletLoss needs at least one descriptor (fused, visual or structural)")
        total = given[0].new_zeros(())
        for name, emb, weight, fn in zip(self.HEADS, descriptors, self.weights, self.losses):
            if emb is None:
                continue
            value = fn(emb.float(), labels, triplets) if len(triplets[0]) else emb.sum() * 0.0
            out[name] = value
            total = total + weight * value
        a, p, n = triplets
        f = given[0].float()
        hinge = (f[a] - f[p]).norm(dim=1) - (f[a] - f[n]).norm(dim=1) + self.margin
        out["active"] = (hinge > 0).sum()
        out["loss"] = total
        return out


def mine(miner: BaseMiner, embeddings: Tensor, labels: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Run a PML miner and return triplets (pair miners' output converted to every consistent triplet)."""
    out = miner(embeddings, labels)
    if len(out) == 4:
        out = lmu.convert_to_triplets(out, labels, t_per_anchor="all")
    return tuple(t.long() for t in out)


def make_miner(name: str, kwargs: dict) -> BaseMiner:
    """The miner ``name`` with the options ``kwargs``: ``tuple`` (:class:`TupleMiner`, the data's tuples) or the
    class name of a pytorch-metric-learning miner (``TripletMarginMiner``, ``BatchHardMiner``…).

    Raises:
        Bev2prError: a name that is neither, with the valid ones.
    """
    if name == "tuple":
        return TupleMiner(**kwargs)
    cls = getattr(pml_miners, name, None)
    if not (isinstance(cls, type) and issubclass(cls, pml_miners.BaseMiner)):
        valid = sorted(n for n in dir(pml_miners) if n.endswith("Miner") and n != "BaseMiner")
        raise Bev2prError(f"miner {name!r} is not a pytorch-metric-learning miner; valid: tuple, "
                          f"{', '.join(valid)}")
    return cls(**kwargs)
