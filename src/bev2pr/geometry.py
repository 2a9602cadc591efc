"""Frames, grids, classes and the image transform convention: one convention everywhere (DESIGN.md).

The bottom of the house: the data, the models and the pictures import it; it imports numpy only.

* Global frame: nuScenes ``ego_pose`` frame, metres, z up.
* Camera heading ψ: yaw of the camera's optical axis (camera z) projected on the ground.
* Image position ``p_img = p_cam + 25 m · (cos ψ, sin ψ)``; direction ``v = p_img − p_cam``.
* BEV frame: origin at the camera's ground point, x forward along ψ, y left, z up.
* BEV grid: ``(C, 200, 200)`` at 0.25 m covering x ∈ [0, 50), y ∈ [−25, 25); row 0 is x = 50 m
  (farthest), column 0 is y = +25 m (leftmost): printed as an image the camera stands at the bottom
  centre looking up. Cell ``(r, c)`` has its centre at ``x = 50 − (r + ½)·0.25``, ``y = 25 − (c + ½)·0.25``.
  The grid is centred on the image position: with the index's ``ahead_m`` other than 25 m it moves
  with it (:meth:`BEVGrid.ahead`).
* Classes, in channel order: :data:`CLASSES`.
* Image transform (resize + crop) as Lift-Splat's ``post_rot`` (3×3), ``post_tran`` (3,) acting on
  pixel coordinates with depth: ``(u', v', d) = post_rot · (u, v, d) + post_tran``, where ``(u, v)`` are
  pixel coordinates of the original image (pixel centres at integers) and ``d`` the depth, unchanged.
  :func:`apply_post` and :func:`undo_post` apply it and its inverse; lifting undoes it and then uses
  the true intrinsics.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bev2pr.errors import Bev2prError

IMAGE_AHEAD_M = 25.0

#: BEV classes in channel order: 0 lane divider (``lane_divider`` + ``road_divider``), 1 pedestrian
#: crossing (``ped_crossing``), 2 lane boundary (contours of ``road_segment`` ∪ ``lane``).
CLASSES = ("lane_divider", "ped_crossing", "lane_boundary")
NUM_CLASSES = len(CLASSES)


def check_classes(classes) -> tuple[str, ...]:
    """``classes`` as a tuple in channel order; raises ``ValueError`` naming an unknown or repeated class."""
    classes = tuple(classes)
    bad = [c for c in classes if c not in CLASSES]
    if bad or not classes or len(set(classes)) != len(classes):
        raise Bev2prError(f"classes must be a non-empty subset of {', '.join(CLASSES)} without repeats, got "
                          f"{list(classes)}")
    return tuple(c for c in CLASSES if c in classes)


@dataclass(frozen=True)
class BEVGrid:
    """The BEV raster: ``x`` forward in ``[x_min, x_max)``, ``y`` left in ``[-y_half, y_half)`` (metres), in
    half-open cells ``[lo, hi)`` along both (:meth:`cell_index`).

    Args:
        x_max: far edge, m ahead of the camera's ground point (row 0).
        x_min: near edge, m (the last row).
        y_half: half width, m: the grid spans ``y ∈ [-y_half, y_half)`` (column 0 at ``+y_half``).
        resolution: cell size, m.
    """

    x_max: float = 50.0
    x_min: float = 0.0
    y_half: float = 25.0
    resolution: float = 0.25

    def __post_init__(self) -> None:
        for name in ("x_max", "x_min", "y_half", "resolution"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise Bev2prError(f"BEVGrid.{name} must be a finite number, got {v!r}")
        if not (self.resolution > 0 and self.y_half > 0 and self.x_max > self.x_min):
            raise Bev2prError(f"BEVGrid needs resolution > 0, y_half > 0 and x_max > x_min; got {self}")

    @classmethod
    def ahead(cls, ahead_m: float = IMAGE_AHEAD_M, size_m: float = 50.0, resolution: float = 0.25) -> BEVGrid:
        """The square grid of side ``size_m`` centred on the image position ``ahead_m`` ahead."""
        return cls(x_max=ahead_m + size_m / 2, x_min=ahead_m - size_m / 2, y_half=size_m / 2, resolution=resolution)

    @property
    def centre_x(self) -> float:
        """Distance of the grid centre ahead of the camera's ground point, m."""
        return (self.x_min + self.x_max) / 2

    def coarsen(self, factor: int) -> BEVGrid:
        """The same extent with cells ``factor`` times larger."""
        return BEVGrid(self.x_max, self.x_min, self.y_half, self.resolution * factor)

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, columns)``: cells along x (row 0 farthest) and along y (column 0 leftmost)."""
        return (int(round((self.x_max - self.x_min) / self.resolution)),
                int(round(2 * self.y_half / self.resolution)))

    def to_cells(self, xy: np.ndarray) -> np.ndarray:
        """BEV-frame ``(N, 2)`` metres → continuous ``(row, col)`` ``((x_max − x) / res, (y_half − y) / res)``:
        cell centres at half-integers, cell ``r`` spans ``(r, r + 1]`` of it (``[lo, hi)`` in metres, which
        run the other way), so ``floor`` of it is *not* the cell of a point on an edge: use :meth:`cell_index`."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(self.x_max - xy[..., 0]) / self.resolution, (self.y_half - xy[..., 1]) / self.resolution],
                        axis=-1)

    def cell_rows_cols(self, x, y, floor=np.floor):
        """Row and column (integer-valued floats, not yet bounded) of BEV-frame ``x``, ``y`` metres: numpy arrays,
        or torch tensors with ``floor=torch.floor`` (the splat's own lookup, :class:`bev2pr.bev.VoxelPooling`).

        Cells are half-open ``[lo, hi)`` in metres: row ``r`` holds ``x_max − (r+1)·res ≤ x < x_max − r·res``,
        column ``c`` holds ``y_half − (c+1)·res ≤ y < y_half − c·res``: ``r = ⌈(x_max − x)/res⌉ − 1``, computed
        as ``x_max/res − 1 − ⌊x/res⌋`` (and ``c`` alike) so that no difference is rounded: for a grid whose
        edges are multiples of a power-of-two resolution (0.25 m, 0.5 m, …) it is exact for every float32 or
        float64 point; otherwise to the rounding of ``x/res``. Rows ``∉ [0, H)`` or columns ``∉ [0, W)`` are
        outside the grid (``x < x_min``, ``x ≥ x_max``, ``y < −y_half``, ``y ≥ y_half``, NaN).
        """
        res = self.resolution
        out = []
        for coord, edge in ((x, self.x_max), (y, self.y_half)):
            q = edge / res
            n = round(q)
            frac = q - n if abs(q - n) > 1e-9 else 0.0  # 0 for an edge on the lattice of cells through 0
            out.append((n - 1) - floor(coord / res - frac) if frac else (n - 1) - floor(coord / res))
        return out[0], out[1]

    def cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """BEV-frame ``(..., 2)`` metres → integer ``(..., 2)`` ``(row, col)`` and the mask of points inside.

        Half-open cells ``[lo, hi)`` (:meth:`cell_rows_cols`): ``x = x_min`` and ``y = −y_half`` are inside,
        ``x = x_max`` and ``y = y_half`` outside. Points outside (or NaN) get ``(-1, -1)``.
        """
        xy = np.asarray(xy, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            rc = np.stack(self.cell_rows_cols(xy[..., 0], xy[..., 1]), axis=-1)
            h, w = self.shape
            inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
            return np.where(inside[..., None], rc, -1).astype(np.int64), inside

    def cell_centres(self) -> np.ndarray:
        """``(H, W, 2)`` BEV-frame (x, y) of every cell centre (:meth:`cell_index` maps each back to its cell)."""
        h, w = self.shape
        r, c = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
        return np.stack([self.x_max - r * self.resolution, self.y_half - c * self.resolution], axis=-1)


def camera_heading(rotation: np.ndarray) -> np.ndarray:
    """ψ (radians) of camera → global rotations ``(..., 3, 3)``: yaw of the optical axis on the ground."""
    z = np.asarray(rotation)[..., :, 2]
    return np.arctan2(z[..., 1], z[..., 0])


def image_position(translation: np.ndarray, heading: np.ndarray, ahead: float = IMAGE_AHEAD_M) -> np.ndarray:
    """``(..., 2)`` global image position ``p_cam + ahead·(cos ψ, sin ψ)``."""
    t = np.asarray(translation)[..., :2]
    return t + ahead * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


def global_from_bev(translation: np.ndarray, heading: float) -> np.ndarray:
    """4×4 transform BEV frame → global for a camera at ``translation`` with heading ψ (z = 0 ground)."""
    c, s = np.cos(heading), np.sin(heading)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = translation[0], translation[1]
    return T


def camera_from_bev(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4×4 transform BEV frame → camera frame (OpenCV axes) for one camera pose."""
    g_from_b = global_from_bev(translation, float(camera_heading(rotation)))
    cam_from_g = np.eye(4)
    cam_from_g[:3, :3] = rotation.T
    cam_from_g[:3, 3] = -rotation.T @ translation
    return cam_from_g @ g_from_b


def bev_from_camera(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4×4 transform camera frame → BEV frame (what lifting needs)."""
    return np.linalg.inv(camera_from_bev(rotation, translation))


def _inverse(m):
    return m.inverse() if hasattr(m, "inverse") else np.linalg.inv(m)


def apply_post(post_rot, post_tran, uvd):
    """Original-image ``(..., 3)`` ``(u, v, d)`` → transformed-image ``(u', v', d)`` (numpy or torch, batched).

    ``post_rot`` is ``(..., 3, 3)`` and ``post_tran`` ``(..., 3)``, broadcast against ``uvd``'s leading dims.
    """
    return (post_rot @ uvd[..., None])[..., 0] + post_tran


def undo_post(post_rot, post_tran, uvd):
    """Transformed-image ``(u', v', d)`` → original-image ``(u, v, d)``: the inverse of :func:`apply_post`."""
    return (_inverse(post_rot) @ (uvd - post_tran)[..., None])[..., 0]


# --- the camera input of the BEV stream ---------------------------------------------------------------------

#: The four camera tensors a BEV model takes after the image, in its ``forward`` order.
CAMERA_KEYS = ("intrinsics", "post_rot", "post_tran", "bev_from_camera")


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotation matrices of ``(N, 4)`` quaternions ``(w, x, y, z)`` (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def quaternions(rotations: np.ndarray) -> np.ndarray:
    """``(N, 4)`` unit quaternions ``(w, x, y, z)`` of ``(N, 3, 3)`` rotation matrices (the inverse of
    :func:`rotation_matrices`, up to the sign of ``q``)."""
    from pyquaternion import Quaternion  # numpy only

    return np.array([Quaternion(matrix=R, rtol=1e-6, atol=1e-6).elements for R in np.asarray(rotations)],
                    dtype=np.float64).reshape(-1, 4)


def camera_tensors(intrinsics: np.ndarray, rotation: np.ndarray, translation: np.ndarray, post_rot: np.ndarray,
                   post_tran: np.ndarray) -> dict:
    """The camera input of one image, float32 torch tensors keyed by :data:`CAMERA_KEYS`: ``intrinsics``
    ``(3, 3)`` (pixels of the original image), ``post_rot`` ``(3, 3)`` and ``post_tran`` ``(3,)`` (its resize and
    crop; ``ResizeCrop.matrices`` gives them), ``bev_from_camera`` ``(4, 4)`` camera frame → BEV frame of the
    camera's ``rotation`` ``(3, 3)`` and ``translation`` ``(3,)`` in a frame whose z = 0 is the ground. The one
    builder of this input: the DataModules, KITTI, ``bev2pr place`` and ``bev2pr export`` call it."""
    import torch  # the bottom of the house imports numpy only; torch is needed only here, when called

    arrays = (np.asarray(intrinsics), np.asarray(post_rot), np.asarray(post_tran),
              bev_from_camera(np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64)))
    return {k: torch.as_tensor(np.asarray(a, dtype=np.float32)) for k, a in zip(CAMERA_KEYS, arrays)}

