"""``MapLayout``: a structural descriptor that keeps where the map's lines lie, and starts from Stage I's maps.

The paper's structural stream refines Stage I's BEV bottleneck and pools it with GeM, which keeps *what* is in
the map and drops *where* it is. Places on a road differ mostly by where lines lie, and Stage I's own predicted
map, area-averaged to a coarse grid and blurred, is a strong descriptor before any training (on the synthetic
town it beats the trained paper stream, ``benchmarks/vpr_quality.py``). ``MapLayout`` is that descriptor plus a
learned, zero-initialised residual correction of the map, so Stage II begins exactly where Stage I's maps are
and training can only move it from there::

    map (B, C, H, W) ─┬──────────────────────────────┬─ + ─ area pool to g_h × g_w ─ 3 × 3 Gaussian ─ flatten ─ L2
                      └─ conv3×3 ─ BN ─ SiLU ─ … ─ conv3×3 (zero init) ┘

It reads the ``map`` tap of :meth:`bev2pr.bev.CameraToBEV.bev_features` (per-class probabilities, BEV grid,
x ahead of the camera); its descriptor has ``C · g_h · g_w`` entries (3 classes × 10 × 10 = 300 by default).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bev2pr.errors import Bev2prError


def gaussian_kernel(sigma: float, size: int = 3) -> Tensor:
    """``(size, size)`` normalised Gaussian, as OpenCV's ``GaussianBlur`` builds it for ``ksize=size``."""
    r = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(r ** 2) / (2 * sigma ** 2))
    g = g / g.sum()
    return torch.outer(g, g).float()


class MapLayout(nn.Module):
    """Stage I's map on a coarse grid, with a learned residual (module doc).

    Args:
        channels: map channels (Stage I's classes).
        grid: cells of the pooled grid, ``g`` or ``(g_h, g_w)``.
        hidden: channels of the residual's hidden layers (0: no residual, the training-free descriptor).
        layers: 3 × 3 convolutions of the residual (≥ 1; the last one starts at zero).
        sigma: the Gaussian blur of the pooled grid, in cells (0: none), so that a line one cell off still
            counts as near.
    """

    def __init__(self, channels: int, grid: int | tuple[int, int] = 10, hidden: int = 32, layers: int = 3,
                 sigma: float = 0.8) -> None:
        super().__init__()
        g = (grid, grid) if isinstance(grid, int) else tuple(grid)
        if len(g) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in g):
            raise Bev2prError(f"MapLayout grid must be a positive integer or two, e.g. 10 or [10, 10]; got {grid!r}")
        if isinstance(hidden, bool) or not isinstance(hidden, int) or hidden < 0:
            raise Bev2prError(f"MapLayout hidden must be an integer ≥ 0 (0: no residual), got {hidden!r}")
        if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
            raise Bev2prError(f"MapLayout layers must be an integer ≥ 1, got {layers!r}")
        if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma >= 0):
            raise Bev2prError(f"MapLayout sigma must be a number ≥ 0 (cells; 0: no blur), got {sigma!r}")
        self.grid, self.channels = g, channels
        self.out_dim = channels * g[0] * g[1]
        self.residual = None
        if hidden:
            body: list[nn.Module] = []
            c = channels
            for _ in range(layers - 1):
                body += [nn.Conv2d(c, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden), nn.SiLU(inplace=True)]
                c = hidden
            last = nn.Conv2d(c, channels, 3, padding=1)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            self.residual = nn.Sequential(*body, last)
        kernel = gaussian_kernel(sigma) if sigma > 0 else None
        self.register_buffer("kernel", None if kernel is None else kernel.expand(channels, 1, 3, 3).clone(),
                             persistent=False)

    def forward(self, maps: Tensor) -> Tensor:
        """``(B, C, H, W)`` map probabilities (BEV grid) → ``(B, C · g_h · g_w)`` descriptor, rows L2-normalised."""
        if maps.ndim != 4 or maps.shape[1] != self.channels:
            raise Bev2prError(f"MapLayout expects (B, {self.channels}, H, W) maps, got {tuple(maps.shape)}")
        if self.residual is not None:
            maps = maps + self.residual(maps)
        pooled = F.adaptive_avg_pool2d(maps, self.grid)
        if self.kernel is not None:  # OpenCV's default border (reflect-101) is torch's "reflect"
            pad = "reflect" if min(self.grid) > 1 else "replicate"
            pooled = F.conv2d(F.pad(pooled, (1, 1, 1, 1), mode=pad), self.kernel.to(pooled.dtype),
                              groups=self.channels)
        return F.normalize(pooled.flatten(1), dim=1)


def layout_options(options: dict | None) -> dict | None:
    """``structural_layout`` checked: ``None`` or the keyword arguments of :class:`MapLayout` (less ``channels``)."""
    if options is None:
        return None
    allowed = ("grid", "hidden", "layers", "sigma")
    if not isinstance(options, dict) or set(options) - set(allowed):
        bad = sorted(set(options) - set(allowed)) if isinstance(options, dict) else options
        raise Bev2prError(f"structural_layout takes {', '.join(allowed)} (e.g. {{grid: 10, hidden: 32}}), got {bad!r}")
    return dict(options)


__all__ = ["MapLayout", "gaussian_kernel", "layout_options"]
