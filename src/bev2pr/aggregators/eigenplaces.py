"""EigenPlaces head (Berton et al., ICCV 2023), paper Eq. (7): ``FC(GeM(X))``."""
from __future__ import annotations

import torch
from torch import nn

from bev2pr.aggregators._common import check_gem, check_map, l2n
from bev2pr.aggregators.gem import gem_pool
from bev2pr.aggregators.registry import register_aggregator


@register_aggregator("eigenplaces", title="EigenPlaces", paper_640={})
class EigenPlaces(nn.Module):
    """Channel-wise L2 of the map (as the original), GeM (p=3, learnable), Linear to ``out_dim``, L2.

    ``(B, C, H, W) → (B, out_dim)``; ``out_dim`` defaults to 512 as in the paper.
    """

    def __init__(
        self, in_channels: int, out_dim: int | None = None, p: float = 3.0, eps: float = 1e-6,
        normalize_input: bool = True,
    ) -> None:
        super().__init__()
        check_gem(p, eps, "EigenPlaces")
        self.in_channels = in_channels
        self.out_dim = 512 if out_dim is None else int(out_dim)
        self.normalize_input = normalize_input
        self.eps = eps
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.fc = nn.Linear(in_channels, self.out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_map(x, self.in_channels, "EigenPlaces")
        if self.normalize_input:
            x = l2n(x, dim=1)
        return l2n(self.fc(gem_pool(x, self.p, self.eps)))
