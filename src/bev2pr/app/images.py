"""Your own images and their cameras: reading an image (file, numpy, PIL), ``camera.json`` (:class:`VehicleCamera`)
and the model input they make — for ``bev2pr.load(...).describe``, ``bev2pr eval``, ``bev2pr place build
--images`` and ``bev2pr query``."""
from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import tempfile
import threading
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
from bev2pr.utils.warn import warn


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

    def __post_init__(self) -> None:
        k = np.asarray(self.intrinsics, dtype=np.float64)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise ImageInputError(f"VehicleCamera: intrinsics must be finite numbers of shape (3, 3), got "
                                  f"{self.intrinsics!r}")
        check_intrinsics(k, "VehicleCamera")

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> VehicleCamera:
        """Read ``camera.json`` (class doc). Raises :class:`ImageInputError` naming the file and the field."""
        p = Path(path)
        try:
            raw = json.loads(p.read_bytes())  # bytes: json finds UTF-8 (with or without a BOM) or UTF-16 itself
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
        check_intrinsics(vals["camera_intrinsic"], what)
        return cls(int(vals["width"]), int(vals["height"]), vals["camera_intrinsic"],
                   rotation_matrices(vals["rotation"][None])[0], vals["translation"])

    def to_json(self) -> dict:
        """The ``camera.json`` form (rotation as a quaternion ``w, x, y, z``), for a manifest."""
        q = quaternions(self.rotation[None])[0]
        return {"width": self.width, "height": self.height, "camera_intrinsic": self.intrinsics.tolist(),
                "rotation": [float(v) for v in q], "translation": [float(v) for v in self.translation]}

    def check_fits(self, image: np.ndarray, what: str) -> None:
        """Raise :class:`ImageInputError` naming ``what`` unless ``image`` ``(H, W, 3)`` is of this camera's size."""
        if image.shape[1] != self.width or image.shape[0] != self.height:
            raise ImageInputError(f"{what} is {image.shape[1]}×{image.shape[0]} but its camera is for "
                                  f"{self.width}×{self.height} images (intrinsics are in pixels); give a camera of "
                                  f"that image size (--camera camera.json)")

    def item(self, image: np.ndarray, transform: ResizeCrop, what: str) -> dict:
        """A model input: ``image`` ``(3, h, w)`` uint8 after ``transform``, and the cameras (see
        :meth:`bev2pr.data.datasets.FrontCameraImages.item`). ``image`` is RGB ``(H, W, 3)`` of this camera's size."""
        self.check_fits(image, what)
        return {**plain_item(image, transform), **camera_tensors(self.intrinsics, self.rotation, self.translation,
                                                                 *transform.matrices(self.width, self.height))}


def check_intrinsics(k: np.ndarray, what: str = "camera") -> None:
    """Raise :class:`ImageInputError` naming ``what`` unless the ``(3, 3)`` finite ``k`` is a pinhole camera's
    intrinsics in pixels, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0`` (so it can be inverted:
    the structural stream lifts each pixel through ``K⁻¹``); the skew ``s`` may be anything."""
    form = "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels of the full-size image"
    if not np.allclose(k[2], [0.0, 0.0, 1.0], rtol=0.0, atol=1e-9) or abs(k[1, 0]) > 1e-9:
        transposed = " (transposed? cx, cy belong in the last column)" if np.allclose(k[:2, 2], 0.0) \
            and np.allclose(k.T[2], [0.0, 0.0, 1.0]) else ""
        raise ImageInputError(f"{what}: 'camera_intrinsic' is {k.tolist()}, not a pinhole matrix {form}"
                              f"{transposed}; a camera.json holds {CAMERA_JSON}")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise ImageInputError(f"{what}: 'camera_intrinsic' has focal lengths fx = {k[0, 0]:g}, fy = {k[1, 1]:g}; "
                              f"both must be positive pixels ({form}, e.g. fx = fy = 1266 for nuScenes' 1600×900 "
                              f"front camera); a camera.json holds {CAMERA_JSON}")


