"""``bev2pr place build|add|info`` and ``bev2pr query``: a place database from a Stage II model, and its queries.

A top-level wiring module (like :mod:`bev2pr.report`): it reads a Stage II checkpoint (``weights_only``), the
VPR-NuScenes index and images through ``bev2pr.data``, runs :class:`~bev2pr.vpr.BEV2PRModule`, and hands plain
arrays to :class:`bev2pr.place.PlaceDatabase`, which knows neither.

Where places come from (:class:`PlaceSource`):

* ``index`` — a split of a dataroot's index (``--dataroot D --index-dir I --split test``; both default to the
  checkpoint's own data): each sample's image through the checkpoint's image transform; pose = the index's image
  position ``x, y`` and ``heading_deg``, with its scene, location and timestamp;
* ``predictions`` — the ``descriptors.npy`` + ``tokens.csv`` of ``bev2pr vpr predict`` (rows named by sample
  tokens of that index); the first sample is embedded again and must match, so that the recorded model is the one
  that made them;
* ``images`` — a folder of images with ``poses.csv``: header ``image,x,y,heading_deg`` (image paths relative to
  the folder; heading may be empty), optional columns ``token`` (default: the image path), ``scene``,
  ``location``, ``timestamp``. A structural (BEV) model needs the camera: ``--camera camera.json``
  (:class:`Camera`), one rig for the whole folder.

A query image needs its camera too when the model has the structural stream: an image of the database's
dataroot (a path under it, or a sample token) takes it from the index; an image of an ``images`` source from that
source's camera; any other image from ``--camera-from TOKEN`` (a sample of the database's index shot by the same
rig at the same image size) or ``--camera camera.json``.
"""
from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bev2pr.place.database import PlaceDatabase, PlaceDatabaseError, parse_index_type

if TYPE_CHECKING:
    from bev2pr.data.index import VPRIndex
    from bev2pr.data.transforms import ResizeCrop
    from bev2pr.vpr.checkpoint import Stage2Checkpoint, state_dict_sha256  # loaded by __getattr__ below
    from bev2pr.vpr.module import BEV2PRModule

CAMERA_KEYS = ("intrinsics", "post_rot", "post_tran", "bev_from_camera")
SPLITS = ("train", "val", "test", "bev_only", "all")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
#: Relative L2 gap allowed between a stored prediction and its re-embedding (float16 feature caches, GPU vs CPU).
PREDICTION_TOLERANCE = 0.05
#: The form of ``camera.json`` (:class:`Camera`), for messages.
CAMERA_JSON = ('{"width": W, "height": H, "camera_intrinsic": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], '
               '"rotation": [w, x, y, z] camera → vehicle, "translation": [x, y, z] metres, z = 0 on the ground}')


class PlaceBuildError(PlaceDatabaseError):
    """A checkpoint, source, camera or query image that cannot be used; the message says what would do."""


# --- the model ------------------------------------------------------------------------------------------------

# The checkpoint reader lives with the model (bev2pr.vpr.checkpoint); importing it costs torch and Lightning, so
# these names of this module load it on first use.
_FROM_VPR = {"Stage2Checkpoint", "state_dict_sha256"}


