"""NetVLAD (Arandjelović et al., CVPR 2016), paper Eq. (3)–(4)."""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bev2pr.aggregators._common import OptionalProjection, check_map, l2n
from bev2pr.aggregators.registry import register_aggregator
from bev2pr.errors import Bev2prError


@register_aggregator("netvlad", title="NetVLAD", paper_640={"num_clusters": 10, "local_dim": 64})
class NetVLAD(nn.Module):
    """Soft-assignment VLAD: ``V_r = Σ_i softmax_r(w_r·x_i + b_r) (x_i − c_r)``.

    Local features are L2-normalised along channels, optionally reduced by a 1×1 conv to
    ``local_dim`` channels; each cluster's residual sum is intra-normalised, the ``K·D`` vector is
    L2-normalised, optionally projected to ``out_dim`` and L2-normalised again.
    ``(B, C, H, W) → (B, out_dim)``; without projection ``out_dim = num_clusters · local_dim``.

    Args:
        num_clusters: ``K`` (original default 64).
        local_dim: channels after an optional 1×1 conv reduction (``None``: no reduction, ``D = C``).
        normalize_input: L2-normalise local features first (original default ``True``).
        bias: a learnable bias ``b_r`` in the assignment, as in the paper's Eq. (4).
    """

    def __init__(
        self,
        in_channels: int,
        out_dim: int | None = None,
        num_clusters: int = 64,
        local_dim: int | None = None,
        normalize_input: bool = True,
        bias: bool = True,
    ) -> None:
        super().__init__()
        for name, v in (("num_clusters", num_clusters), ("local_dim", local_dim)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise Bev2prError(f"NetVLAD {name} must be a positive integer, got {v!r}")
        self.in_channels = in_channels
        self.num_clusters = num_clusters
        self.normalize_input = normalize_input
        self.reduce: nn.Module = (
            nn.Identity() if local_dim is None else nn.Conv2d(in_channels, local_dim, kernel_size=1, bias=False)
        )
        self.local_dim = in_channels if local_dim is None else local_dim
        self.assign = nn.Conv2d(self.local_dim, num_clusters, kernel_size=1, bias=bias)
        self.centroids = nn.Parameter(torch.rand(num_clusters, self.local_dim))
        self.proj = OptionalProjection(num_clusters * self.local_dim, out_dim)
        self.out_dim = self.proj.out_dim

    def local_features(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W) → (B, D, H, W)``: reduction and normalisation, before assignment."""
        x = self.reduce(x)
        return l2n(x, dim=1) if self.normalize_input else x

    def vlad(self, x: torch.Tensor) -> torch.Tensor:
        """Intra-normalised residual sums ``(B, K, D)`` of local features ``(B, D, H, W)``."""
        soft = F.softmax(self.assign(x).flatten(2), dim=1)  # (B, K, N)
        xf = x.flatten(2)  # (B, D, N)
        v = torch.einsum("bkn,bdn->bkd", soft, xf) - soft.sum(-1).unsqueeze(-1) * self.centroids.unsqueeze(0)
        return l2n(v, dim=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_map(x, self.in_channels, "NetVLAD")
        v = l2n(self.vlad(self.local_features(x)).flatten(1))
        return v if isinstance(self.proj.proj, nn.Identity) else l2n(self.proj(v))

    @torch.no_grad()
    def init_clusters(self, features: torch.Tensor, num_descriptors: int = 50_000, seed: int = 0,
                      niter: int = 100) -> None:
        """Initialise centroids and assignment from k-means on sampled local descriptors, in place.

        Args:
            features: backbone feature maps ``(N, C, H, W)`` (what this module's ``forward`` receives).
            num_descriptors: how many local descriptors to sample; all are used when the maps hold fewer.
            seed: seed of the sampling and of k-means.
            niter: k-means iterations.

        The usual recipe: k-means (faiss) gives centroids ``c_r``; with unit centroids ``ĉ_r``,
        ``α = −ln(0.01) / mean_i(top1_r ĉ_r·x_i − top2_r ĉ_r·x_i)``, the assignment weight is
        ``α·ĉ_r`` and the bias 0. The existing Parameters are overwritten, so an optimizer that already
        holds them keeps working.
        """
        import faiss

        check_map(features, self.in_channels, "NetVLAD.init_clusters")
        local = self.local_features(features.to(self.centroids.device, self.centroids.dtype))
        desc = local.permute(0, 2, 3, 1).reshape(-1, self.local_dim)
        if desc.shape[0] < self.num_clusters:
            raise Bev2prError(
                f"NetVLAD.init_clusters needs at least num_clusters={self.num_clusters} local descriptors, "
                f"the feature maps hold {desc.shape[0]}"
            )
        rng = np.random.default_rng(seed)
        if desc.shape[0] > num_descriptors:
            idx = torch.as_tensor(rng.choice(desc.shape[0], num_descriptors, replace=False), device=desc.device)
            desc = desc[idx]
        data = np.ascontiguousarray(desc.detach().cpu().numpy().astype(np.float32))
        kmeans = faiss.Kmeans(self.local_dim, self.num_clusters, niter=niter, seed=seed, verbose=False,
                              min_points_per_centroid=1, max_points_per_centroid=max(256, len(data)))
        kmeans.train(data)
        centroids = torch.from_numpy(kmeans.centroids.copy())
        unit = l2n(centroids, dim=1)
        sims = torch.from_numpy(data) @ unit.T  # (M, K)
        top2 = sims.topk(min(2, self.num_clusters), dim=1).values
        gap = float((top2[:, 0] - top2[:, -1]).mean()) if self.num_clusters > 1 else 0.0
        alpha = -math.log(0.01) / gap if gap > 1e-8 else 1.0
        self.centroids.data.copy_(centroids.to(self.centroids))
        self.assign.weight.data.copy_((alpha * unit)[:, :, None, None].to(self.assign.weight))
        if self.assign.bias is not None:
            self.assign.bias.data.zero_()
