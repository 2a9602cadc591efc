"""MixVPR (Ali-bey et al., WACV 2023), paper Eq. (8)–(10)."""
from __future__ import annotations

import torch
from torch import nn

from bev2pr.aggregators._common import l2n
from bev2pr.aggregators.registry import register_aggregator
from bev2pr.errors import Bev2prError


class FeatureMixer(nn.Module):
    """One isotropic MLP block over the flattened spatial axis: ``x + MLP(LayerNorm(x))``, ``(B, C, N)``."""

    def __init__(self, n: int, mlp_ratio: float = 1.0) -> None:
        super().__init__()
        hidden = int(n * mlp_ratio)
        self.mix = nn.Sequential(nn.LayerNorm(n), nn.Linear(n, hidden), nn.ReLU(), nn.Linear(hidden, n))
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mix(x)


@register_aggregator("mixvpr", title="MixVPR", paper_640={"in_h": 8, "in_w": 22, "out_rows": 4})
class MixVPR(nn.Module):
    """Feature mixing over ``H·W``, then channel projection and row projection, flattened, L2.

    ``(B, C, H, W) → (B, out_channels·out_rows)``.

    Args:
        in_h, in_w: the feature-map size the mixers are built for; when omitted, taken from the first
            input (the layers are created lazily, so build the optimizer after one forward pass, or give
            them). Any later input of another size raises a ``ValueError``.
        out_channels: channel projection size (original default 512); derived from ``out_dim`` when omitted.
        out_rows: row projection size (original default 4).
        mix_depth: number of feature-mixer blocks ``I`` (original default 4).
        mlp_ratio: hidden-width ratio of each mixer (original default 1).
    """

    def __init__(
        self,
        in_channels: int,
        out_dim: int | None = None,
        in_h: int | None = None,
        in_w: int | None = None,
        out_channels: int | None = None,
        out_rows: int = 4,
        mix_depth: int = 4,
        mlp_ratio: float = 1.0,
    ) -> None:
        super().__init__()
        if out_channels is None:
            if out_dim is None:
                out_channels = 512
            elif out_dim % out_rows:
                raise Bev2prError(f"MixVPR: out_dim={out_dim} is not a multiple of out_rows={out_rows}")
            else:
                out_channels = out_dim // out_rows
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.out_rows = out_rows
        self.mix_depth = mix_depth
        self.mlp_ratio = mlp_ratio
        self.out_dim = out_channels * out_rows
        if out_dim is not None and out_dim != self.out_dim:
            raise Bev2prError(f"MixVPR: out_channels*out_rows = {self.out_dim} differs from out_dim={out_dim}")
        self.channel_proj = nn.Linear(in_channels, out_channels)
        self.in_hw: tuple[int, int] | None = None
        self.mix: nn.Sequential | None = None
        self.row_proj: nn.Linear | None = None
        if (in_h is None) != (in_w is None):
            raise Bev2prError("MixVPR: give both in_h and in_w, or neither")
        if in_h is not None and in_w is not None:
            self._build(in_h, in_w)

    def _build(self, h: int, w: int, device: torch.device | None = None) -> None:
        n = h * w
        self.in_hw = (h, w)
        self.mix = nn.Sequential(*[FeatureMixer(n, self.mlp_ratio) for _ in range(self.mix_depth)]).to(device)
        self.row_proj = nn.Linear(n, self.out_rows).to(device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise Bev2prError(f"MixVPR expects a (B, {self.in_channels}, H, W) feature map, got {tuple(x.shape)}")
        h, w = x.shape[2:]
        if self.in_hw is None:
            self._build(h, w, x.device)
        elif (h, w) != self.in_hw:
            raise Bev2prError(
                f"MixVPR was built for {self.in_hw[0]}x{self.in_hw[1]} feature maps (in_h, in_w) but got {h}x{w}; "
                f"build it with in_h={h}, in_w={w} or feed inputs of the original size"
            )
        assert self.mix is not None and self.row_proj is not None
        z = self.mix(x.flatten(2))  # (B, C, N)
        z = self.channel_proj(z.transpose(1, 2))  # (B, N, out_channels)
        z = self.row_proj(z.transpose(1, 2))  # (B, out_channels, out_rows)
        return l2n(z.flatten(1))