def __getattr__(name: str) -> Any:
    if name in _FROM_VPR:
        import bev2pr.vpr.checkpoint

        return getattr(bev2pr.vpr.checkpoint, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _checked(call, *args):
    """``call(*args)``, its :class:`bev2pr.vpr.CheckpointError` raised as a :class:`PlaceBuildError`."""
    from bev2pr.vpr.module import CheckpointError

    try:
        return call(*args)
    except CheckpointError as err:
        raise PlaceBuildError(str(err)) from None


def _transform(ck: Stage2Checkpoint) -> ResizeCrop:
    """The image transform the model was trained with (the DataModule's; default ``ResizeCrop()``)."""
    from bev2pr.data.transforms import ResizeCrop
    from bev2pr.utils.config import as_config

    raw = _checked(ck.transform_params)
    return as_config(ResizeCrop, raw, "transform") if raw is not None else ResizeCrop()


def _model_record(ck: Stage2Checkpoint) -> dict:
    """The database manifest's ``model``: ``sha256`` (of the weights), ``checkpoint`` (absolute), ``aggregator``,
    ``structural``, ``descriptor_dim``, ``transform``."""
    from bev2pr.utils.config import plain

    return {"sha256": ck.sha256, "checkpoint": str(ck.path.absolute()), "aggregator": ck.hparams.get("aggregator"),
            "structural": ck.structural, "descriptor_dim": ck.descriptor_dim, "transform": plain(_transform(ck))}


def read_stage2(path: str | os.PathLike) -> Stage2Checkpoint:
    """Read a Stage II checkpoint of ``bev2pr vpr fit`` (:func:`bev2pr.vpr.read_stage2_checkpoint`,
    ``weights_only``).

    Raises:
        PlaceBuildError: a missing or unreadable file, a Stage I or foreign checkpoint.
    """
    from bev2pr.vpr.checkpoint import read_stage2_checkpoint

    return _checked(read_stage2_checkpoint, path, "a place database")


def load_model(ck: Stage2Checkpoint, device: str = "cpu") -> BEV2PRModule:
    """The :class:`~bev2pr.vpr.BEV2PRModule` of a checkpoint, its weights loaded, in eval mode on ``device``
    (:meth:`bev2pr.vpr.Stage2Checkpoint.module`: built from the hyper-parameters alone, no Stage I file, no
    ImageNet file, no feature cache).

    Raises:
        PlaceBuildError: a module that cannot be rebuilt, or weights that do not fit it.
    """
    return _checked(ck.module).to(device)


def default_device() -> str:
    """``cuda`` when a GPU is there, else ``cpu``."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def embed(model: BEV2PRModule, items: Sequence[dict], batch_size: int = 16, progress: bool = False,
          desc: str = "bev2pr: describing images") -> np.ndarray:
    """``(N, D)`` float32 fused descriptors of items holding ``image`` ``(3, H, W)`` uint8 and the cameras."""
    import torch
    from tqdm.auto import tqdm

    device = next(model.parameters()).device
    out = []
    with torch.no_grad():
        for start in tqdm(range(0, len(items), batch_size), desc=desc, unit="batch", disable=not progress):
            chunk = items[start:start + batch_size]
            batch = {k: torch.stack([it[k] for it in chunk]).to(device) for k in ("image", *CAMERA_KEYS)
                     if k in chunk[0]}
            cams = [batch[k] for k in CAMERA_KEYS] if model.net.structural else []
            out.append(model.net(batch["image"], *cams).fused.float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.hparams.descriptor_dim), np.float32)


def _embed_loader(model: BEV2PRModule, loader, progress: bool) -> np.ndarray:
    import torch
    from tqdm.auto import tqdm

    device = next(model.parameters()).device
    out = []
    with torch.no_grad():
        for batch in tqdm(loader, desc="bev2pr place: describing images", unit="batch", disable=not progress):
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            out.append(model(batch).fused.float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.hparams.descriptor_dim), np.float32)


# --- cameras --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Camera:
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
    def from_json(cls, path: str | os.PathLike) -> Camera:
        """Read ``camera.json`` (class doc). Raises :class:`PlaceBuildError` naming the file and the field."""
        from bev2pr.data.index import rotation_matrices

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
        from pyquaternion import Quaternion

        q = Quaternion(matrix=self.rotation, rtol=1e-6, atol=1e-6).elements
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
                                                                 transform, self.width, self.height)}


def plain_item(image: np.ndarray, transform: ResizeCrop) -> dict:
    """``{"image": (3, h, w) uint8}`` of an RGB image after ``transform`` (no camera: a model without BEV)."""
    from bev2pr.data.transforms import to_tensor

    return {"image": to_tensor(transform(image)[0])}


def camera_tensors(intrinsics: np.ndarray, rotation: np.ndarray, translation: np.ndarray, transform: ResizeCrop,
                   width: int, height: int) -> dict:
    """``intrinsics`` (3, 3), ``post_rot`` (3, 3), ``post_tran`` (3,), ``bev_from_camera`` (4, 4) float tensors."""
    import torch

    from bev2pr.geometry import bev_from_camera

    post_rot, post_tran = transform.matrices(int(width), int(height))
    return {"intrinsics": torch.from_numpy(np.asarray(intrinsics)).float(),
            "post_rot": torch.from_numpy(post_rot).float(), "post_tran": torch.from_numpy(post_tran).float(),
            "bev_from_camera": torch.from_numpy(bev_from_camera(np.asarray(rotation), np.asarray(translation))).float()}


def read_rgb(path: str | os.PathLike, what: str = "image") -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an image file (one :class:`PlaceBuildError` when it cannot be read)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        why = "does not exist" if not Path(path).exists() else "is not an image file cv2 can read"
        raise PlaceBuildError(f"{what} {path} {why}")
    return np.ascontiguousarray(img[..., ::-1])


# --- where places come from -----------------------------------------------------------------------------------

@dataclass
class PlaceSource:
    """What to add to a database (module doc): ``kind`` ``index``, ``predictions`` or ``images``.

    Attributes:
        dataroot, index_dir, version, split: the index source (and the index of a predictions source);
            ``None`` takes the checkpoint's ``data.dataroot`` / ``data.index_dir``.
        predictions: a ``bev2pr vpr predict`` output folder (``descriptors.npy``, ``tokens.csv``).
        images: a folder of images with ``poses.csv``. camera: ``camera.json`` for it (structural models).
    """

    kind: str = "index"
    dataroot: str | None = None
    index_dir: str | None = None
    version: str | None = None
    split: str = "test"
    predictions: str | None = None
    images: str | None = None
    camera: str | None = None


@dataclass
class _IndexData:
    dataroot: Path
    index_dir: Path
    version: str
    index: VPRIndex


def _resolve_index(ck: Stage2Checkpoint, source: PlaceSource) -> _IndexData:
    from bev2pr.data.errors import DatasetError
    from bev2pr.data.index import VPRIndex

    data = ck.data_hparams
    root = source.dataroot or data.get("dataroot")
    index_dir = source.index_dir or data.get("index_dir")
    if not root:
        raise PlaceBuildError(f"give --dataroot: {ck.path} does not record its data.dataroot")
    if not index_dir:
        raise PlaceBuildError(f"give --index-dir (the index folder of {root}, `bev2pr index --out`): the database "
                              f"takes poses and query cameras from it, and {ck.path} records none")
    given = "--dataroot" if source.dataroot else f"the checkpoint's data.dataroot ({ck.path})"
    if not Path(root).is_dir():
        raise PlaceBuildError(f"dataroot {root} ({given}) does not exist; give --dataroot")
    try:
        index = VPRIndex.load(index_dir)
    except DatasetError as err:
        raise PlaceBuildError(f"{err} (--index-dir or the checkpoint's data.index_dir)") from None
    version = source.version or data.get("version") or index.meta.get("version") or "v1.0-trainval"
    return _IndexData(Path(root).absolute(), Path(index_dir).absolute(), str(version), index)


def _index_record(d: _IndexData, split: str, kind: str = "index", **extra) -> dict:
    return {"kind": kind, "dataroot": str(d.dataroot), "version": d.version, "index_dir": str(d.index_dir),
            "split": split, **extra}


def _places_of_index(index: VPRIndex, rows: np.ndarray) -> dict:
    """Keyword arguments of :meth:`PlaceDatabase.add` for index rows: tokens, poses and metadata."""
    c = index.columns
    return {"tokens": c["sample_data_token"][rows].tolist(),
            "poses": np.stack([c["x"][rows], c["y"][rows], c["heading_deg"][rows]], axis=1),
            "scene": c["scene_name"][rows].tolist(), "location": c["location"][rows].tolist(),
            "timestamp": c["timestamp"][rows], "image": c["image"][rows].tolist()}


def _split_rows(d: _IndexData, ck: Stage2Checkpoint, split: str) -> np.ndarray:
    from bev2pr.data.index import carve_validation

    if split not in SPLITS:
        raise PlaceBuildError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    if split == "all":
        return np.arange(len(d.index))
    fraction = float(ck.data_hparams.get("val_fraction", 0.15)) if split in ("val", "train") else 0.0
    seed = int(d.index.config.seed)
    splits = carve_validation(d.index, fraction, seed) if fraction > 0 else np.asarray(d.index["split"]).astype(str)
    return np.nonzero(splits == split)[0]


def _embed_index(model: BEV2PRModule, ck: Stage2Checkpoint, d: _IndexData, rows: np.ndarray, batch_size: int,
                 workers: int, progress: bool) -> np.ndarray:
    """Descriptors of index rows through the DataModule's own image loading (the run's transform)."""
    from bev2pr.data.datamodules import VPRDataModule

    dm = VPRDataModule(str(d.dataroot), version=d.version, index_dir=str(d.index_dir), index=d.index.config,
                       transform=_transform(ck), batch_size=batch_size, eval_batch_size=batch_size,
                       num_workers=workers, pin_memory=False, val_fraction=0.0)
    dm.setup("predict")
    return _embed_loader(model, dm.image_loader(rows, batch_size), progress)


def _read_tokens(path: Path) -> list[str]:
    fix = "it is written by `bev2pr vpr predict` (one sample_data token a line, header 'token')"
    try:
        lines = [r for r in csv.reader(path.read_text().splitlines())]
    except (OSError, UnicodeDecodeError) as err:
        raise PlaceBuildError(f"cannot read {path} ({getattr(err, 'strerror', None) or err}); {fix}") from None
    if not lines or lines[0] != ["token"]:
        raise PlaceBuildError(f"{path}: line 1 must be the header 'token'; {fix}")
    return [r[0] for r in lines[1:] if r]


def _from_predictions(model: BEV2PRModule, ck: Stage2Checkpoint, source: PlaceSource) -> tuple[np.ndarray, dict, dict]:
    folder = Path(source.predictions)
    d = _resolve_index(ck, source)
    desc_path, tok_path = folder / "descriptors.npy", folder / "tokens.csv"
    for p in (desc_path, tok_path):
        if not p.is_file():
            raise PlaceBuildError(f"--predictions {folder} lacks {p.name}; give the predictions/ folder of "
                                  f"`bev2pr vpr predict`")
    try:
        desc = np.load(desc_path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as err:
        raise PlaceBuildError(f"{desc_path} is not a readable .npy array ({err})") from None
    tokens = _read_tokens(tok_path)
    if desc.ndim != 2 or len(desc) != len(tokens):
        raise PlaceBuildError(f"{desc_path} holds {desc.shape} descriptors but {tok_path} lists {len(tokens)} tokens: "
                              f"files of two predictions")
    if desc.shape[1] != ck.descriptor_dim:
        raise PlaceBuildError(f"{desc_path} holds {desc.shape[1]}-d descriptors but {ck.path} gives "
                              f"{ck.descriptor_dim}-d ones: they were predicted by another model")
    row_of = {t: i for i, t in enumerate(d.index.tokens)}
    unknown = [t for t in tokens if t not in row_of]
    if unknown:
        raise PlaceBuildError(f"{tok_path} names sample {unknown[0]} (and {len(unknown) - 1} more) that the index "
                              f"{d.index_dir} lacks; give the --dataroot / --index-dir they were predicted on")
    rows = np.array([row_of[t] for t in tokens], dtype=np.int64)
    if len(rows):  # the recorded model must be the one that made them
        again = _embed_index(model, ck, d, rows[:1], 1, 0, False)[0]
        stored = np.asarray(desc[0], np.float64)
        gap = float(np.linalg.norm(again - stored) / max(np.linalg.norm(stored), 1e-12))
        if gap > PREDICTION_TOLERANCE:
            raise PlaceBuildError(f"{desc_path} was not predicted by {ck.path}: sample {tokens[0]} re-embedded differs "
                                  f"by {gap:.1%} (relative L2); give the checkpoint `bev2pr vpr predict` used")
    return np.asarray(desc, np.float32), _places_of_index(d.index, rows), \
        _index_record(d, "predictions", kind="predictions", predictions=str(folder.absolute()))


def read_pose_csv(folder: str | os.PathLike) -> dict[str, list]:
    """The ``poses.csv`` of an image folder (module doc) as columns: ``image``, ``x``, ``y``, ``heading_deg``
    (NaN when empty), ``token``, ``scene``, ``location``, ``timestamp`` (-1 when absent).

    Raises:
        PlaceBuildError: a missing file or column, a bad number, a missing image, a repeated token — with the line.
    """
    folder = Path(folder)
    path = folder / "poses.csv"
    fmt = "header image,x,y,heading_deg (optional: token, scene, location, timestamp), one image a line"
    if not path.is_file():
        raise PlaceBuildError(f"{folder} holds no poses.csv; an image folder needs one: {fmt}")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        header = list(reader.fieldnames or [])
    missing = [c for c in ("image", "x", "y", "heading_deg") if c not in header]
    if missing:
        raise PlaceBuildError(f"{path} lacks the column(s) {', '.join(missing)}; {fmt}")
    if not rows:
        raise PlaceBuildError(f"{path} lists no image; {fmt}")
    out: dict[str, list] = {k: [] for k in ("image", "x", "y", "heading_deg", "token", "scene", "location",
                                            "timestamp")}
    for line, rec in enumerate(rows, start=2):
        image = (rec.get("image") or "").strip()
        if not image or not (folder / image).is_file():
            raise PlaceBuildError(f"{path}: line {line}: image {image!r} is not a file under {folder}")
        for name in ("x", "y", "heading_deg"):
            text = (rec.get(name) or "").strip()
            try:
                v = float(text) if text or name != "heading_deg" else math.nan
            except ValueError:
                v = None
            if v is None or (name != "heading_deg" and not math.isfinite(v)):
                raise PlaceBuildError(f"{path}: line {line}: {name} is {text!r}, expected a finite number (metres"
                                      f"{'' if name != 'heading_deg' else '; degrees, or empty'})")
            out[name].append(v)
        ts = (rec.get("timestamp") or "").strip()
        try:
            out["timestamp"].append(int(ts) if ts else -1)
        except ValueError:
            raise PlaceBuildError(f"{path}: line {line}: timestamp is {ts!r}, expected an integer") from None
        out["image"].append(image)
        out["token"].append((rec.get("token") or "").strip() or image)
        out["scene"].append((rec.get("scene") or "").strip())
        out["location"].append((rec.get("location") or "").strip())
    seen: dict[str, int] = {}
    for line, t in enumerate(out["token"], start=2):
        if t in seen:
            raise PlaceBuildError(f"{path}: line {line} repeats the token {t!r} of line {seen[t]}; tokens name places")
        seen[t] = line
    return out


def _from_images(model: BEV2PRModule, ck: Stage2Checkpoint, source: PlaceSource, batch_size: int,
                 progress: bool, skip: set[str]) -> tuple[np.ndarray, dict, dict]:
    folder = Path(source.images)
    if not folder.is_dir():
        raise PlaceBuildError(f"--images {folder} is not a folder (a folder of images with poses.csv)")
    cols = read_pose_csv(folder)
    camera = Camera.from_json(source.camera) if source.camera else None
    if ck.structural and camera is None:
        raise PlaceBuildError(f"{ck.path} has the structural (BEV) stream, which needs each image's camera: give "
                              f"--camera camera.json, one camera for the whole folder ({CAMERA_JSON})")
    keep = [i for i, t in enumerate(cols["token"]) if t not in skip]
    transform = _transform(ck)
    items = []
    for i in keep:
        rgb = read_rgb(folder / cols["image"][i], what=f"image of {folder / 'poses.csv'}")
        what = f"{folder / cols['image'][i]}"
        items.append(camera.item(rgb, transform, what) if ck.structural else plain_item(rgb, transform))
    desc = embed(model, items, batch_size, progress, desc="bev2pr place: describing images")
    sel = np.asarray(keep, dtype=np.int64)
    kw = {"tokens": [cols["token"][i] for i in keep],
          "poses": np.stack([np.asarray(cols[c], np.float64)[sel] for c in ("x", "y", "heading_deg")], axis=1),
          "scene": [cols["scene"][i] for i in keep], "location": [cols["location"][i] for i in keep],
          "timestamp": np.asarray(cols["timestamp"], np.int64)[sel], "image": [cols["image"][i] for i in keep]}
    record = {"kind": "images", "root": str(folder.absolute()),
              "camera": camera.to_json() if camera is not None else None}
    return desc, kw, record


def add_source(db: PlaceDatabase, ck: Stage2Checkpoint, model: BEV2PRModule, source: PlaceSource,
               batch_size: int = 16, workers: int = 0, skip_existing: bool = False, progress: bool = True) -> int:
    """Describe ``source``'s places with ``model`` and add them to ``db`` (not saved); returns how many were new."""
    skip = set(db.tokens) if skip_existing and len(db) else set()
    if source.kind == "index":
        d = _resolve_index(ck, source)
        rows = _split_rows(d, ck, source.split)
        rows = np.array([r for r in rows if d.index.tokens[r] not in skip], dtype=np.int64)
        if not len(rows):
            return 0
        desc = _embed_index(model, ck, d, rows, batch_size, workers, progress)
        kw, record = _places_of_index(d.index, rows), _index_record(d, source.split)
    elif source.kind == "predictions":
        desc, kw, record = _from_predictions(model, ck, source)
    elif source.kind == "images":
        desc, kw, record = _from_images(model, ck, source, batch_size, progress, skip)
    else:
        raise PlaceBuildError(f"unknown source kind {source.kind!r}; valid: index, predictions, images")
    before = len(db)
    if len(desc):
        db.add(desc, kw.pop("tokens"), kw.pop("poses"), **kw, source=record, model_sha256=ck.sha256,
               skip_existing=skip_existing, progress=progress)
    return len(db) - before