def plain_item(image: np.ndarray, transform: ResizeCrop) -> dict:
    """``{"image": (3, h, w) uint8}`` of an RGB image after ``transform`` (no camera: a model without BEV)."""
    return {"image": to_tensor(transform(image)[0])}


def jpeg_complete(path: str | os.PathLike) -> bool:
    """Whether a file is not a JPEG cut short (:func:`jpeg_data_complete`). Cheap: a complete JPEG ends with the
    end-of-image marker, and just its first and last two bytes are read; only a file that does not is read whole."""
    with open(path, "rb") as f:
        if f.read(2) != b"\xff\xd8":
            return True  # not a JPEG
        f.seek(0, os.SEEK_END)
        if f.tell() >= 4:
            f.seek(-2, os.SEEK_END)
            if f.read(2) == b"\xff\xd9":
                return True
        f.seek(0)
        return jpeg_data_complete(f.read())


def jpeg_data_complete(data: bytes) -> bool:
    """Whether encoded image bytes are not a JPEG cut short: ``False`` only for a JPEG with no end-of-image marker
    after its first scan (cv2 decodes such a file, grey where the bytes stopped, and only libjpeg's ``Premature end
    of JPEG file`` on stderr says so). The segments are walked, so an EXIF thumbnail's marker does not count."""
    if data[:2] != b"\xff\xd8":
        return True  # not a JPEG
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return True  # not a marker where one should be: leave the judgement to the decoder
        marker = data[pos + 1]
        if marker == 0xFF:  # a fill byte
            pos += 1
        elif marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            pos += 2
        elif marker == 0xD9:
            return True
        elif marker == 0xDA:  # the first scan: the entropy-coded data holds no FF D9 but the end-of-image marker
            return data.find(b"\xff\xd9", pos + 2 + int.from_bytes(data[pos + 2:pos + 4], "big")) != -1
        else:
            pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return False  # the header segments run past the end of the file


#: What OpenCV's log puts before a message (``[ WARN:0@4.2] global grfmt_png.cpp:678 read_from_io ``).
OPENCV_LOG_PREFIX = re.compile(r"^\[ ?[A-Z]+:[^]]*\] (global )?\S+:\d+ \S+ ", re.MULTILINE)
#: One decode at a time may redirect file descriptor 2: it is the process's, and two redirections that overlap
#: would restore each other's.
_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def decoder_messages() -> Iterator[list[str]]:
    """The lines C code inside (libjpeg's ``Corrupt JPEG data …``, libpng's ``libpng error: …``, OpenCV's log)
    writes to file descriptor 2, collected into the list it gives instead of shown: a command's stderr keeps to its
    own one line, and the caller names the file the lines are about."""
    said: list[str] = []
    with _STDERR_LOCK, tempfile.TemporaryFile() as sink:
        try:
            if sys.stderr is not None:
                sys.stderr.flush()  # Python's own pending text goes to the real stderr, not to the sink
            saved = os.dup(2)
        except (OSError, ValueError):  # no stderr to keep clean (closed, or a GUI process without one)
            saved = None
        if saved is not None:
            os.dup2(sink.fileno(), 2)
        try:
            yield said
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
            sink.seek(0)
            text = OPENCV_LOG_PREFIX.sub("", sink.read().decode(errors="replace"))
            said += [line.strip() for line in text.splitlines() if line.strip()]


def _cut_short(label: str, size: int) -> str:
    return (f"{label} is a JPEG cut short ({size} bytes, no end-of-image marker: an interrupted copy or download?); "
            f"the rest of the picture would be grey: copy it again, or remove it")


