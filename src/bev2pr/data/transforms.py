"""Image transform of DESIGN.md "Images": resize (keep aspect) and crop the sky rows.

The resize + crop is carried as ``post_rot`` (3×3) and ``post_tran`` (3,), in the convention of
:mod:`bev2pr.geometry` (:func:`~bev2pr.geometry.apply_post`, :func:`~bev2pr.geometry.undo_post`), so
that lifting uses the true intrinsics. Images leave the data layer as ``uint8``: the model normalises
them with its backbone's own statistics (:mod:`bev2pr.backbone`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch


@dataclass(frozen=True)
class ResizeCrop:
    """Scale the image so that it covers ``size = (W, H)`` keeping its aspect ratio, then crop.

    With a wide image (nuScenes 1600×900 → 704×396) the crop keeps the bottom ``H`` rows, less
    ``crop_bottom`` rows above the bottom edge: the dropped rows are sky. A taller-than-wide result
    is centred horizontally.

    Args:
        size: network input ``(width, height)`` in pixels (paper: 704 × 256).
        crop_bottom: rows dropped at the bottom of the resized image (the bonnet, say); the crop keeps
            the ``height`` rows above them.
    """

    size: tuple[int, int] = (704, 256)
    crop_bottom: int = 0

    def __post_init__(self) -> None:
        size = tuple(self.size) if isinstance(self.size, (tuple, list)) else ()
        if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0
                                     for v in size):
            raise ValueError(f"image size must be (width, height) in positive pixels, e.g. (704, 256); got "
                             f"{self.size!r}")
        object.__setattr__(self, "size", (int(size[0]), int(size[1])))
        if isinstance(self.crop_bottom, bool) or not isinstance(self.crop_bottom, (int, np.integer)) \
                or self.crop_bottom < 0:
            raise ValueError(f"crop_bottom must be an integer ≥ 0 (rows kept below the crop), got {self.crop_bottom!r}")

    def params(self, width: int, height: int) -> tuple[float, int, int, tuple[int, int]]:
        """``(scale, crop_x, crop_y, resized (w, h))`` for an input of ``width × height``."""
        out_w, out_h = self.size
        s = max(out_w / width, out_h / height)
        rw, rh = max(out_w, int(round(width * s))), max(out_h, int(round(height * s)))
        crop_x = (rw - out_w) // 2
        crop_y = rh - out_h - self.crop_bottom
        if crop_y < 0 or self.crop_bottom < 0:
            raise ValueError(f"crop_bottom={self.crop_bottom} does not fit: a {width}x{height} image resized to "
                             f"{rw}x{rh} has {rh - out_h} rows to crop; use 0 ≤ crop_bottom ≤ {rh - out_h}")
        return s, crop_x, crop_y, (rw, rh)

    def matrices(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """``post_rot`` (3, 3) and ``post_tran`` (3,) for an input of ``width × height``."""
        s, cx, cy, (rw, rh) = self.params(width, height)
        sx, sy = rw / width, rh / height
        post_rot = np.diag([sx, sy, 1.0])
        # cv2.resize maps pixel centres: u' = s·(u + ½) − ½.
        post_tran = np.array([0.5 * sx - 0.5 - cx, 0.5 * sy - 0.5 - cy, 0.0])
        return post_rot, post_tran

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(H, W, 3)`` uint8 → resized and cropped uint8 image, ``post_rot``, ``post_tran``."""
        h, w = image.shape[:2]
        _, cx, cy, (rw, rh) = self.params(w, h)
        interp = cv2.INTER_AREA if rw < w else cv2.INTER_LINEAR
        out = cv2.resize(image, (rw, rh), interpolation=interp)[cy:cy + self.size[1], cx:cx + self.size[0]]
        post_rot, post_tran = self.matrices(w, h)
        return np.ascontiguousarray(out), post_rot, post_tran


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 RGB → ``(3, H, W)`` uint8 tensor (4× smaller to collate and move than float)."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous()