def build_database(out: str | os.PathLike, ckpt: str | os.PathLike, source: PlaceSource, index_type: str = "flat",
                   nprobe: int | None = None, ef_search: int | None = None, rerank: int | None = None,
                   overwrite: bool = False, batch_size: int = 16, workers: int = 0, device: str | None = None,
                   progress: bool = True) -> PlaceDatabase:
    """``bev2pr place build``: a new database at ``out`` of ``source``'s places, described by ``ckpt``; saved."""
    ck = read_stage2(ckpt)
    db = PlaceDatabase.create(out, ck.descriptor_dim, index_type, model=_model_record(ck), nprobe=nprobe,
                              ef_search=ef_search, rerank=rerank, overwrite=overwrite)
    model = load_model(ck, device or default_device())
    add_source(db, ck, model, source, batch_size, workers, progress=progress)
    if not len(db):
        raise PlaceBuildError(f"the source holds no place (split {source.split!r} is empty?); nothing was written")
    db.save(progress=progress)
    return db


def database_checkpoint(db: PlaceDatabase, ckpt: str | os.PathLike | None) -> Stage2Checkpoint:
    """The checkpoint of ``db``'s model: ``ckpt`` or the one its manifest records, checked against its sha256."""
    model = db.model or {}
    if not model.get("sha256"):
        raise PlaceBuildError(f"{db.folder} records no model (its descriptors came from elsewhere): images cannot be "
                              f"described for it; search it from Python with PlaceDatabase.search(descriptors)")
    path = ckpt or model.get("checkpoint")
    if ckpt is None and not Path(path).is_file():
        raise PlaceBuildError(f"the model of {db.folder}, {path}, does not exist any more; give it with --ckpt")
    ck = read_stage2(path)
    if ck.sha256 != model["sha256"]:
        raise PlaceBuildError(f"{ck.path} is not the model of {db.folder} (weights sha256 {ck.sha256[:12]}, the "
                              f"database's {model['sha256'][:12]} from {model.get('checkpoint')}): descriptors of two "
                              f"models cannot be compared; give that checkpoint, or build a database for this one")
    return ck


