"""Conv-AP (Ali-bey et al., GSV-Cities, Neurocomputing 2022), paper Eq. (6)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from bev2pr.aggregators._common import check_map, l2n
from bev2pr.aggregators.registry import register_aggregator
from bev2pr.errors import Bev2prError


@register_aggregator("convap", title="Conv-AP", paper_640={"s1": 2, "s2": 2})
class ConvAP(nn.Module):
    """``AAP_{s1×s2}(Conv1×1(X))`` flattened and L2-normalised: ``(B, C, H, W) → (B, d·s1·s2)``.

    Args:
        out_channels: ``d``, the 1×1 conv's output channels (original default 512). When omitted and
            ``out_dim`` is given, ``d = out_dim / (s1·s2)``.
        s1, s2: spatial bins of the adaptive average pooling (original default 2×2).
    """

    def __init__(
        self, in_channels: int, out_dim: int | None = None, out_channels: int | None = None, s1: int = 2, s2: int = 2
    ) -> None:
        super().__init__()
        if out_channels is None:
            if out_dim is None:
                out_channels = 512
            elif out_dim % (s1 * s2):
                raise Bev2prError(f"ConvAP: out_dim={out_dim} is not a multiple of s1*s2={s1 * s2}")
            else:
                out_channels = out_dim // (s1 * s2)
        self.in_channels = in_channels
        self.s1, self.s2 = s1, s2
        self.channel_pool = nn.Conv2d(in_channels, out_channels, kernel_size=1)
        self.out_dim = out_channels * s1 * s2
        if out_dim is not None and out_dim != self.out_dim:
            raise Bev2prError(f"ConvAP: out_channels*s1*s2 = {self.out_dim} differs from out_dim={out_dim}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_map(x, self.in_channels, "ConvAP")
        x = F.adaptive_avg_pool2d(self.channel_pool(x), (self.s1, self.s2))
        return l2n(x.flatten(1))