def _decoded(img: np.ndarray | None, said: list[str], label: str, why: str, guess: str, fix: str = "") -> np.ndarray:
    """RGB of what cv2 decoded, or :class:`ImageInputError` ``label why (reason); fix``, the reason the decoder's
    own first line where it said one, else ``guess``; a decoder's complaint about an image it did decode becomes
    one warning that names it."""
    if img is None:
        raise ImageInputError(f"{label} {why} ({said[0] if said else guess})" + (f"; {fix}" if fix else ""))
    if said:
        warn(f"{label}: the decoder says {'; '.join(said)!r}; cv2 read it anyway: check that the picture is whole")
    return np.ascontiguousarray(img[..., ::-1])


def read_rgb(path: str | os.PathLike, what: str = "image") -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an image file, as ``cv2.imread(IMREAD_COLOR)`` reads it (a 16-bit file is scaled
    to 8 bits, ``v / 256``). What the decoder prints is kept off stderr (:func:`decoder_messages`): a complaint
    about an image it still decodes (``Corrupt JPEG data``) is a ``UserWarning`` naming the file.

    Raises:
        ImageInputError: a missing file, a folder, a file cv2 cannot decode, or a JPEG cut short
            (:func:`jpeg_complete`), naming the file.
        OSError: a file that cannot be opened (``Permission denied``)."""
    p = Path(path)
    label = str(path) if what == str(path) else f"{what} {path}"
    if not p.is_file():
        raise ImageInputError(f"{label} {'is a folder, not an image file' if p.is_dir() else 'does not exist'}")
    if not jpeg_complete(p):  # before cv2, which would decode it and let libjpeg print its own warning
        raise ImageInputError(_cut_short(label, p.stat().st_size))
    with decoder_messages() as said:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return _decoded(img, said, label, "is not an image file cv2 can read", "not an image, or cut short")


#: Encoded image bytes: an image file's content (``open(path, "rb").read()``, an HTTP response's body).
ImageBytes = bytes | bytearray | memoryview
#: What an image may be, for messages.
IMAGE_FORMS = "an RGB (H, W, 3) uint8 numpy array, a PIL image, an image file or its bytes"


def decode_rgb(data: ImageBytes, what: str = "image") -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an image file's bytes, decoded by ``cv2.imdecode`` as :func:`read_rgb` decodes
    the file (the same pixels).

    Raises:
        ImageInputError: bytes cv2 cannot decode (named when they spell the path of a file: give it as ``str``),
            or a JPEG cut short."""
    data = bytes(data)
    if not jpeg_data_complete(data):
        raise ImageInputError(_cut_short(what, len(data)))
    with decoder_messages() as said:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    guess = "they spell a file's path: give it as a str" if len(data) < 4096 and os.path.isfile(data) \
        else "not an image file's content, or cut short"
    return _decoded(img, said, what, f"is {len(data)} bytes that cv2 cannot decode as an image", guess,
                    "give the bytes of an image file (open(path, 'rb').read()), its path, an RGB (H, W, 3) uint8 "
                    "numpy array or a PIL image")


def a_type(value: Any) -> str:
    """``a list``, ``an int``: the type of ``value`` with its article, for messages."""
    name = type(value).__name__
    return f"{'an' if name[0].lower() in 'aeiou' else 'a'} {name}"


#: An image: RGB ``(H, W, 3)`` uint8 numpy array, a PIL image, an image file, or an image file's bytes.
ImageLike = Union[np.ndarray, "PIL.Image.Image", str, os.PathLike, ImageBytes]  # noqa: F821 - PIL is not imported
#: A camera: a :class:`VehicleCamera`, a mapping in the ``camera.json`` form, or a ``camera.json`` file.
CameraLike = VehicleCamera | Mapping | str | os.PathLike