def add_to_database(db_path: str | os.PathLike, source: PlaceSource, ckpt: str | os.PathLike | None = None,
                    skip_existing: bool = False, batch_size: int = 16, workers: int = 0, device: str | None = None,
                    progress: bool = True) -> tuple[PlaceDatabase, int]:
    """``bev2pr place add``: add ``source``'s places to the database at ``db_path`` and save it (atomically)."""
    db = PlaceDatabase.load(db_path)
    ck = database_checkpoint(db, ckpt)
    model = load_model(ck, device or default_device())
    added = add_source(db, ck, model, source, batch_size, workers, skip_existing, progress)
    if added:
        db.save(progress=progress)
    return db, added


# --- queries --------------------------------------------------------------------------------------------------

@dataclass
class QueryImage:
    """One query: what was asked, its image and model input, and what is known of it.

    Attributes:
        label: the argument as given. image: ``(H, W, 3)`` uint8 RGB (for the picture). item: the model input.
        token, scene, location: of a sample of the database's index or image folder (else ``None``).
        pose: ``(x, y, heading_deg)`` when known. rule: ``(dist_m, angle_deg)`` of "the same place" (the index's).
    """

    label: str
    image: np.ndarray
    item: dict
    token: str | None = None
    scene: str | None = None
    location: str | None = None
    pose: tuple[float, float, float] | None = None
    rule: tuple[float, float] = (10.0, 30.0)


