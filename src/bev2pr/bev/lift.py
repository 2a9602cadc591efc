"""Lift: the camera frustum of a feature map, in the BEV frame; Splat: :class:`VoxelPooling` into the grid.

Frames (DESIGN.md): a feature cell ``(i, j)`` of stride ``s`` covers network-input pixels whose centre is
``(u', v') = ((j + ½)·s − ½, (i + ½)·s − ½)``; the network input is the original image after the resize
and crop ``post_rot`` / ``post_tran`` (:func:`bev2pr.geometry.undo_post` takes it back), the true
intrinsics ``K`` then give the camera-frame point ``d · K⁻¹ (u, v, 1)`` at depth ``d`` (along the optical
axis), and ``bev_from_camera`` carries it into the BEV frame (x forward, y left, z up, origin at the
camera's ground point).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from bev2pr.errors import Bev2prError
from bev2pr.geometry import BEVGrid, undo_post


@dataclass(frozen=True)
class DepthBins:
    """Equally spaced depths of the frustum, metres along the optical axis: ``start, start + step, … < stop``.

    Args:
        start: nearest depth, m.
        stop: end of the range (exclusive), m.
        step: spacing, m.
    """

    start: float = 4.0
    stop: float = 45.0
    step: float = 1.0

    def __post_init__(self) -> None:
        if not (0 < self.start < self.stop and self.step > 0):
            raise Bev2prError(f"DepthBins need 0 < start < stop and step > 0, got {self}")

    def values(self, device=None, dtype=torch.float32) -> Tensor:
        """``(D,)`` depths ``start, start + step, … < stop``, m."""
        return torch.arange(self.start, self.stop - 1e-9, self.step, device=device, dtype=dtype)

    def __len__(self) -> int:
        return len(self.values())


def frustum(height: int, width: int, stride: int, depths: Tensor) -> Tensor:
    """``(D, h, w, 3)`` network-input pixel coordinates and depth ``(u', v', d)`` of every frustum point."""
    dt, dev = depths.dtype, depths.device
    v = (torch.arange(height, device=dev, dtype=dt) + 0.5) * stride - 0.5
    u = (torch.arange(width, device=dev, dtype=dt) + 0.5) * stride - 0.5
    d, vv, uu = torch.meshgrid(depths, v, u, indexing="ij")
    return torch.stack([uu, vv, d], dim=-1)


def lift(points_uvd: Tensor, intrinsics: Tensor, post_rot: Tensor, post_tran: Tensor,
         bev_from_camera: Tensor) -> Tensor:
    """BEV-frame ``(B, D, h, w, 3)`` positions of the frustum ``points_uvd`` ``(D, h, w, 3)`` of each camera.

    Args:
        intrinsics: ``(B, 3, 3)`` of the original image.
        post_rot, post_tran: ``(B, 3, 3)``, ``(B, 3)`` resize + crop (original → network input).
        bev_from_camera: ``(B, 4, 4)`` camera frame → BEV frame.
    """
    B = intrinsics.shape[0]
    f32 = torch.float32  # geometry in float32 whatever the autocast
    uvd = points_uvd.to(f32)[None]
    uvd = undo_post(post_rot.to(f32)[:, None, None, None], post_tran.to(f32)[:, None, None, None], uvd)
    pix = torch.cat([uvd[..., :2] * uvd[..., 2:3], uvd[..., 2:3]], dim=-1)  # (u·d, v·d, d)
    cam = (torch.linalg.inv(intrinsics.to(f32))[:, None, None, None] @ pix[..., None])[..., 0]
    T = bev_from_camera.to(f32).view(B, 1, 1, 1, 4, 4)
    return (T[..., :3, :3] @ cam[..., None])[..., 0] + T[..., :3, 3]


class VoxelPooling(nn.Module):
    """The splat: sum the features of points into the BEV cells they fall in (all heights of a cell together).

    A point at BEV-frame ``(x, y, z)`` lands in row ``⌈(x_max − x) / res⌉ − 1`` and column
    ``⌈(y_half − y) / res⌉ − 1`` of ``grid`` — the grid's half-open cells ``[lo, hi)``
    (:meth:`BEVGrid.cell_rows_cols`, exact on a 0.25 m grid): row ``r`` holds
    ``x_max − (r+1)·res ≤ x < x_max − r·res``, column ``c`` holds ``y_half − (c+1)·res ≤ y < y_half − c·res``,
    so ``x = x_min`` and ``y = −y_half`` are in and ``x = x_max`` and ``y = y_half`` out — and points outside the
    grid or outside ``z_range`` are dropped (``floor``, not truncation: a point just past an edge is out, not in
    the edge cell). Implemented as one ``index_add_`` over the kept points, whose gradient (a gather) is exact.

    Args:
        grid: the cells to pool into.
        z_range: ``(z_min, z_max)`` heights kept, metres (``z_min ≤ z < z_max``).
    """

    def __init__(self, grid: BEVGrid, z_range: tuple[float, float] = (-10.0, 10.0)) -> None:
        super().__init__()
        self.grid, self.z_range = grid, (float(z_range[0]), float(z_range[1]))

    def cells(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """For ``(B, N, 3)`` points: flat cell index ``b·H·W + row·W + col`` of the kept points, and the
        ``(B·N,)`` mask of which points are kept."""
        B, N, _ = points.shape
        H, W = self.grid.shape
        p = points.reshape(B * N, 3)
        row, col = self.grid.cell_rows_cols(p[:, 0], p[:, 1], torch.floor)  # [lo, hi) cells, as BEVGrid.cell_index
        keep = (row >= 0) & (row < H) & (col >= 0) & (col < W) & (p[:, 2] >= self.z_range[0]) & \
               (p[:, 2] < self.z_range[1])
        batch = torch.arange(B, device=points.device).repeat_interleave(N)
        flat = (batch * (H * W) + row.long() * W + col.long())[keep]
        return flat, keep

    def forward(self, points: Tensor, features: Tensor) -> Tensor:
        """``(B, N, 3)`` BEV-frame points and their ``(B, N, C)`` features → ``(B, C, H, W)`` BEV map.

        Under ONNX export the sums are :func:`segment_sum`'s, not ``index_add_``'s: onnxruntime runs a
        ``ScatterND(reduction="add")`` over duplicate indices in threads that race, so one run in a few
        returned other sums (issue 54; onnxruntime#18048)."""
        B, N, C = features.shape
        H, W = self.grid.shape
        flat, keep = self.cells(points)
        kept = features.reshape(B * N, C)[keep]
        if torch.onnx.is_in_onnx_export():
            out = segment_sum(flat, kept, B * H * W)
        else:
            out = features.new_zeros(B * H * W, C).index_add_(0, flat, kept)
        return out.view(B, H, W, C).permute(0, 3, 1, 2).contiguous()

    def plan(self, points: Tensor, hw: tuple[int, int]) -> list[SplatPlan]:
        """For ``(B, D·h·w, 3)`` frustum points over an ``h × w`` feature map (depth-major, as :func:`frustum`
        orders them): one :class:`SplatPlan` per camera, for :meth:`pool_outer`."""
        B, N, _ = points.shape
        h, w = hw
        HW, n_pix = self.grid.shape[0] * self.grid.shape[1], h * w
        if N % n_pix:
            raise Bev2prError(f"{N} frustum points are not a whole number of {h} × {w} feature maps")
        flat, keep = self.cells(points)
        kept = keep.nonzero().squeeze(1)
        batch, src = kept // N, kept % N
        cell = flat - batch * HW
        plans = []
        for b in range(B):
            sel = batch == b
            c, s = cell[sel], src[sel]
            p = s % n_pix
            key = c * n_pix + p
            order = torch.argsort(key, stable=True)
            key = key[order]
            distinct = bool((key[1:] != key[:-1]).all()) if len(key) > 1 else True
            plans.append(SplatPlan(c[order], p[order], s[order], distinct))
        return plans

    def pool_outer(self, plans: list[SplatPlan], prob: Tensor, context: Tensor) -> Tensor:
        """The splat of ``prob ⊗ context`` without forming it: ``prob`` ``(B, D, h, w)`` weights of the frustum
        points, ``context`` ``(B, C, h, w)`` the features of their pixels, ``plans`` (one per camera,
        :meth:`plan`) where the points land → ``(B, C, H, W)``, the same sums as :meth:`forward` of the
        points and ``prob[:, d, i, j] · context[:, :, i, j]`` (to float rounding: the order of the additions
        differs).

        Without autograd (the frozen Stage I of Stage II) it is one sparse ``(B·H·W) × (B·h·w)`` matrix of
        the depth weights times the ``(B·h·w) × C`` context rows; with autograd, a gather of each kept point's
        weight and context row and one ``index_add_`` (whose gradients are gathers, as :meth:`forward`'s)."""
        B, D, h, w = prob.shape
        C = context.shape[1]
        H, W = self.grid.shape
        n_pix = h * w
        dev = prob.device
        with torch.autocast(dev.type, enabled=False):
            prob, context = prob.float(), context.float()
            rows = context.permute(0, 2, 3, 1).reshape(B * n_pix, C)
            cell = torch.cat([p.cell + b * H * W for b, p in enumerate(plans)])
            pix = torch.cat([p.pix + b * n_pix for b, p in enumerate(plans)])
            vals = prob.reshape(-1)[torch.cat([p.src + b * D * n_pix for b, p in enumerate(plans)])]
            if (torch.is_grad_enabled() and (prob.requires_grad or context.requires_grad)) or not _use_sparse(dev):
                out = rows.new_zeros(B * H * W, C).index_add_(0, cell, vals.unsqueeze(1) * rows[pix])
            else:
                if not all(p.distinct for p in plans):  # sum the points of one cell on one pixel first
                    key, inverse = torch.unique_consecutive(cell * (B * n_pix) + pix, return_inverse=True)
                    vals = vals.new_zeros(len(key)).index_add_(0, inverse, vals)
                    cell, pix = key // (B * n_pix), key % (B * n_pix)
                crow = torch.zeros(B * H * W + 1, dtype=torch.long, device=dev)
                crow[1:] = torch.bincount(cell, minlength=B * H * W).cumsum(0)
                with warnings.catch_warnings():  # "sparse CSR support is in beta"
                    warnings.simplefilter("ignore", UserWarning)
                    matrix = torch.sparse_csr_tensor(crow, pix, vals, (B * H * W, B * n_pix), check_invariants=False)
                    out = matrix @ rows
        return out.view(B, H, W, C).permute(0, 3, 1, 2).contiguous()


def segment_sum(index: Tensor, values: Tensor, size: int) -> Tensor:
    """``out[i] = Σ values[k] over index[k] = i``, ``(size, C)``, without a scatter that adds: the same sums as
    ``zeros(size, C).index_add_(0, index, values)`` (to float rounding), in a graph whose every run gives the
    same bits on any number of threads.

    The rows are sorted by ``index`` and summed by one float64 running sum, whose differences at the last row of
    each run of equal indices are the runs' sums; those are written to distinct rows (a scatter without
    reduction, which no two threads write to the same place).

    Args:
        index: ``(K,)`` int64 rows of ``out``, each in ``[0, size)``, repeats allowed.
        values: ``(K, C)`` the rows to sum.
        size: rows of ``out``.
    """
    order = torch.argsort(index)
    index, running = index[order], values[order].double().cumsum(0)
    last = torch.cat([index[1:] != index[:-1], torch.ones_like(index[:1], dtype=torch.bool)]).nonzero().squeeze(1)
    totals = running[last]
    sums = torch.cat([totals[:1], totals[1:] - totals[:-1]]).to(values.dtype)
    return values.new_zeros(size, values.shape[1]).index_put_((index[last],), sums)


@dataclass(frozen=True)
class SplatPlan:
    """Where the frustum points of one camera land (:meth:`VoxelPooling.plan`): what the splat of a depth
    distribution ⊗ context needs of the geometry, which depends on the camera only.

    ``cell`` ``(K,)``: flat cell index ``row·W + col`` of each of the ``K`` kept points, sorted (and by ``pix``
    within a cell); ``pix`` ``(K,)``: the feature-map pixel ``i·w + j`` it lies on; ``src`` ``(K,)``: its
    frustum index ``d·h·w + i·w + j``; ``distinct``: no two kept points share both cell and pixel (then the
    points are the entries of a sparse cells × pixels matrix as they are).
    """

    cell: Tensor
    pix: Tensor
    src: Tensor
    distinct: bool


def _use_sparse(device: torch.device) -> bool:
    return device.type in ("cpu", "cuda")
