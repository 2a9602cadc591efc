"""Your own images and their cameras: reading an image (file, numpy, PIL), ``camera.json`` (:class:`VehicleCamera`)
and the model input they make — for ``bev2pr.load(...).describe``, ``bev2pr eval``, ``bev2pr place build
--images`` and ``bev2pr query``."""
from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import cv2
import numpy as np

from bev2pr.app.poses import PosesError, PoseTable
from bev2pr.data.transforms import ResizeCrop, to_tensor
from bev2pr.errors import Bev2prError
from bev2pr.geometry import camera_tensors, quaternions, rotation_matrices


class ImageInputError(Bev2prError):
    """An image or a camera that cannot be used (unreadable, not RGB uint8, a camera of another image size, a bad
    ``camera.json``); the message says which and what would do."""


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
        """Read ``camera.json`` (class doc). Raises :class:`ImageInputError` naming the file and the field."""
        p = Path(path)
        try:
            raw = json.loads(p.read_text())
        except OSError as err:
            raise ImageInputError(f"cannot read the camera file {p}: {err.strerror}") from None
        except ValueError as err:
            raise ImageInputError(f"camera file {p} is not valid JSON ({err}); expected {CAMERA_JSON}") from None
        return cls.from_dict(raw, f"camera file {p}")

    @classmethod
    def from_dict(cls, raw: Mapping, what: str = "camera") -> VehicleCamera:
        """A camera from the ``camera.json`` form as a mapping (class doc). Raises :class:`ImageInputError` naming
        ``what`` and the field."""
        fmt = CAMERA_JSON
        if not isinstance(raw, Mapping):
            raise ImageInputError(f"{what} must be a JSON object / mapping {fmt}, got {type(raw).__name__}")
        shapes = {"width": (), "height": (), "camera_intrinsic": (3, 3), "rotation": (4,), "translation": (3,)}
        vals = {}
        for name, shape in shapes.items():
            try:
                v = np.asarray(raw[name], dtype=np.float64)
            except KeyError:
                raise ImageInputError(f"{what} lacks {name!r}; expected {fmt}") from None
            except (TypeError, ValueError):
                raise ImageInputError(f"{what}: {name!r} must be numbers of shape {shape or 'scalar'}, got "
                                      f"{raw[name]!r}") from None
            if v.shape != shape or not np.all(np.isfinite(v)):
                raise ImageInputError(f"{what}: {name!r} must be finite numbers of shape {shape or 'scalar'}, "
                                      f"got {raw[name]!r}")
            vals[name] = v
        if vals["width"] < 1 or vals["height"] < 1 or vals["width"] % 1 or vals["height"] % 1:
            raise ImageInputError(f"{what}: width and height must be positive whole pixels")
        if np.linalg.norm(vals["rotation"]) < 1e-9:
            raise ImageInputError(f"{what}: 'rotation' must be a unit quaternion [w, x, y, z]")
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
            raise ImageInputError(f"{what} is {image.shape[1]}×{image.shape[0]} but its camera is for "
                                  f"{self.width}×{self.height} images (intrinsics are in pixels); give a camera of "
                                  f"that image size (--camera camera.json)")
        return {**plain_item(image, transform), **camera_tensors(self.intrinsics, self.rotation, self.translation,
                                                                 *transform.matrices(self.width, self.height))}


def plain_item(image: np.ndarray, transform: ResizeCrop) -> dict:
    """``{"image": (3, h, w) uint8}`` of an RGB image after ``transform`` (no camera: a model without BEV)."""
    return {"image": to_tensor(transform(image)[0])}


def read_rgb(path: str | os.PathLike, what: str = "image") -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an image file (one :class:`ImageInputError` when it cannot be read)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        why = "does not exist" if not Path(path).exists() else "is not an image file cv2 can read"
        raise ImageInputError(f"{what} {path} {why}")
    return np.ascontiguousarray(img[..., ::-1])


#: An image: RGB ``(H, W, 3)`` uint8 numpy array, a PIL image, or an image file.
ImageLike = Union[np.ndarray, "PIL.Image.Image", str, os.PathLike]  # noqa: F821 - PIL is not imported here
#: A camera: a :class:`VehicleCamera`, a mapping in the ``camera.json`` form, or a ``camera.json`` file.
CameraLike = VehicleCamera | Mapping | str | os.PathLike


def as_rgb(image: Any, what: str) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an :data:`ImageLike` (a file is read; a PIL image converted to RGB)."""
    if isinstance(image, (str, os.PathLike)):
        return read_rgb(image, what)
    if hasattr(image, "convert") and hasattr(image, "size"):  # PIL.Image.Image, without importing PIL
        return np.asarray(image.convert("RGB"))
    if not isinstance(image, np.ndarray):
        raise ImageInputError(f"{what} is a {type(image).__name__}; give an RGB (H, W, 3) uint8 numpy array, a PIL "
                              f"image or an image file")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        hint = " (multiply floats in [0, 1] by 255 and cast to uint8)" if np.issubdtype(image.dtype, np.floating) \
            else ""
        raise ImageInputError(f"{what} is a {image.dtype} array of shape {image.shape}; give RGB (H, W, 3) uint8"
                              f"{hint}")
    return image


def as_camera(camera: Any, what: str = "camera") -> VehicleCamera:
    """The :class:`VehicleCamera` of a :data:`CameraLike`."""
    if isinstance(camera, VehicleCamera):
        return camera
    if isinstance(camera, (str, os.PathLike)):
        return VehicleCamera.from_json(camera)
    if isinstance(camera, Mapping):
        return VehicleCamera.from_dict(camera, what)
    raise ImageInputError(f"{what} is a {type(camera).__name__}; give a camera.json file, a mapping {CAMERA_JSON}, "
                          f"or a VehicleCamera")


def model_items(images: Iterable[Any], cameras: Sequence[VehicleCamera] | None, transform: ResizeCrop,
                names: Sequence[str] | None = None) -> Iterator[dict]:
    """The model inputs of ``images`` (:data:`ImageLike`, read one at a time), each after ``transform``, with its
    camera where ``cameras`` is given (one per image); ``names`` name the images in messages."""
    for i, image in enumerate(images):
        what = names[i] if names is not None else f"image {i}"
        rgb = as_rgb(image, what)
        yield plain_item(rgb, transform) if cameras is None else cameras[i].item(rgb, transform, what)


def folder_cameras(table: PoseTable, camera: str | os.PathLike | None) -> list[VehicleCamera] | None:
    """One camera per image of a ``poses.csv`` folder: its ``camera`` column (``camera.json`` files relative to the
    folder), else ``camera`` (a ``camera.json`` file), else the folder's own ``camera.json``; ``None`` without any."""
    if "camera" in table.columns:
        parsed: dict[str, VehicleCamera] = {}
        out = []
        for line, name in enumerate(table.columns["camera"], start=2):
            if not name:
                raise PosesError(f"{table.path}: line {line}: camera is empty; name a camera.json (relative to "
                                 f"{table.folder}) on every line, or drop the column")
            if name not in parsed:
                parsed[name] = VehicleCamera.from_json(table.folder / name)
            out.append(parsed[name])
        return out
    path = Path(camera) if camera is not None else table.folder / "camera.json"
    if camera is None and not path.is_file():
        return None
    return [VehicleCamera.from_json(path)] * len(table)