def as_rgb(image: Any, what: str) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an :data:`ImageLike` (a file is read, bytes decoded, a PIL image converted)."""
    if isinstance(image, (str, os.PathLike)):
        return read_rgb(image, what)
    if isinstance(image, ImageBytes):
        return decode_rgb(image, what)
    if hasattr(image, "convert") and hasattr(image, "size"):  # PIL.Image.Image, without importing PIL
        return pil_rgb(image, what)
    if not isinstance(image, np.ndarray):
        raise ImageInputError(f"{what} is {a_type(image)}; give {IMAGE_FORMS}")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        hint = " (multiply floats in [0, 1] by 255 and cast to uint8)" if np.issubdtype(image.dtype, np.floating) \
            else " (16 bits: divide by 256, as cv2 reads a 16-bit file)" if image.dtype == np.uint16 else ""
        raise ImageInputError(f"{what} is a {image.dtype} array of shape {image.shape}; give RGB (H, W, 3) uint8"
                              f"{hint}")
    return image


#: PIL modes of 16-bit grey images: scaled to 8 bits as ``cv2.imread`` scales a 16-bit file (``v >> 8``).
PIL_16_BIT = ("I;16", "I;16L", "I;16B", "I;16N")
#: PIL modes refused: 32-bit integers and floats have no one range to scale from.
PIL_REFUSED = ("I", "F")


def pil_rgb(image: Any, what: str) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of a PIL image: any mode PIL converts to RGB (``RGB``, ``RGBA``, ``L``, ``P``,
    ``CMYK`` …), and 16-bit grey (:data:`PIL_16_BIT`) scaled by 1/256 as ``cv2.imread`` reads the same file (so
    it gives the file's descriptor; PIL's own conversion would clip it to white). Modes ``I`` and ``F``
    (:data:`PIL_REFUSED`) are an :class:`ImageInputError`, as is a file PIL cannot decode (one cut short)."""
    mode = getattr(image, "mode", "?")
    if mode in PIL_REFUSED:
        kind = "32-bit integers" if mode == "I" else "floats"
        raise ImageInputError(f"{what} is a PIL image of mode {mode!r} ({kind}), which has no one range to scale to "
                              f"8 bits; give mode RGB or L (8 bits) or I;16 "
                              f"(16 bits, scaled by 1/256 as cv2 reads a 16-bit file), or the image file itself")
    try:
        if mode in PIL_16_BIT:
            grey = (np.asarray(image).astype(np.uint16) >> 8).astype(np.uint8)
            return np.ascontiguousarray(np.repeat(grey[..., None], 3, axis=2))
        return np.asarray(image.convert("RGB"))
    except (OSError, ValueError) as err:  # PIL: "image file is truncated", "conversion not supported"
        raise ImageInputError(f"{what}: the PIL image (mode {mode!r}) cannot be read as RGB ({err}); give the image "
                              f"file, or an RGB (H, W, 3) uint8 array") from None


def as_camera(camera: Any, what: str = "camera") -> VehicleCamera:
    """The :class:`VehicleCamera` of a :data:`CameraLike`."""
    if isinstance(camera, VehicleCamera):
        return camera
    if isinstance(camera, (str, os.PathLike)):
        return VehicleCamera.from_json(camera)
    if isinstance(camera, Mapping):
        return VehicleCamera.from_dict(camera, what)
    raise ImageInputError(f"{what} is {a_type(camera)}; give a camera.json file, a mapping {CAMERA_JSON}, "
                          f"or a VehicleCamera")


def model_items(images: Iterable[Any], cameras: Sequence[VehicleCamera] | None, transform: ResizeCrop,
                names: Sequence[str] | None = None) -> Iterator[dict]:
    """The model inputs of ``images`` (:data:`ImageLike`, read one at a time), each after ``transform``, with its
    camera where ``cameras`` is given (one per image); ``names`` name the images in messages."""
    small = []
    for i, image in enumerate(images):
        what = names[i] if names is not None else f"image {i}"
        rgb = as_rgb(image, what)
        if cameras is not None:
            cameras[i].check_fits(rgb, what)
        if check_size(rgb, transform, what, warned=len(small)):
            small.append(what)
        yield plain_item(rgb, transform) if cameras is None else cameras[i].item(rgb, transform, what)
    if len(small) > SIZE_WARNINGS:
        warn(f"{len(small)} images in all are too small or too narrow for the checkpoint's "
             f"{transform.size[0]}×{transform.size[1]} input (the first {SIZE_WARNINGS} were named: "
             f"{', '.join(small[:SIZE_WARNINGS])})")