@dataclass
class QueryResult:
    """A query and its ``matches``: one :meth:`PlaceDatabase.place` dict per rank with ``rank``, ``distance``
    (Euclidean) and ``same_place`` (within the index's ``dist_m`` and ``angle_deg`` of the query's pose, same
    location; ``None`` when the query's pose is unknown)."""

    query: QueryImage
    matches: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        """Plain values: ``query``, ``token``, ``scene``, ``location``, ``pose`` and ``matches``."""
        q = self.query
        pose = None if q.pose is None else dict(zip(("x", "y", "heading_deg"), (_num(v) for v in q.pose)))
        matches = [{k: (_num(v) if isinstance(v, float) else v) for k, v in m.items() if k != "source"}
                   for m in self.matches]
        return {"query": q.label, "token": q.token, "scene": q.scene, "location": q.location, "pose": pose,
                "matches": matches}


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


class _Sources:
    """The database's sources, their indexes loaded on first use."""

    def __init__(self, db: PlaceDatabase) -> None:
        self.db = db
        self._index: dict[str, VPRIndex] = {}

    def index(self, s: dict) -> VPRIndex | None:
        from bev2pr.data.errors import DatasetError
        from bev2pr.data.index import VPRIndex

        if s.get("kind") not in ("index", "predictions") or not s.get("index_dir"):
            return None
        if s["index_dir"] not in self._index:
            try:
                self._index[s["index_dir"]] = VPRIndex.load(s["index_dir"])
            except DatasetError as err:
                raise PlaceBuildError(f"the index of {self.db.folder}'s source ({err})") from None
        return self._index[s["index_dir"]]

    def find_token(self, token: str) -> tuple[dict, int] | None:
        for s in self.db.manifest["sources"]:
            index = self.index(s)
            if index is not None:
                hit = np.nonzero(index.tokens == token)[0]
                if len(hit):
                    return s, int(hit[0])
        return None

    def find_path(self, path: Path) -> tuple[dict, int | None] | None:
        """The source holding image ``path``: ``(index source, its row)`` or ``(images source, None)``."""
        real = path.resolve()
        for s in self.db.manifest["sources"]:
            root = s.get("dataroot") if s.get("kind") in ("index", "predictions") else s.get("root")
            if not root:
                continue
            try:
                rel = real.relative_to(Path(root).resolve()).as_posix()
            except ValueError:
                continue
            index = self.index(s)
            if index is None:
                return s, None
            hit = np.nonzero(np.asarray(index["image"]).astype(str) == rel)[0]
            if len(hit):
                return s, int(hit[0])
        return None


