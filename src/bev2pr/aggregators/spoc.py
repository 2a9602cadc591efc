"""SPoC: sum-pooling of convolutions (Babenko & Lempitsky, ICCV 2015), paper Eq. (1)–(2)."""
from __future__ import annotations

import torch
from torch import nn

from bev2pr.aggregators._common import OptionalProjection, check_map, l2n
from bev2pr.aggregators.registry import register_aggregator


@register_aggregator("spoc", title="SPoC", paper_640={})
class SPoC(nn.Module):
    """Average pooling over space, optional linear projection, L2.

    ``f^(k) = mean_{x ∈ X_k} x``. ``(B, C, H, W) → (B, out_dim)``; ``out_dim=None`` gives ``C``.
    """

    def __init__(self, in_channels: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.proj = OptionalProjection(in_channels, out_dim)
        self.out_dim = self.proj.out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_map(x, self.in_channels, "SPoC")
        return l2n(self.proj(x.mean(dim=(2, 3))))
