"""Frames and grids, one convention everywhere (DESIGN.md "Frames and grids").

* Global frame: nuScenes ``ego_pose`` frame, metres, z up.
* Camera heading ψ: yaw of the camera's optical axis (camera z) projected on the ground.
* Image position ``p_img = p_cam + 25 m · (cos ψ, sin ψ)``; direction ``v = p_img − p_cam``.
* BEV frame: origin at the camera's ground point, x forward along ψ, y left, z up.
* BEV grid: ``(C, 200, 200)`` at 0.25 m covering x ∈ [0, 50), y ∈ [−25, 25); row 0 is x = 50 m
  (farthest), column 0 is y = +25 m (leftmost): printed as an image the camera stands at the bottom
  centre looking up. Cell ``(r, c)`` has its centre at ``x = 50 − (r + ½)·0.25``, ``y = 25 − (c + ½)·0.25``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IMAGE_AHEAD_M = 25.0


@dataclass(frozen=True)
class BEVGrid:
    """The BEV raster: ``x`` forward from ``x_min`` to ``x_max``, ``y`` left in ``[-y_half, y_half)``."""

    x_max: float = 50.0
    x_min: float = 0.0
    y_half: float = 25.0
    resolution: float = 0.25

    @property
    def shape(self) -> tuple[int, int]:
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