def _index_query(label: str, s: dict, index: VPRIndex, row: int, transform: ResizeCrop,
                 structural: bool) -> QueryImage:
    from bev2pr.data.datasets import FrontCameraImages

    samples = index.samples(s["dataroot"])
    rgb = read_rgb(samples.image_path(row), what=f"image of sample {index.tokens[row]}")
    item = FrontCameraImages(samples, transform).item(row)
    if not structural:
        item = {"image": item["image"]}
    c = index.columns
    return QueryImage(label, rgb, item, str(c["sample_data_token"][row]), str(c["scene_name"][row]),
                      str(c["location"][row]), (float(c["x"][row]), float(c["y"][row]), float(c["heading_deg"][row])),
                      (float(index.config.dist_m), float(index.config.angle_deg)))


def resolve_queries(db: PlaceDatabase, ck: Stage2Checkpoint, queries: Sequence[str], camera_from: str | None = None,
                    camera_json: str | None = None) -> list[QueryImage]:
    """Each query (an image path, or a sample token of the database's index) as a :class:`QueryImage`, with the
    camera the structural stream needs (module doc).

    Raises:
        PlaceBuildError: neither a file nor a known token; a foreign image without a camera for a BEV model.
    """
    sources = _Sources(db)
    transform = _transform(ck)
    fallback: Camera | None = None
    if camera_json:
        fallback = Camera.from_json(camera_json)
    elif camera_from:
        hit = sources.find_token(camera_from)
        if hit is None:
            raise PlaceBuildError(f"--camera-from {camera_from}: no sample of the database's index has that token")
        s, row = hit
        samples = sources.index(s).samples(s["dataroot"])
        fallback = Camera(int(samples.width[row]), int(samples.height[row]), samples.intrinsics[row],
                          samples.rotation[row], samples.translation[row])
    out = []
    for q in queries:
        path = Path(q)
        if path.is_file():
            hit = sources.find_path(path)
            if hit is not None and hit[1] is not None:
                out.append(_index_query(q, hit[0], sources.index(hit[0]), hit[1], transform, ck.structural))
                continue
            rgb = read_rgb(path, what="query image")
            known = None
            camera = fallback
            if hit is not None:  # an image of an image-folder source: its camera, and its pose if it is a place
                s = hit[0]
                if camera is None and s.get("camera"):
                    cam = s["camera"]
                    from bev2pr.data.index import rotation_matrices

                    camera = Camera(int(cam["width"]), int(cam["height"]), np.asarray(cam["camera_intrinsic"]),
                                    rotation_matrices(np.asarray([cam["rotation"]]))[0], np.asarray(cam["translation"]))
                rel = path.resolve().relative_to(Path(s["root"]).resolve()).as_posix()
                rows = np.nonzero(db.places["image"] == rel.encode())[0]
                known = db.place(int(rows[0])) if len(rows) else None
            if ck.structural and camera is None:
                roots = [s.get("dataroot") or s.get("root") for s in db.manifest["sources"]]
                raise PlaceBuildError(
                    f"query image {q} is not an image of the database's sources ({', '.join(map(str, roots))}), and "
                    f"the model's structural (BEV) stream needs its camera: give --camera-from TOKEN (a sample of the "
                    f"database's index shot by the same camera at the same image size) or --camera camera.json "
                    f"(intrinsics, mounting and image size; see `bev2pr query --help`)")
            item = camera.item(rgb, transform, f"query image {q}") if ck.structural else plain_item(rgb, transform)
            qi = QueryImage(q, rgb, item)
            if known is not None:
                qi.token, qi.scene, qi.location = known["token"], known["scene"] or None, known["location"] or None
                if known["x"] is not None:
                    heading = known["heading_deg"]
                    qi.pose = (known["x"], known["y"], math.nan if heading is None else heading)
            out.append(qi)
            continue
        hit = sources.find_token(q)
        if hit is None:
            dirs = [str(s["index_dir"]) for s in db.manifest["sources"] if s.get("index_dir")]
            raise PlaceBuildError(f"query {q!r} is neither an image file nor a sample token of the database's index "
                                  f"({', '.join(dirs) or 'it has none'})")
        out.append(_index_query(q, hit[0], sources.index(hit[0]), hit[1], transform, ck.structural))
    return out


