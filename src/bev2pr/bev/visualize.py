"""Pictures of BEV maps: top-down (ground truth and prediction side by side) and projected on the image."""
from __future__ import annotations

import cv2
import numpy as np

from bev2pr.bev.rasterize import CLASSES
from bev2pr.data.geometry import BEVGrid, camera_from_bev

COLORS = np.array([[255, 160, 0], [40, 120, 255], [40, 200, 80]], np.float32)  # RGB per class


def _as_mask(bev: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    bev = np.asarray(bev, dtype=np.float32)
    if bev.ndim != 3 or bev.shape[0] != len(CLASSES):
        raise ValueError(f"BEV maps are ({len(CLASSES)}, H, W) in the order {CLASSES}, got {bev.shape}")
    return bev >= threshold


def draw_bev(gt: np.ndarray, pred: np.ndarray | None = None, threshold: float = 0.5, scale: int = 2) -> np.ndarray:
    """RGB uint8 picture of a BEV map (row 0 far, camera at the bottom centre); with ``pred``, side by side.

    Args:
        gt: ``(3, H, W)`` ground truth in {0, 1} (or probabilities).
        pred: optional ``(3, H, W)`` probabilities; cells ``≥ threshold`` are drawn.
        scale: integer upscaling of the picture.
    """
    panels = []
    for name, m in [("ground truth", gt), ("prediction", pred)]:
        if m is None:
            continue
        mask = _as_mask(m, threshold)
        img = np.full(mask.shape[1:] + (3,), 30, np.float32)
        for c in range(len(CLASSES)):
            img[mask[c]] = COLORS[c]
        img = img.astype(np.uint8)
        img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        h, w = img.shape[:2]
        cv2.drawMarker(img, (w // 2, h - 4), (255, 255, 255), cv2.MARKER_TRIANGLE_UP, 12, 2)
        cv2.putText(img, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(img)
    if len(panels) == 2:
        panels.insert(1, np.full((panels[0].shape[0], 4, 3), 255, np.uint8))
    return np.hstack(panels)


def draw_bev_on_image(image: np.ndarray, bev: np.ndarray, intrinsics: np.ndarray, rotation: np.ndarray,
                      translation: np.ndarray, grid: BEVGrid = BEVGrid(), alpha: float = 0.6,
                      threshold: float = 0.5) -> np.ndarray:
    """Project the BEV cells (on the ground, z = 0) into the camera image and tint them per class.

    Args:
        image: ``(H, W, 3)`` RGB uint8, the image the intrinsics belong to.
        bev: ``(3, h, w)`` map in the BEV frame of this camera pose.
        intrinsics: ``(3, 3)``; rotation: camera → global ``(3, 3)``; translation: camera centre ``(3,)``.
    """
    mask = _as_mask(bev, threshold)
    out = image.astype(np.float32).copy()
    T = camera_from_bev(np.asarray(rotation), np.asarray(translation))
    centres = grid.cell_centres()
    H, W = image.shape[:2]
    half = grid.resolution / 2
    for c in range(len(CLASSES)):
        rows, cols = np.nonzero(mask[c])
        if not len(rows):
            continue
        xy = centres[rows, cols]
        # Each cell as a small quad on the ground, so near cells cover their true footprint.
        quads = np.stack([xy + [-half, -half], xy + [half, -half], xy + [half, half], xy + [-half, half]], axis=1)
        pts = np.concatenate([quads, np.zeros(quads.shape[:2] + (1,)), np.ones(quads.shape[:2] + (1,))], axis=2)
        cam = pts @ T.T
        ok = (cam[..., 2] > 0.5).all(axis=1)
        uvw = cam[ok][..., :3] @ np.asarray(intrinsics).T
        uv = uvw[..., :2] / uvw[..., 2:3]
        layer = np.zeros((H, W), np.uint8)
        inside = ((uv[..., 0] > -W) & (uv[..., 0] < 2 * W) & (uv[..., 1] > -H) & (uv[..., 1] < 2 * H)).all(axis=1)
        if inside.any():
            cv2.fillPoly(layer, list(np.round(uv[inside] * 4).astype(np.int32)), 1, shift=2)
        sel = layer > 0
        out[sel] = (1 - alpha) * out[sel] + alpha * COLORS[c]
    return out.clip(0, 255).astype(np.uint8)
