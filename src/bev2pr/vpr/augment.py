"""BEV feature augmentations of Stage II's structural stream: ``BEVMotionAugment`` (random camera motion),
``BEVRangeCut`` (random visibility limit) and ``BEVAugment``, the two in a row (``BEV2PRModule(bev_augment=…)``).

A positive of VPR-NuScenes lies up to 10 m and 30° from its query, so the structural stream has to
recognise a layout seen from a slightly different pose. Moving the camera in the BEV frame is exact
geometry there (unlike in the image): the map of a camera shifted by ``t = (t_x, t_y)`` metres (forward,
left) and turned by ``ψ`` shows at its BEV point ``p`` what the original map shows at ``R(ψ)·p + t``. The
augmentation draws ``t`` and ``ψ`` uniformly per map and resamples (bilinear; cells that come from outside
the original grid read zero, i.e. "nothing seen"). It acts on the Stage I features the structural stream
refines, whatever the tap, since every tap is a raster of the same BEV extent; with a feature cache it runs
on the cached maps, so it costs one ``grid_sample`` per step. :func:`make_bev_augment` checks the option.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bev2pr.errors import Bev2prError
from bev2pr.geometry import BEVGrid
from bev2pr.utils.config import init_args


def _check_metres(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < 1e6:
        raise Bev2prError(f"bev_augment: {name} must be a number ≥ 0, got {value!r}")


class BEVMotionAugment(nn.Module):
    """Random rigid motion of the camera on ``(B, C, H, W)`` BEV maps in the BEV frame of ``grid`` (module doc).

    Args:
        grid: the extent of the maps (any resolution: only ``x_min``, ``x_max``, ``y_half`` are read).
        shift_m: largest shift along each of x (forward) and y (left), metres.
        yaw_deg: largest turn, degrees (about the camera's ground point, the BEV origin).
    """

    def __init__(self, grid: BEVGrid = BEVGrid(), shift_m: float = 2.0, yaw_deg: float = 10.0) -> None:
        super().__init__()
        _check_metres("shift_m", shift_m)
        _check_metres("yaw_deg", yaw_deg)
        if yaw_deg > 180:
            raise Bev2prError(f"bev_augment: yaw_deg must lie in [0, 180], got {yaw_deg}")
        self.shift_m, self.yaw_deg = float(shift_m), float(yaw_deg)
        hx, hy = (grid.x_max - grid.x_min) / 2, grid.y_half
        # BEV metres p = S·n + c for grid_sample's normalised n = (u, v): u along columns (+y_half → −1),
        # v along rows (x_max → −1).
        S = torch.tensor([[0.0, -hx], [-hy, 0.0]], dtype=torch.float64)
        self.register_buffer("S", S.float(), persistent=False)
        self.register_buffer("S_inv", torch.linalg.inv(S).float(), persistent=False)
        self.register_buffer("c", torch.tensor([grid.centre_x, 0.0]), persistent=False)

    def theta(self, shift: Tensor, yaw: Tensor) -> Tensor:
        """``(B, 2, 3)`` ``affine_grid`` matrices for shifts ``(B, 2)`` (m; x, y) and turns ``(B,)`` (radians):
        ``n_in = S⁻¹·(R·(S·n + c) + t − c)``."""
        cos, sin = torch.cos(yaw), torch.sin(yaw)
        R = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # (B, 2, 2)
        S, S_inv, c = (m.to(shift.dtype) for m in (self.S, self.S_inv, self.c))
        linear = S_inv @ R @ S
        offset = (S_inv @ ((R @ c) + shift - c).unsqueeze(-1)).squeeze(-1)
        return torch.cat([linear, offset.unsqueeze(-1)], dim=-1)

    def apply(self, bev: Tensor, shift: Tensor, yaw: Tensor) -> Tensor:
        """``bev`` ``(B, C, H, W)`` as seen by cameras moved by ``shift`` ``(B, 2)`` m and turned by ``yaw`` ``(B,)``
        radians."""
        theta = self.theta(shift.to(torch.float32), yaw.to(torch.float32))
        grid = F.affine_grid(theta, list(bev.shape), align_corners=False)
        return F.grid_sample(bev.float(), grid, mode="bilinear", padding_mode="zeros",
                             align_corners=False).to(bev.dtype)

    def forward(self, bev: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``bev`` with an independent random motion per map (shift and yaw uniform in their ranges)."""
        if self.shift_m == 0 and self.yaw_deg == 0:
            return bev
        B = bev.shape[0]
        u = (torch.rand(B, 3, generator=generator) * 2 - 1).to(bev.device)
        return self.apply(bev, u[:, :2] * self.shift_m, u[:, 2] * math.radians(self.yaw_deg))

    def extra_repr(self) -> str:
        return f"shift_m={self.shift_m:g}, yaw_deg={self.yaw_deg:g}"


class BEVRangeCut(nn.Module):
    """Random visibility limit on ``(B, C, H, W)`` BEV maps: cells farther than a range ``r`` from the camera
    read zero ("nothing seen").

    At night a front camera sees a shorter way: Stage I's maps of such frames hold the near
    lines and lose the far ones, while the training frames' maps (of images Stage I was trained on) show
    everything. Cutting the training maps at a random range teaches the structural stream to match a
    layout from its near part. ``r`` is uniform in ``[range_m, √(x_max² + y_half²)]`` (the farthest cell),
    applied to each map with probability ``p``; the distance is the camera's ground point to the cell
    centre, in the BEV frame.

    Args:
        grid: the extent of the maps (any resolution).
        range_m: the shortest visible range drawn, metres.
        p: chance that a map is cut.
    """

    def __init__(self, grid: BEVGrid = BEVGrid(), range_m: float = 15.0, p: float = 0.5) -> None:
        super().__init__()
        _check_metres("range_m", range_m)
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0 <= p <= 1:
            raise Bev2prError(f"bev_augment: range_p must lie in [0, 1], got {p!r}")
        self.grid, self.range_m, self.p = grid, float(range_m), float(p)
        self.far_m = math.hypot(max(abs(grid.x_max), abs(grid.x_min)), grid.y_half)
        self._distances: dict[tuple, Tensor] = {}  # per map shape and device: the same every step

    def distance(self, shape: tuple[int, int], device=None) -> Tensor:
        """``(H, W)`` distance of every cell centre of a map of ``shape`` from the camera, m."""
        key = (*shape, str(device))
        if key not in self._distances:
            H, W = shape
            rows = (torch.arange(H, device=device) + 0.5) / H
            cols = (torch.arange(W, device=device) + 0.5) / W
            x = self.grid.x_max - rows * (self.grid.x_max - self.grid.x_min)
            y = self.grid.y_half - cols * 2 * self.grid.y_half
            self._distances[key] = torch.hypot(x[:, None], y[None, :])
        return self._distances[key]

    def apply(self, bev: Tensor, reach: Tensor) -> Tensor:
        """``bev`` with the cells beyond ``reach`` ``(B,)`` metres zeroed."""
        seen = self.distance(tuple(bev.shape[-2:]), bev.device) <= reach.to(bev.device)[:, None, None]
        return bev * seen[:, None].to(bev.dtype)

    def forward(self, bev: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``bev`` with each map cut, with probability ``p``, at a random range."""
        if self.p == 0:
            return bev
        u = torch.rand(bev.shape[0], 2, generator=generator)
        reach = self.range_m + u[:, 0] * max(self.far_m - self.range_m, 0.0)
        return self.apply(bev, torch.where(u[:, 1] < self.p, reach, torch.full_like(reach, math.inf)))

    def extra_repr(self) -> str:
        return f"range_m={self.range_m:g}, p={self.p:g}"


class BEVAugment(nn.Module):
    """The structural stream's training augmentation (``BEV2PRModule(bev_augment=…)``): a random camera motion
    (:class:`BEVMotionAugment`), then, with ``range_m``, a random visibility limit (:class:`BEVRangeCut`).

    Args:
        grid: the extent of the maps.
        shift_m, yaw_deg: the motion's ranges.
        range_m: the shortest visible range of the cut, metres (``None``: no cut).
        range_p: chance that a map is cut (default 0.5; only with ``range_m``).
    """

    def __init__(self, grid: BEVGrid = BEVGrid(), shift_m: float = 2.0, yaw_deg: float = 10.0,
                 range_m: float | None = None, range_p: float | None = None) -> None:
        super().__init__()
        if range_m is None and range_p is not None:
            raise Bev2prError("bev_augment: range_p is the chance of the range cut, which needs range_m (the "
                              "shortest visible range, e.g. 10)")
        self.motion = BEVMotionAugment(grid, shift_m, yaw_deg)
        self.cut = BEVRangeCut(grid, range_m, 0.5 if range_p is None else range_p) if range_m is not None else None

    def forward(self, bev: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, C, H, W)`` → the same shape, each map moved (and cut) at random."""
        bev = self.motion(bev, generator=generator)
        return self.cut(bev, generator=generator) if self.cut is not None else bev


def make_bev_augment(options: dict | None, grid: BEVGrid | None) -> BEVAugment | None:
    """The :class:`BEVAugment` of ``BEV2PRModule``'s ``bev_augment`` option on the maps of ``grid`` (Stage I's;
    ``None``: no structural stream); ``None`` for no (or empty) options.

    Raises:
        Bev2prError: options without a structural stream, an unknown option or a bad value.
    """
    if not options:
        return None
    if grid is None:
        raise Bev2prError("bev_augment changes the structural stream's BEV features: it needs structural=True")
    valid = init_args(BEVAugment)[1:]  # its options, after the grid
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise Bev2prError(f"bev_augment: unknown option {', '.join(unknown)}; valid: {', '.join(valid)}")
    return BEVAugment(grid, **options)
