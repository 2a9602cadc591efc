"""Pictures of BEV maps: top-down (ground truth and prediction side by side) and projected on the image.

Maps are ``(C, H, W)`` in the BEV frame of DESIGN.md (row 0 far, column 0 left); their channels are the
classes named by ``classes`` (default all three, :data:`bev2pr.geometry.CLASSES`), each drawn in its
own colour, so pictures of a model trained on a subset of the classes follow that subset.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from bev2pr.errors import Bev2prError
from bev2pr.geometry import CLASSES, BEVGrid, apply_post

#: RGB colour of each class.
COLORS = {"lane_divider": (255, 160, 0), "ped_crossing": (40, 120, 255), "lane_boundary": (40, 200, 80)}


def _as_mask(bev: np.ndarray, classes: Sequence[str], threshold: float) -> np.ndarray:
    bev = np.asarray(bev, dtype=np.float32)
    if bev.ndim != 3 or bev.shape[0] != len(classes):
        raise Bev2prError(f"BEV maps are ({len(classes)}, H, W) with channels {tuple(classes)}, got {bev.shape}")
    return bev >= threshold


def draw_bev(gt: np.ndarray, pred: np.ndarray | None = None, threshold: float = 0.5, scale: int = 2,
             classes: Sequence[str] = CLASSES) -> np.ndarray:
    """RGB uint8 picture of a BEV map (row 0 far, camera at the bottom centre); with ``pred``, side by side.

    Args:
        gt: ``(C, H, W)`` ground truth in {0, 1} (or probabilities).
        pred: optional ``(C, H, W)`` probabilities; cells ``≥ threshold`` are drawn.
        scale: integer upscaling of the picture.
        classes: the class of each channel.
    """
    panels = []
    for name, m in [("ground truth", gt), ("prediction", pred)]:
        if m is None:
            continue
        mask = _as_mask(m, classes, threshold)
        img = np.full(mask.shape[1:] + (3,), 30, np.uint8)
        for c, cls in enumerate(classes):
            img[mask[c]] = COLORS[cls]
        img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        h, w = img.shape[:2]
        cv2.drawMarker(img, (w // 2, h - 4), (255, 255, 255), cv2.MARKER_TRIANGLE_UP, 12, 2)
        cv2.putText(img, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        for k, cls in enumerate(classes):  # legend
            cv2.putText(img, cls.replace("_", " "), (6, 36 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        COLORS[cls], 1, cv2.LINE_AA)
        panels.append(img)
    if len(panels) == 2:
        panels.insert(1, np.full((panels[0].shape[0], 4, 3), 255, np.uint8))
    return np.hstack(panels)


def draw_bev_on_image(image: np.ndarray, bev: np.ndarray, intrinsics: np.ndarray, camera_from_bev: np.ndarray,
                      grid: BEVGrid = BEVGrid(), post_rot: np.ndarray | None = None,
                      post_tran: np.ndarray | None = None, classes: Sequence[str] = CLASSES, alpha: float = 0.6,
                      threshold: float = 0.5) -> np.ndarray:
    """Project the BEV cells (on the ground, z = 0) into the camera image and tint them per class.

    Args:
        image: ``(H, W, 3)`` RGB uint8; the original image, or the resized and cropped one when
            ``post_rot`` / ``post_tran`` (its image transform) are given.
        bev: ``(C, h, w)`` map in the BEV frame of this camera (channels ``classes``).
        intrinsics: ``(3, 3)`` of the original image.
        camera_from_bev: ``(4, 4)`` BEV frame → camera frame (:func:`bev2pr.geometry.camera_from_bev`).
        grid: the map's BEV grid.
    """
    mask = _as_mask(bev, classes, threshold)
    out = image.astype(np.float32).copy()
    T = np.asarray(camera_from_bev, dtype=np.float64)
    centres = grid.cell_centres()
    H, W = image.shape[:2]
    half = grid.resolution / 2
    for c, cls in enumerate(classes):
        rows, cols = np.nonzero(mask[c])
        if not len(rows):
            continue
        xy = centres[rows, cols]
        # Each cell as a small quad on the ground, so near cells cover their true footprint.
        quads = np.stack([xy + [-half, -half], xy + [half, -half], xy + [half, half], xy + [-half, half]], axis=1)
        pts = np.concatenate([quads, np.zeros(quads.shape[:2] + (1,)), np.ones(quads.shape[:2] + (1,))], axis=2)
        cam = pts @ T.T
        ok = (cam[..., 2] > 0.5).all(axis=1)
        uvw = cam[ok][..., :3] @ np.asarray(intrinsics, dtype=np.float64).T
        uv = uvw[..., :2] / uvw[..., 2:3]
        if post_rot is not None:
            uvd = np.concatenate([uv, uvw[..., 2:3]], axis=-1)
            uv = apply_post(np.asarray(post_rot, np.float64), np.asarray(post_tran, np.float64), uvd)[..., :2]
        layer = np.zeros((H, W), np.uint8)
        inside = ((uv[..., 0] > -W) & (uv[..., 0] < 2 * W) & (uv[..., 1] > -H) & (uv[..., 1] < 2 * H)).all(axis=1)
        if inside.any():
            cv2.fillPoly(layer, list(np.round(uv[inside] * 4).astype(np.int32)), 1, shift=2)
        sel = layer > 0
        out[sel] = (1 - alpha) * out[sel] + alpha * np.asarray(COLORS[cls], np.float32)
    return out.clip(0, 255).astype(np.uint8)