def _same_place(q: QueryImage, m: dict) -> bool | None:
    if q.pose is None or m["x"] is None:
        return None
    if q.location and m["location"] and q.location != m["location"]:
        return False  # nuScenes' maps have separate coordinate frames
    dist_m, angle_deg = q.rule
    close = math.hypot(m["x"] - q.pose[0], m["y"] - q.pose[1]) < dist_m
    if m["heading_deg"] is None or not math.isfinite(q.pose[2]):
        return close
    turn = abs((m["heading_deg"] - q.pose[2] + 180.0) % 360.0 - 180.0)
    return close and turn < angle_deg


def query_database(db: PlaceDatabase, queries: Sequence[str], k: int = 5, ckpt: str | os.PathLike | None = None,
                   camera_from: str | None = None, camera_json: str | None = None, nprobe: int | None = None,
                   ef_search: int | None = None, rerank: int | None = None, exclude_scene: bool = False,
                   device: str | None = None, batch_size: int = 16) -> list[QueryResult]:
    """``bev2pr query``: describe each query with the database's model and return its ``k`` nearest places.

    Args:
        exclude_scene: leave out places of the query's own scene (a query of the database's index): the others
            are the revisits.
    """
    ck = database_checkpoint(db, ckpt)
    kind = db.index_type
    for name, value, ok in (("--nprobe", nprobe, kind.is_ivf), ("--ef-search", ef_search, kind.kind == "hnsw"),
                            ("--rerank", rerank, kind.kind == "ivf_pq")):
        if value is not None and not ok:
            raise PlaceBuildError(f"{name} does not apply to the index of {db.folder}, which is {kind}")
    items = resolve_queries(db, ck, queries, camera_from, camera_json)
    model = load_model(ck, device or default_device())
    desc = embed(model, [q.item for q in items], batch_size)
    scenes = db.places["scene"]
    extra = max((int((scenes == q.scene.encode()).sum()) for q in items if q.scene), default=0) if exclude_scene else 0
    found = db.search(desc, min(k + extra, max(len(db), 1)), nprobe=nprobe, ef_search=ef_search, rerank=rerank)
    results = []
    for q, dist, ids in zip(items, found.distances, found.ids):
        matches = []
        for d, i in zip(dist, ids):
            if i < 0 or len(matches) == k:
                continue
            m = db.place(int(i))
            if exclude_scene and q.scene and m["scene"] == q.scene:
                continue
            matches.append({"rank": len(matches) + 1, "distance": float(d), **m})
            matches[-1]["same_place"] = _same_place(q, m)
        results.append(QueryResult(q, matches))
    return results


