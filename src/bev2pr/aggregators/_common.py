"""Small pieces shared by several aggregators."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from bev2pr.errors import Bev2prError


def l2n(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """L2-normalise along ``dim`` (eps 1e-12, so an all-zero row stays finite)."""
    return F.normalize(x, p=2.0, dim=dim, eps=1e-12)


class OptionalProjection(nn.Module):
    """``Linear(in_dim, out_dim)`` when ``out_dim`` differs from ``in_dim``, identity otherwise."""

    def __init__(self, in_dim: int, out_dim: int | None) -> None:
        super().__init__()
        self.out_dim = in_dim if out_dim is None else int(out_dim)
        if self.out_dim <= 0:
            raise Bev2prError(f"out_dim must be positive, got {out_dim}")
        self.proj: nn.Module = nn.Identity() if self.out_dim == in_dim else nn.Linear(in_dim, self.out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


def check_gem(p: float, eps: float, who: str) -> None:
    """GeM's exponent and floor must be finite and positive (NaN would give NaN descriptors)."""
    if not (math.isfinite(p) and p > 0 and math.isfinite(eps) and eps > 0):
        raise Bev2prError(f"{who} needs a finite p > 0 and eps > 0, got p={p!r}, eps={eps!r}")


def check_map(x: torch.Tensor, in_channels: int, who: str) -> None:
    """Raise ``ValueError`` unless ``x`` is a ``(B, in_channels, H, W)`` feature map (``who`` names the caller)."""
    if x.ndim != 4 or x.shape[1] != in_channels:
        raise Bev2prError(f"{who} expects a (B, {in_channels}, H, W) feature map, got shape {tuple(x.shape)}")
