"""Cameras of images that are not in an index: ``camera.json`` (:class:`VehicleCamera`) and the model input it makes
(see :mod:`bev2pr.app.place`)."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bev2pr.app.place.errors import PlaceBuildError
from bev2pr.data.transforms import ResizeCrop, to_tensor
from bev2pr.geometry import camera_tensors, quaternions, rotation_matrices

#: The form of ``camera.json`` (:class:`VehicleCamera`), for messages.
CAMERA_JSON = ('{"width": W, "height": H, "camera_intrinsic": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], '
               '"rotation": [w, x, y, z] camera → vehicle, "translation": [x, y, z] metres, z = 0 on the ground}')


@dataclass(frozen=True)
class VehicleCamera:
    """A pinhole camera on a vehicle, as nuScenes' ``calibrated_sensor`` holds it, with its image size.

    ``camera.json``: ``{"width": 1600, "height": 900, "camera_intrinsic": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
    "rotation": [w, x, y, z], "translation": [x, y, z]}`` — intrinsics in pixels of the full-size image; rotation
    (a quaternion) and translation of the camera (OpenCV axes: x right, y down, z forward) in a vehicle frame
    with x forward, y left, z up and z = 0 on the ground (nuScenes' ego frame). Only the camera's height and its
    tilt against the ground matter to the structural stream.

    Attributes:
        width, height: image size in pixels. intrinsics: ``(3, 3)``. rotation: ``(3, 3)`` camera → vehicle.
        translation: ``(3,)`` camera centre, metres.
    """

    width: int
    height: int
    intrinsics: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> VehicleCamera:
        """Read ``camera.json`` (class doc). Raises :class:`PlaceBuildError` naming the file and the field."""
        p = Path(path)
        fmt = CAMERA_JSON
        try:
            raw = json.loads(p.read_text())
        except OSError as err:
            raise PlaceBuildError(f"cannot read the camera file {p}: {err.strerror}") from None
        except ValueError as err:
            raise PlaceBuildError(f"camera file {p} is not valid JSON ({err}); expected {fmt}") from None
        if not isinstance(raw, dict):
            raise PlaceBuildError(f"camera file {p} must be a JSON object {fmt}")
        shapes = {"width": (), "height": (), "camera_intrinsic": (3, 3), "rotation": (4,), "translation": (3,)}
        vals = {}
        for name, shape in shapes.items():
            try:
                v = np.asarray(raw[name], dtype=np.float64)
            except KeyError:
                raise PlaceBuildError(f"camera file {p} lacks {name!r}; expected {fmt}") from None
            except (TypeError, ValueError):
                raise PlaceBuildError(f"camera file {p}: {name!r} must be numbers of shape {shape or 'scalar'}, got "
                                      f"{raw[name]!r}") from None
            if v.shape != shape or not np.all(np.isfinite(v)):
                raise PlaceBuildError(f"camera file {p}: {name!r} must be finite numbers of shape {shape or 'scalar'}, "
                                      f"got {raw[name]!r}")
            vals[name] = v
        if vals["width"] < 1 or vals["height"] < 1 or vals["width"] % 1 or vals["height"] % 1:
            raise PlaceBuildError(f"camera file {p}: width and height must be positive whole pixels")
        if np.linalg.norm(vals["rotation"]) < 1e-9:
            raise PlaceBuildError(f"camera file {p}: 'rotation' must be a unit quaternion [w, x, y, z]")
        return cls(int(vals["width"]), int(vals["height"]), vals["camera_intrinsic"],
                   rotation_matrices(vals["rotation"][None])[0], vals["translation"])

    def to_json(self) -> dict:
        """The ``camera.json`` form (rotation as a quaternion ``w, x, y, z``), for a manifest."""
        q = quaternions(self.rotation[None])[0]
        return {"width": self.width, "height": self.height, "camera_intrinsic": self.intrinsics.tolist(),
                "rotation": [float(v) for v in q], "translation": [float(v) for v in self.translation]}

    def item(self, image: np.ndarray, transform: ResizeCrop, what: str) -> dict:
        """A model input: ``image`` ``(3, h, w)`` uint8 after ``transform``, and the cameras (see
        :meth:`bev2pr.data.datasets.FrontCameraImages.item`). ``image`` is RGB ``(H, W, 3)`` of this camera's size."""
        if image.shape[1] != self.width or image.shape[0] != self.height:
            raise PlaceBuildError(f"{what} is {image.shape[1]}×{image.shape[0]} but its camera is for "
                                  f"{self.width}×{self.height} images (intrinsics are in pixels); give a camera of "
                                  f"that image size (--camera camera.json)")
        return {**plain_item(image, transform), **camera_tensors(self.intrinsics, self.rotation, self.translation,
                                                                 *transform.matrices(self.width, self.height))}


def plain_item(image: np.ndarray, transform: ResizeCrop) -> dict:
    """``{"image": (3, h, w) uint8}`` of an RGB image after ``transform`` (no camera: a model without BEV)."""
    return {"image": to_tensor(transform(image)[0])}


def read_rgb(path: str | os.PathLike, what: str = "image") -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an image file (one :class:`PlaceBuildError` when it cannot be read)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        why = "does not exist" if not Path(path).exists() else "is not an image file cv2 can read"
        raise PlaceBuildError(f"{what} {path} {why}")
    return np.ascontiguousarray(img[..., ::-1])