def format_results(results: Sequence[QueryResult]) -> str:
    """The text table of ``bev2pr query``: per query a line, then one line per match."""
    lines = []
    for r in results:
        q = r.query
        known = [f"sample {q.token}"] if q.token else []
        known += [q.scene] if q.scene else []
        if q.pose is not None:
            known.append(f"x {q.pose[0]:.1f} y {q.pose[1]:.1f} heading {q.pose[2]:.0f}°")
        lines.append(f"query {q.label}" + (f" ({', '.join(known)})" if known else ""))
        lines.append(f"{'rank':>4}  {'distance':>8}  {'x':>9}  {'y':>9}  {'heading':>7}  {'same place':<10}  "
                     f"{'scene':<12}  token")
        for m in r.matches:
            same = {True: "yes", False: "no", None: "?"}[m["same_place"]]
            xy = [f"{v:9.1f}" if v is not None else f"{'-':>9}" for v in (m["x"], m["y"])]
            head = f"{m['heading_deg']:7.0f}" if m["heading_deg"] is not None else f"{'-':>7}"
            lines.append(f"{m['rank']:>4}  {m['distance']:8.4f}  {xy[0]}  {xy[1]}  {head}  {same:<10}  "
                         f"{m['scene'] or '-':<12}  {m['token']}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _match_image(m: dict) -> np.ndarray:
    s = m.get("source") or {}
    root = s.get("dataroot") if s.get("kind") in ("index", "predictions") else s.get("root")
    if not root or not m["image"]:
        raise PlaceBuildError(f"place {m['token']} records no image file (its source: {s or 'none'}); no picture")
    return read_rgb(Path(root) / m["image"], what=f"image of place {m['token']} (moved since the database was built?)")


def query_picture(results: Sequence[QueryResult], path: str | os.PathLike | None = None,
                  height: int = 96) -> np.ndarray:
    """Each query beside its matches (:func:`bev2pr.eval.pictures.draw_retrievals`), one row per query, framed
    green where ``same_place``, red where not, grey where unknown. Returns RGB ``(H, W, 3)`` uint8; written as PNG
    to ``path`` when given."""
    from bev2pr.eval.pictures import draw_retrievals, stack_rows
    from bev2pr.utils.io import write_image_atomic

    rows = []
    for r in results:
        labels = [f"#{m['rank']} d={m['distance']:.2f}" for m in r.matches]
        rows.append(draw_retrievals(r.query.image, [_match_image(m) for m in r.matches],
                                    [m["same_place"] for m in r.matches], labels=labels,
                                    query_label="query" + (f" {r.query.scene}" if r.query.scene else ""),
                                    height=height))
    pic = stack_rows(rows)
    if path is not None:
        write_image_atomic(Path(path), np.ascontiguousarray(pic[..., ::-1]), strict=True)
    return pic


def results_json(db: PlaceDatabase, results: Sequence[QueryResult], k: int) -> dict[str, Any]:
    """The ``--json`` output: ``database``, ``index``, ``k``, ``queries`` (each :meth:`QueryResult.to_json`)."""
    return {"database": str(db.folder), "index": str(db.index_type), "k": int(k),
            "queries": [r.to_json() for r in results]}


def check_split(split: str) -> str:
    """``split`` if it is one a database can be built of (:data:`SPLITS`), else :class:`PlaceBuildError`."""
    if split not in SPLITS:
        raise PlaceBuildError(f"--split {split!r} is not one of {', '.join(SPLITS)}")
    return split


def check_index_type(text: str) -> str:
    """``text`` if it parses as an index type (:func:`bev2pr.place.parse_index_type`), else its error."""
    parse_index_type(text)
    return text


__all__ = ["Camera", "PlaceBuildError", "PlaceSource", "QueryImage", "QueryResult", "Stage2Checkpoint",
           "add_source", "add_to_database", "build_database", "camera_tensors", "check_index_type", "check_split",
           "database_checkpoint", "default_device", "embed", "format_results", "load_model", "plain_item",
           "query_database", "query_picture", "read_pose_csv", "read_rgb", "read_stage2", "resolve_queries",
           "results_json", "state_dict_sha256"]
