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
        raise ValueError(f"classes must be a non-empty subset of {', '.join(CLASSES)} without repeats, got "
                         f"{list(classes)}")
    return tuple(c for c in CLASSES if c in classes)


@dataclass(frozen=True)
class BEVGrid:
    """The BEV raster: ``x`` forward from ``x_min`` to ``x_max``, ``y`` left in ``[-y_half, y_half)`` (metres).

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
                raise ValueError(f"BEVGrid.{name} must be a finite number, got {v!r}")
        if not (self.resolution > 0 and self.y_half > 0 and self.x_max > self.x_min):
            raise ValueError(f"BEVGrid needs resolution > 0, y_half > 0 and x_max > x_min; got {self}")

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
        """BEV-frame ``(N, 2)`` metres → continuous ``(row, col)`` (cell centres at half-integers + ½)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(self.x_max - xy[..., 0]) / self.resolution, (self.y_half - xy[..., 1]) / self.resolution],
                        axis=-1)

    def cell_centres(self) -> np.ndarray:
        """``(H, W, 2)`` BEV-frame (x, y) of every cell centre."""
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
