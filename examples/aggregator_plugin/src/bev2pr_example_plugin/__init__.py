"""An example bev2pr aggregator plugin: :class:`MACWhiten`, registered as ``mac_whiten``.

bev2pr finds it through the entry point declared in this package's ``pyproject.toml``::

    [project.entry-points."bev2pr.aggregators"]
    mac_whiten = "bev2pr_example_plugin:MACWhiten"

The module imports only torch: a plugin does not need to import bev2pr.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__version__ = "0.1.0"
__all__ = ["MACWhiten", "mac"]


def mac(x: torch.Tensor) -> torch.Tensor:
    """MAC, the maximum activation of each channel over the map: ``(B, C, H, W) → (B, C)``."""
    return x.amax(dim=(2, 3))


class MACWhiten(nn.Module):
    """MAC pooling, L2, learned whitening, L2: ``(B, C, H, W) → (B, D)`` with unit-length rows.

    MAC (maximum activations of convolutions, Tolias et al., ICLR 2016) keeps each channel's largest
    response; the whitening is an affine map ``W·v + b`` (``Linear(C, D)``) learned with the rest of the
    network, the trainable counterpart of PCA whitening (Radenović et al., TPAMI 2018). Its weight starts
    orthogonal and its bias at zero, so before training the descriptor is the MAC vector rotated (``D = C``)
    or projected onto ``D`` orthonormal directions.

    Args:
        in_channels: ``C``, the channel count of the feature map (bev2pr passes it).
        out_dim: ``D``, the descriptor length (bev2pr passes the visual stream's length); ``None`` gives ``C``.
        whiten: learn the whitening; ``False`` gives plain MAC + L2, which needs ``out_dim`` ``None`` or ``C``.

    Attributes:
        in_channels: ``C``.
        out_dim: ``D``, the length of the descriptor ``forward`` returns (the registry checks it).
        title: how ``bev2pr report`` names it in tables (optional; default: the entry point's name).
        paper_640: the options for the paper's 640-d setting (optional; ``bev2pr.aggregators.paper_640_options``).
    """

    title = "MAC-W"
    paper_640: dict = {}

    def __init__(self, in_channels: int, out_dim: int | None = None, whiten: bool = True) -> None:
        super().__init__()
        if isinstance(in_channels, bool) or not isinstance(in_channels, int) or in_channels <= 0:
            raise ValueError(f"MACWhiten: in_channels must be a positive int, got {in_channels!r}")
        dim = in_channels if out_dim is None else out_dim
        if isinstance(dim, bool) or not isinstance(dim, int) or dim <= 0:
            raise ValueError(f"MACWhiten: out_dim must be a positive int or None, got {out_dim!r}")
        if not whiten and dim != in_channels:
            raise ValueError(f"MACWhiten: whiten=False keeps the {in_channels} channels, so out_dim must be None "
                             f"or {in_channels}, got {out_dim}; set whiten=True to project to {out_dim}")
        self.in_channels = in_channels
        self.out_dim = dim
        self.whiten: nn.Module = nn.Linear(in_channels, dim) if whiten else nn.Identity()
        if whiten:
            nn.init.orthogonal_(self.whiten.weight)
            nn.init.zeros_(self.whiten.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(B, C, H, W)`` → L2-normalised ``(B, D)``."""
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"MACWhiten expects a (B, {self.in_channels}, H, W) feature map, "
                             f"got shape {tuple(x.shape)}")
        v = F.normalize(mac(x), dim=1, eps=1e-12)
        return F.normalize(self.whiten(v), dim=1, eps=1e-12)

    def extra_repr(self) -> str:
        return f"in_channels={self.in_channels}, out_dim={self.out_dim}"
