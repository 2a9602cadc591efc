"""Where a database's places come from — an index split, ``bev2pr vpr predict``'s predictions, or a folder of
images with ``poses.csv`` — and ``place build`` / ``place add`` (see :mod:`bev2pr.app.place`)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bev2pr.app.describe import embed, embed_loader, load_model, model_record, transform_of
from bev2pr.app.images import CAMERA_JSON, folder_cameras, model_items
from bev2pr.app.place.errors import PlaceBuildError
from bev2pr.app.poses import METRES
from bev2pr.app.vpr_names import read_folder
from bev2pr.data.datamodules import VPRDataModule
from bev2pr.data.errors import DatasetError
from bev2pr.data.index import VPRIndex, carve_validation
from bev2pr.place.database import PlaceDatabase
from bev2pr.place.index_type import parse_index_type
from bev2pr.protocol import DEFAULT_VAL_FRACTION
from bev2pr.runs.predictions import DESCRIPTORS_FILE, TOKENS_FILE, read_descriptors
from bev2pr.vpr.checkpoint import Stage2Checkpoint, read_stage2_checkpoint
from bev2pr.vpr.module import BEV2PRModule

PLACE_SPLITS = ("train", "val", "test", "bev_only", "all")
#: Relative L2 gap allowed between a stored prediction and its re-embedding (float16 feature caches, GPU vs CPU).
PREDICTION_TOLERANCE = 0.05


@dataclass
class PlaceSource:
    """What to add to a database (module doc): ``kind`` ``index``, ``predictions`` or ``images``.

    Attributes:
        dataroot, index_dir, version, split: the index source (and the index of a predictions source);
            ``None`` takes the checkpoint's ``data.dataroot`` / ``data.index_dir``.
        predictions: a ``bev2pr vpr predict`` output folder (``descriptors.npy``, ``tokens.csv``).
        images: a folder of images with ``poses.csv``, or with positions in their names (VPR-datasets-downloader:
            UTM east/north, :func:`bev2pr.app.vpr_names.read_folder`). camera: ``camera.json`` for it (structural
            models).
    """

    kind: str = "index"
    dataroot: str | None = None
    index_dir: str | None = None
    version: str | None = None
    split: str = "test"
    predictions: str | None = None
    images: str | None = None
    camera: str | None = None


def read_stage2(path: str | os.PathLike) -> Stage2Checkpoint:
    """Read the Stage II checkpoint of a place database (:func:`bev2pr.vpr.read_stage2_checkpoint`,
    ``weights_only``).

    Raises:
        CheckpointError: a missing or unreadable file, a Stage I or foreign checkpoint.
    """
    return read_stage2_checkpoint(path, "a place database")


@dataclass
class _IndexData:
    dataroot: Path
    index_dir: Path
    version: str
    index: VPRIndex


def _resolve_index(ck: Stage2Checkpoint, source: PlaceSource) -> _IndexData:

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
        raise err.within("--index-dir (or the checkpoint's data.index_dir)") from None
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

    if split not in PLACE_SPLITS:
        raise PlaceBuildError(f"split {split!r} is not one of {', '.join(PLACE_SPLITS)}")
    if split == "all":
        return np.arange(len(d.index))
    fraction = float(ck.data_hparams.get("val_fraction", DEFAULT_VAL_FRACTION)) if split in ("val", "train") else 0.0
    seed = int(d.index.config.seed)
    splits = carve_validation(d.index, fraction, seed) if fraction > 0 else np.asarray(d.index["split"]).astype(str)
    return np.nonzero(splits == split)[0]


def _embed_index(model: BEV2PRModule, ck: Stage2Checkpoint, d: _IndexData, rows: np.ndarray, batch_size: int,
                 workers: int, progress: bool) -> np.ndarray:
    """Descriptors of index rows through the DataModule's own image loading (the run's transform)."""
    dm = VPRDataModule(str(d.dataroot), version=d.version, index_dir=str(d.index_dir), index=d.index.config,
                       transform=transform_of(ck), batch_size=batch_size, eval_batch_size=batch_size,
                       num_workers=workers, pin_memory=False, val_fraction=0.0)
    dm.setup("predict")
    return embed_loader(model, dm.image_loader(rows, batch_size), progress)


def _from_predictions(model: BEV2PRModule, ck: Stage2Checkpoint, source: PlaceSource) -> tuple[np.ndarray, dict, dict]:

    folder = Path(source.predictions)
    d = _resolve_index(ck, source)
    desc_path, tok_path = folder / DESCRIPTORS_FILE, folder / TOKENS_FILE
    desc, tokens = read_descriptors(folder, "give --predictions the predictions/ folder of `bev2pr vpr predict`",
                                    mmap=True)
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


def _from_images(model: BEV2PRModule, ck: Stage2Checkpoint, source: PlaceSource, batch_size: int,
                 progress: bool, skip: set[str]) -> tuple[np.ndarray, dict, dict]:
    table = read_folder(source.images, "--images")
    if table.units != METRES:
        raise PlaceBuildError(f"{table.path} gives lat,lon: a place database keeps x,y in metres of one frame, so "
                              f"that every folder added to it agrees; project them first (e.g. to UTM), or evaluate "
                              f"the folder with `bev2pr eval`, which does")
    cameras = folder_cameras(table, source.camera) if ck.structural else None
    if ck.structural and cameras is None:
        raise PlaceBuildError(f"{ck.path} has the structural (BEV) stream, which needs each image's camera: give "
                              f"--camera camera.json, one camera for the whole folder ({CAMERA_JSON}), or put it in "
                              f"{table.folder / 'camera.json'}")
    cols = table.columns
    tokens = [t or image for t, image in zip(cols.get("token", table.image), table.image)]
    seen: dict[str, int] = {}
    for line, t in enumerate(tokens, start=2):
        if t in seen:
            raise PlaceBuildError(f"{table.path}: line {line} repeats the token {t!r} of line {seen[t]}; tokens name "
                                  f"places")
        seen[t] = line
    timestamps = []
    for line, ts in enumerate(cols.get("timestamp", [""] * len(table)), start=2):
        try:
            timestamps.append(int(ts) if ts else -1)
        except ValueError:
            raise PlaceBuildError(f"{table.path}: line {line}: timestamp is {ts!r}, expected an integer") from None
    keep = [i for i, t in enumerate(tokens) if t not in skip]
    names = [str(table.folder / table.image[i]) for i in keep]
    items = model_items(names, None if cameras is None else [cameras[i] for i in keep], transform_of(ck), names)
    desc = embed(model, items, batch_size, progress, desc="bev2pr place: describing images", total=len(keep))
    sel = np.asarray(keep, dtype=np.int64)
    blank = [""] * len(table)
    kw = {"tokens": [tokens[i] for i in keep],
          "poses": np.concatenate([table.position, table.heading_deg[:, None]], axis=1)[sel],
          "scene": [cols.get("scene", blank)[i] for i in keep],
          "location": [cols.get("location", blank)[i] for i in keep],
          "timestamp": np.asarray(timestamps, np.int64)[sel], "image": [table.image[i] for i in keep]}
    distinct = {id(c): c for c in cameras or []}
    record = {"kind": "images", "root": str(table.folder.absolute()), "format": table.format,
              "camera": next(iter(distinct.values())).to_json() if len(distinct) == 1 else None}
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
    db = PlaceDatabase.create(out, ck.descriptor_dim, index_type, model=model_record(ck), nprobe=nprobe,
                              ef_search=ef_search, rerank=rerank, overwrite=overwrite)
    model = load_model(ck, device)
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
    model = load_model(ck, device)
    added = add_source(db, ck, model, source, batch_size, workers, skip_existing, progress)
    if added:
        db.save(progress=progress)
    return db, added



def check_split(split: str) -> str:
    """``split`` if it is one a database can be built of (:data:`PLACE_SPLITS`), else :class:`PlaceBuildError`."""
    if split not in PLACE_SPLITS:
        raise PlaceBuildError(f"--split {split!r} is not one of {', '.join(PLACE_SPLITS)}")
    return split


def check_index_type(text: str) -> str:
    """``text`` if it parses as an index type (:func:`bev2pr.place.parse_index_type`), else its error."""
    parse_index_type(text)
    return text