#: A side under this many pixels holds too little of a place for a descriptor (the checkpoint's resize blows it up
#: to its input, e.g. 704×256): warned.
MIN_SIDE = 32
#: ``ResizeCrop`` scales an image to cover the checkpoint's input and crops the rest: one whose aspect ratio is this
#: many times the input's (or more) keeps at most 1/8 of its width or height — warned, the descriptor is of a sliver.
WARN_CROP = 8
#: … and at 64 times the crop keeps at most 1/64 of it, after a resize to 64× the input's pixels: refused.
REFUSE_CROP = 64
#: Size warnings named one by one in a call of :func:`model_items`; the rest are counted in one more.
SIZE_WARNINGS = 3


def check_size(rgb: np.ndarray, transform: ResizeCrop, what: str, warned: int = 0) -> bool:
    """Whether ``rgb`` is too small (:data:`MIN_SIDE`) or too narrow (:data:`WARN_CROP`) for ``transform``: a
    ``UserWarning`` naming it and its size (while ``warned`` < :data:`SIZE_WARNINGS`).

    Raises:
        ImageInputError: an aspect ratio :data:`REFUSE_CROP` times the input's or more (the model would see a
            sliver of it, after a resize to that many times the input's memory)."""
    h, w = rgb.shape[:2]
    out_w, out_h = transform.size
    s = max(out_w / w, out_h / h)
    kept = min(out_w / (w * s), out_h / (h * s))  # the fraction of the width (or height) the crop keeps
    side = "width" if out_w / (w * s) < 1 else "height"
    if kept <= 1 / REFUSE_CROP:
        raise ImageInputError(f"{what} is {w}×{h} pixels: the checkpoint's {out_w}×{out_h} input would keep 1/"
                              f"{1 / kept:.0f} of its {side} (ResizeCrop scales an image to cover the input and crops "
                              f"the rest); crop it to an aspect ratio nearer {out_w}:{out_h} first")
    if min(w, h) >= MIN_SIDE and kept > 1 / WARN_CROP:
        return False
    if warned < SIZE_WARNINGS:
        why = (f"a side under {MIN_SIDE} px holds too little of a place (it is resized to the checkpoint's "
               f"{out_w}×{out_h} input)") if min(w, h) < MIN_SIDE else \
            (f"the checkpoint's {out_w}×{out_h} input keeps 1/{1 / kept:.0f} of its {side} (ResizeCrop scales an "
             f"image to cover the input and crops the rest)")
        warn(f"{what} is {w}×{h} pixels: {why}; its descriptor says little about the place")
    return True


def folder_cameras(table: PoseTable, camera: str | os.PathLike | None) -> list[VehicleCamera] | None:
    """One camera per image of a ``poses.csv`` folder: its ``camera`` column (``camera.json`` files relative to the
    folder), else ``camera`` (a ``camera.json`` file, ``--camera``), else the folder's own ``camera.json``; ``None``
    without any.

    Raises:
        PosesError: both a ``camera`` column and ``camera``: which of the two is meant cannot be told (a column
            is there for a folder of several rigs, where one file for all would be wrong), so neither is taken.
        ImageInputError: a ``camera.json`` that cannot be read or is no pinhole camera.
    """
    if "camera" in table.columns and camera is not None:
        raise PosesError(f"--camera {camera} was given, and {table.path} has a camera column too (a camera.json per "
                         f"image); give one of the two: drop --camera to use the column, or drop the column to use "
                         f"{camera} for every image")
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
