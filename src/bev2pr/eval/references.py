"""Training-free reference descriptors: what a trained model should beat, and what bounds it.

- :func:`thumbnail_descriptor`: the image as a normalised 32×18 grey thumbnail, the floor of appearance (it
  finds a place seen in the same light, and little else).
- :func:`pooled_map_descriptor`: a BEV map (Stage I's predicted probabilities, or the ground-truth raster for a
  ceiling) area-pooled to ``C×10×10`` and blurred, keeping where each line lies. At initialisation the layout
  stream (:class:`bev2pr.vpr.layout.MapLayout`) computes this same descriptor.

Both are numpy in, numpy out, one row per image or map; :func:`l2_rows` normalises a stack of them. They know
no model and no dataset: the caller reads the images or the maps.
"""
from __future__ import annotations

import cv2
import numpy as np

#: (width, height) of :func:`thumbnail_descriptor`'s thumbnail.
THUMBNAIL_SIZE: tuple[int, int] = (32, 18)
#: Cells per side of :func:`pooled_map_descriptor`'s grid, and its blur (3×3 Gaussian, σ in cells).
MAP_GRID: int = 10
MAP_BLUR_SIGMA: float = 0.8


def l2_rows(x: np.ndarray) -> np.ndarray:
    """``(N, D)`` → ``(N, D)`` float32, each row of unit L2 norm (an all-zero row stays zero)."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def thumbnail_descriptor(gray: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 grey image → ``(576,)`` float32: area-resized to 32×18, zero mean, unit std."""
    if gray.ndim != 2:
        raise ValueError(f"thumbnail_descriptor takes one (H, W) grey image, not an array of shape {gray.shape}")
    t = cv2.resize(gray, THUMBNAIL_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    return (t - t.mean()) / max(float(t.std()), 1e-6)


def pooled_map_descriptor(maps: np.ndarray, grid: int = MAP_GRID) -> np.ndarray:
    """``(C, H, W)`` BEV map (BEV grid, any values) → ``(C·grid²,)`` float32: each channel area-resized to
    ``grid × grid`` and blurred with a 3×3 Gaussian of σ :data:`MAP_BLUR_SIGMA` (reflected border)."""
    if maps.ndim != 3:
        raise ValueError(f"pooled_map_descriptor takes one (C, H, W) map, not an array of shape {maps.shape}")
    return np.stack([cv2.GaussianBlur(cv2.resize(c, (grid, grid), interpolation=cv2.INTER_AREA), (3, 3),
                                      MAP_BLUR_SIGMA) for c in maps.astype(np.float32)]).ravel()


__all__ = ["MAP_BLUR_SIGMA", "MAP_GRID", "THUMBNAIL_SIZE", "l2_rows", "pooled_map_descriptor",
           "thumbnail_descriptor"]
