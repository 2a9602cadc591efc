"""GeM: generalised-mean pooling (Radenović et al., TPAMI 2018), paper Eq. (5)."""
from __future__ import annotations

import torch
from torch import nn

from bev2pr.aggregators._common import OptionalProjection, check_gem, check_map, l2n
from bev2pr.aggregators.registry import register_aggregator


def gem_pool(x: torch.Tensor, p: torch.Tensor | float, eps: float = 1e-6) -> torch.Tensor:
    """``(mean_{h,w} clamp(x, eps)^p)^(1/p)``: ``(B, C, H, W) → (B, C)``.

    A tensor ``p`` goes through ``exp(p · log x)``: ``pow`` with a tensor exponent is about 3× slower on CPU
    (forward and backward; ``benchmarks/vpr.py`` measures GeM against SPoC).
    """
    x = x.clamp(min=eps)
    powered = x.pow(p) if not isinstance(p, torch.Tensor) else torch.exp(torch.log(x) * p)
    return powered.mean(dim=(2, 3)).pow(1.0 / p)


@register_aggregator("gem", title="GeM", paper_640={})
class GeM(nn.Module):
    """GeM pooling with one learnable exponent ``p`` (initial 3), optional projection, L2.

    ``(B, C, H, W) → (B, out_dim)``; ``out_dim=None`` gives ``C``. Values are clamped at ``eps``
    before the power, so negative activations contribute ``eps``.
    """

    def __init__(
        self, in_channels: int, out_dim: int | None = None, p: float = 3.0, eps: float = 1e-6, learn_p: bool = True
    ) -> None:
        super().__init__()
        check_gem(p, eps, "GeM")
        self.in_channels = in_channels
        self.eps = eps
        self.p = nn.Parameter(torch.tensor(float(p)), requires_grad=learn_p)
        self.proj = OptionalProjection(in_channels, out_dim)
        self.out_dim = self.proj.out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_map(x, self.in_channels, "GeM")
        return l2n(self.proj(gem_pool(x, self.p, self.eps)))
