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

from bev2pr.data.errors import DatasetError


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
            raise DatasetError(f"image size must be (width, height) in positive pixels, e.g. (704, 256); got "
                               f"{self.size!r}")
        object.__setattr__(self, "size", (int(size[0]), int(size[1])))
        if isinstance(self.crop_bottom, bool) or not isinstance(self.crop_bottom, (int, np.integer)) \
                or self.crop_bottom < 0:
            raise DatasetError(f"crop_bottom must be an integer ≥ 0 (rows kept below the crop), "
                               f"got {self.crop_bottom!r}")

    def params(self, width: int, height: int) -> tuple[float, int, int, tuple[int, int]]:
        """``(scale, crop_x, crop_y, resized (w, h))`` for an input of ``width × height``."""
        out_w, out_h = self.size
        s = max(out_w / width, out_h / height)
        rw, rh = max(out_w, int(round(width * s))), max(out_h, int(round(height * s)))
        crop_x = (rw - out_w) // 2
        crop_y = rh - out_h - self.crop_bottom
        if crop_y < 0 or self.crop_bottom < 0:
            raise DatasetError(f"crop_bottom={self.crop_bottom} does not fit: a {width}x{height} image resized to "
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


def _check_range(name: str, value, low: float, high: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise DatasetError(f"{name} must be a number in [{low:g}, {high:g}], got {value!r}")


@dataclass(frozen=True)
class ImageAugment:
    """Random augmentation of a *training* image after :class:`ResizeCrop`, in the manner of Lift-Splat.

    The geometric part — mirror, zoom and roll about the image centre, then a shift — is one affine map
    of pixel coordinates, composed into ``post_rot`` / ``post_tran``: lifting still finds each pixel's
    true ray, so the BEV ground truth stays as it is. Pixels that come from outside the image are black.
    The photometric part (brightness, contrast, saturation, in that order, as torchvision's
    ``ColorJitter`` defines them) leaves the geometry alone. All defaults change nothing.

    Args:
        scale: ``(low, high)`` zoom factor, drawn uniformly (``> 1`` enlarges).
        rotate_deg: roll drawn uniformly in ``±rotate_deg`` degrees.
        shift: shift drawn uniformly in ``±shift`` of the width (horizontally) and of the height.
        flip: probability of a left–right mirror.
        brightness: factor drawn in ``[1 − brightness, 1 + brightness]`` (dark images: night-like light).
        contrast: blend with the image's mean grey, factor drawn in ``[1 − contrast, 1 + contrast]``.
        saturation: blend with the grey image, factor drawn in ``[1 − saturation, 1 + saturation]``.
    """

    scale: tuple[float, float] = (1.0, 1.0)
    rotate_deg: float = 0.0
    shift: float = 0.0
    flip: float = 0.0
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0

    def __post_init__(self) -> None:
        scale = tuple(self.scale) if isinstance(self.scale, (tuple, list)) else ()
        if len(scale) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in scale) \
                or not 0 < scale[0] <= scale[1] < float("inf"):
            raise DatasetError(f"augment scale must be (low, high) with 0 < low ≤ high, e.g. (0.9, 1.1); "
                               f"got {self.scale!r}")
        object.__setattr__(self, "scale", (float(scale[0]), float(scale[1])))
        _check_range("augment rotate_deg", self.rotate_deg, 0, 180)
        _check_range("augment shift", self.shift, 0, 1)
        _check_range("augment flip", self.flip, 0, 1)
        for name in ("brightness", "contrast", "saturation"):
            _check_range(f"augment {name}", getattr(self, name), 0, 1)

    def draw(self, width: int, height: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One random draw for a ``width × height`` image: the ``(2, 3)`` affine map of its pixel coordinates
        (centres at integers) and the ``(3,)`` brightness, contrast and saturation factors."""
        lin = np.diag([-1.0, 1.0]) if rng.random() < self.flip else np.eye(2)
        s = rng.uniform(*self.scale)
        a = np.deg2rad(rng.uniform(-self.rotate_deg, self.rotate_deg))
        lin = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ lin
        centre = np.array([(width - 1) / 2, (height - 1) / 2])
        t = centre - lin @ centre + rng.uniform(-self.shift, self.shift, 2) * (width, height)
        jitter = np.array([self.brightness, self.contrast, self.saturation])
        return np.concatenate([lin, t[:, None]], axis=1), rng.uniform(1 - jitter, 1 + jitter)

    def __call__(self, image: np.ndarray, post_rot: np.ndarray, post_tran: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(H, W, 3)`` uint8 RGB image and its ``post_rot`` (3, 3), ``post_tran`` (3,) → the augmented three."""
        h, w = image.shape[:2]
        m, factors = self.draw(w, h, rng)
        if not _is_identity(m):
            image = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if (factors != 1).any():
            image = _jitter(image, *factors)
        return (np.ascontiguousarray(image), *_compose(m, post_rot, post_tran))

    def cameras(self, size: tuple[int, int], post_rot: np.ndarray, post_tran: np.ndarray,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``post_rot``, ``post_tran`` of the draw that :meth:`__call__` would make from ``rng`` for an image of
        ``size = (W, H)``, without the image (the draw consumes ``rng`` alike)."""
        m, _ = self.draw(size[0], size[1], rng)
        return _compose(m, post_rot, post_tran)


def _is_identity(m: np.ndarray) -> bool:
    return bool(np.allclose(m, [[1, 0, 0], [0, 1, 0]]))


def _compose(m: np.ndarray, post_rot: np.ndarray, post_tran: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``post_rot``, ``post_tran`` followed by the pixel map ``m`` ``(2, 3)``."""
    if _is_identity(m):
        return post_rot, post_tran
    lin = np.eye(3)
    lin[:2, :2] = m[:, :2]
    return lin @ post_rot, lin @ post_tran + np.array([m[0, 2], m[1, 2], 0.0])


def _jitter(image: np.ndarray, brightness: float, contrast: float, saturation: float) -> np.ndarray:
    """torchvision's ``adjust_brightness`` → ``adjust_contrast`` → ``adjust_saturation`` on uint8 RGB."""
    grey_weights = np.array([0.299, 0.587, 0.114], np.float32)  # ITU-R 601-2, as torchvision
    x = np.clip(image.astype(np.float32) * brightness, 0, 255)
    x = np.clip(contrast * x + (1 - contrast) * float((x @ grey_weights).mean()), 0, 255)
    x = np.clip(saturation * x + (1 - saturation) * (x @ grey_weights)[..., None], 0, 255)
    return x.round().astype(np.uint8)
