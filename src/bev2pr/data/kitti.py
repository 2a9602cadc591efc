"""KITTI Odometry for evaluation: the generalisation test of the paper's Table 6, in BEVPlace's protocol.

The paper ("Generalization", Table 6) tests models trained on VPR-NuScenes on KITTI sequences 00, 02, 05 and 06,
"the same partition as BEVPlace" (Luo et al., ICCV 2023). That protocol, as bev2pr implements it:

* per sequence, the frames before its split point are the **database**, the frames from it on are the
  **queries** (BEVPlace's split points, :data:`BEVPLACE_SPLIT_POINTS`: 00 → 3000, 02 → 3400, 05 → 1000,
  06 → 600);
* a **positive** of a query is a database frame of its sequence closer than ``positive_radius_m`` (5 m,
  strictly) in the ground plane; the heading is not compared (BEVPlace's rule, made for LiDAR: a revisit
  driven the other way counts too, although a front camera then sees the other side of the road);
* queries without a positive are **left out** (not evaluated) and counted per sequence;
* a query ranks only the database of its own sequence; recall@k per sequence, and their unweighted mean
  (Table 6's "Mean").

Reading (the layout of the KITTI Odometry downloads "color" and "ground truth poses" under one ``root``)::

    root/sequences/XX/image_2/000000.png …   the left colour camera, rectified; frame i = {i:06d}.png
    root/sequences/XX/calib.txt              lines "P0: …" … "P3: …" (3×4, row-major), "Tr: …"
    root/poses/XX.txt                        frame i on line i: 12 numbers, the row-major 3×4 pose of camera 0

* Intrinsics: image_2's rectified projection is ``P2 = K [I | t2]``, so ``K = P2[:, :3]`` and
  ``t2 = K⁻¹ P2[:, 3]`` (the baseline: image_2's centre is ``−t2`` in camera 0's frame, about 6 cm aside).
* Poses: ``T_i`` maps camera 0's frame at frame ``i`` (x right, y down, z forward) into camera 0's frame at
  frame 0. A frame's position is image_2's centre ``T_i · (−t2)`` (the baseline is applied exactly: it
  costs nothing, and only pairs a few cm from the 5 m border notice it); the ground plane is the ``(x, z)`` plane of
  the first frame's camera, ``y`` (height) is dropped.
* Camera → BEV: the poses do not give the camera's height and pitch above the road, so every frame gets
  the same extrinsics, a level camera (optical axis horizontal, no roll) ``camera_height_m`` above a flat
  ground (KITTI's cameras sit 1.65 m high): :func:`level_camera_bev_from_camera`, the convention of
  :mod:`bev2pr.geometry` (BEV frame: origin at the camera's ground point, x forward, y left, z up).
"""
from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from bev2pr.data.datamodules import default_num_workers
from bev2pr.data.errors import DatasetError
from bev2pr.data.transforms import ResizeCrop, to_tensor
from bev2pr.eval.recall import RetrievalGroundTruth
from bev2pr.geometry import bev_from_camera, camera_tensors
from bev2pr.protocol import BEVPLACE_SPLIT_POINTS, KITTI_CAMERA_HEIGHT_M, KITTI_POSITIVE_RADIUS_M, TABLE6_SEQUENCES
from bev2pr.utils.config import as_config, init_args, plain

#: Bumped whenever what a model sees of a frame changes (cache keys of model outputs).
KITTI_DATA_VERSION = 1

_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def sequence_name(value: str | int) -> str:
    """A KITTI sequence name: ``5``, ``"5"`` and ``"05"`` are ``"05"`` (two digits, as the folders are named)."""
    text = str(value).strip()
    if isinstance(value, bool) or not text.isdigit():
        raise DatasetError(f"a KITTI sequence is a number such as 00 or 5 (folder sequences/05), got {value!r}")
    return f"{int(text):02d}"


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """The ``KEY: v1 v2 …`` lines of a KITTI ``calib.txt`` as ``{KEY: (n,) float64}`` (blank lines skipped)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DatasetError(f"cannot read {path}: {err.strerror or err}; a KITTI sequence folder holds calib.txt "
                           f"with lines P0: … P3: (12 numbers each)") from None
    out: dict[str, np.ndarray] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        try:
            numbers = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            numbers = None
        if not sep or not key.strip() or numbers is None or not np.isfinite(numbers).all():
            raise DatasetError(f"{path}, line {n}: expected 'KEY: numbers' (e.g. 'P2: 7.18e+02 0 …'), got "
                               f"{line[:60]!r}")
        out[key.strip()] = numbers
    return out


def camera_from_projection(projection: np.ndarray, where: str = "P2") -> tuple[np.ndarray, np.ndarray]:
    """A rectified camera's 3×4 projection ``P = K [I | t]`` → ``K`` (3, 3) and its centre ``−t`` (3,), metres
    in the rectified camera-0 frame. ``where`` names the matrix in errors."""
    p = np.asarray(projection, dtype=np.float64)
    if p.size != 12:
        raise DatasetError(f"{where} must hold 12 numbers (a row-major 3×4 projection), got {p.size}")
    p = p.reshape(3, 4)
    K = p[:, :3].copy()
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[1, 0], 0) and np.allclose(K[2], [0, 0, 1])):
        raise DatasetError(f"{where} is no rectified projection K [I | t] (K upper triangular, focal lengths > 0, "
                           f"last row 0 0 1): its left 3×3 is {K.round(3).tolist()}")
    return K, -np.linalg.solve(K, p[:, 3])


def read_poses(path: str | Path) -> np.ndarray:
    """A KITTI ``poses/XX.txt``: ``(N, 3, 4)`` camera-0 poses, frame ``i`` on line ``i`` (12 numbers, row-major)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise DatasetError(f"cannot read {path}: {err.strerror or err}; KITTI's ground-truth poses are "
                           f"root/poses/XX.txt (the odometry 'poses' download)") from None
    while lines and not lines[-1].strip():
        lines.pop()
    poses = np.empty((len(lines), 12))
    for n, line in enumerate(lines):
        values = line.split()
        if len(values) != 12 or not all(re.fullmatch(_FLOAT, v) for v in values):
            raise DatasetError(f"{path}, line {n + 1}: expected 12 numbers (a row-major 3×4 pose), got "
                               f"{line[:60]!r}")
        poses[n] = [float(v) for v in values]
    if not len(poses):
        raise DatasetError(f"{path} holds no pose: one line of 12 numbers per frame")
    return poses.reshape(-1, 3, 4)


def ground_positions(poses: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``(N, 2)`` ground-plane positions ``(x, z)`` of a camera whose centre is ``centre`` (3,) in camera 0's
    frame, for camera-0 poses ``(N, 3, 4)`` (the first frame's camera frame; its ``y``, the height, dropped)."""
    world = poses[:, :, :3] @ np.asarray(centre, dtype=np.float64) + poses[:, :, 3]
    return world[:, [0, 2]]


def database_positives(positions: np.ndarray, split: int, radius_m: float, chunk: int = 1024) -> np.ndarray:
    """``(P, 2)`` frame pairs ``(query, database frame)`` of one sequence: queries are frames ``≥ split``,
    the database frames ``< split``, a pair when their ground-plane ``positions`` ``(N, 2)`` lie closer than
    ``radius_m``. Sorted by query, then database frame."""
    positions = np.asarray(positions, dtype=np.float64)
    db = positions[:split]
    pairs = []
    for start in range(split, len(positions), chunk):
        q = positions[start:start + chunk]
        d2 = ((q[:, None, :] - db[None, :, :]) ** 2).sum(-1)
        qi, di = np.nonzero(d2 < radius_m ** 2)
        pairs.append(np.stack([qi + start, di], axis=1))
    return np.concatenate(pairs).astype(np.int64) if pairs else np.zeros((0, 2), np.int64)


def level_camera_pose(height_m: float = KITTI_CAMERA_HEIGHT_M) -> tuple[np.ndarray, np.ndarray]:
    """``(rotation (3, 3), translation (3,))`` of a level camera ``height_m`` above a flat ground, camera frame
    (OpenCV: x right, y down, z forward) → a ground frame (x forward, y left, z up, z = 0 on the ground), as
    nuScenes' cameras are given: the rotation has the camera's axes as columns (x right → −y, y down → −z,
    z forward → +x), the centre is at ``(0, 0, height_m)``."""
    rotation = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return rotation, np.array([0.0, 0.0, float(height_m)])


def level_camera_bev_from_camera(height_m: float = KITTI_CAMERA_HEIGHT_M) -> np.ndarray:
    """4×4 camera frame → BEV frame (origin on the ground below the camera) of :func:`level_camera_pose`, built
    with :func:`bev2pr.geometry.bev_from_camera` as nuScenes cameras are."""
    return bev_from_camera(*level_camera_pose(height_m))


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as img:
            return img.size
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot read image {path}: {err}") from None


@dataclass(frozen=True)
class KITTISequence:
    """One KITTI Odometry sequence as bev2pr reads it (module doc).

    Attributes:
        name: two-digit sequence name (``"00"``).
        folder: ``root/sequences/<name>``.
        intrinsics: ``(3, 3)`` K of image_2 (from ``P2``).
        centre: ``(3,)`` image_2's centre in camera 0's frame, m (``−K⁻¹ P2[:, 3]``).
        poses: ``(N, 3, 4)`` camera-0 poses in the first frame's camera-0 frame.
        image_size: ``(width, height)`` of the sequence's images (of its first frame).
    """

    name: str
    folder: Path
    intrinsics: np.ndarray
    centre: np.ndarray
    poses: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        """``(N, 2)`` ground-plane ``(x, z)`` of image_2's centre at every frame, m."""
        return ground_positions(self.poses, self.centre)

    def image_path(self, frame: int) -> Path:
        """``image_2/<frame:06d>.png``."""
        return self.folder / "image_2" / f"{int(frame):06d}.png"


def read_sequence(root: str | Path, name: str | int) -> KITTISequence:
    """Sequence ``name`` of a KITTI Odometry ``root``: P2 of its ``calib.txt``, ``poses/<name>.txt`` and a check
    that ``image_2`` holds exactly one PNG per pose (``000000.png`` … in order)."""
    root, name = Path(root), sequence_name(name)
    folder = root / "sequences" / name
    if not (folder / "image_2").is_dir():
        found = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir()) \
            if (root / "sequences").is_dir() else []
        raise DatasetError(f"{folder / 'image_2'} is not a folder: a KITTI Odometry root holds "
                           f"sequences/XX/image_2/*.png, sequences/XX/calib.txt and poses/XX.txt"
                           + (f" (sequences found: {', '.join(found)})" if found else
                              f" ({root / 'sequences'} does not exist)"))
    calib = read_calib(folder / "calib.txt")
    if "P2" not in calib:
        raise DatasetError(f"{folder / 'calib.txt'} has no P2 line (image_2's projection); it holds "
                           f"{', '.join(calib) or 'nothing'}")
    K, centre = camera_from_projection(calib["P2"], where=f"P2 of {folder / 'calib.txt'}")
    poses = read_poses(root / "poses" / f"{name}.txt")
    names = {p.name for p in (folder / "image_2").glob("*.png")}
    expected = [f"{i:06d}.png" for i in range(len(poses))]
    missing = [e for e in expected if e not in names]
    extra = sorted(names - set(expected))
    if missing or extra:
        raise DatasetError(f"{folder / 'image_2'} must hold one PNG per pose of {root / 'poses' / f'{name}.txt'} "
                           f"({len(poses)} poses: 000000.png … {expected[-1]}); it holds {len(names)}"
                           + (f", missing {', '.join(missing[:3])}{'…' if len(missing) > 3 else ''}" if missing else "")
                           + (f", extra {', '.join(extra[:3])}{'…' if len(extra) > 3 else ''}" if extra else ""))
    size = _image_size(folder / "image_2" / expected[0])
    return KITTISequence(name, folder, K, centre, poses, size)


class KITTIFrames(Dataset):
    """Frames for retrieval: item ``k`` is frame row ``rows[k]`` of a :class:`KITTIOdometryDataModule`.

    Item (the keys of ``VPRDataModule``'s test items): ``image`` (3, H, W) uint8 RGB after ``transform``;
    ``intrinsics`` (3, 3) of the original image (its sequence's K); ``post_rot`` (3, 3), ``post_tran`` (3,)
    of the resize + crop; ``bev_from_camera`` (4, 4) camera → BEV frame (the level camera); ``id`` the frame
    row; ``token`` ``"<sequence>/<frame:06d>"``.
    """

    def __init__(self, rows: np.ndarray, sequences: Sequence[KITTISequence], sequence_index: np.ndarray,
                 frame: np.ndarray, transform: ResizeCrop, camera_height_m: float = KITTI_CAMERA_HEIGHT_M) -> None:
        self.rows = np.asarray(rows, dtype=np.int64)
        self.sequences, self.sequence_index, self.frame = list(sequences), sequence_index, frame
        self.transform = transform
        pose = level_camera_pose(camera_height_m)
        self._cams = [camera_tensors(seq.intrinsics, *pose, *transform.matrices(*seq.image_size))
                      for seq in self.sequences]

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, k: int) -> dict:
        row = int(self.rows[k])
        seq = self.sequences[int(self.sequence_index[row])]
        frame = int(self.frame[row])
        path = seq.image_path(frame)
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"cannot read image {path}: missing or not an image file")
        if (img.shape[1], img.shape[0]) != seq.image_size:
            raise DatasetError(f"{path} is {img.shape[1]}x{img.shape[0]} but sequence {seq.name}'s images are "
                               f"{seq.image_size[0]}x{seq.image_size[1]} (its first frame): one size per sequence")
        out, _, _ = self.transform(np.ascontiguousarray(img[..., ::-1]))
        return {"image": to_tensor(out), **self._cams[int(self.sequence_index[row])], "id": torch.tensor(row),
                "token": f"{seq.name}/{frame:06d}"}


def _check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise DatasetError(f"{name} must be an integer ≥ {low}, got {value!r}")


class KITTIOdometryDataModule(L.LightningDataModule):
    """KITTI Odometry sequences for evaluation (``test``, ``predict``) in BEVPlace's protocol (module doc).

    Frames of all chosen sequences are numbered in one row space (sequence by sequence, frame by frame):
    ``id`` of a batch, rows of :meth:`retrieval_ground_truth`. ``test`` runs over the database frames and
    the queries that have a positive (:meth:`rows` ``"test"``); the left-out queries are counted, not
    loaded. ``predict`` describes every frame. Test and predict batches hold what
    :class:`~bev2pr.data.VPRDataModule`'s test batches hold: ``image`` (B, 3, H, W) uint8, the cameras
    ``intrinsics``, ``post_rot``, ``post_tran``, ``bev_from_camera``, ``id`` and ``token``
    (``"00/000123"``). There are no training tuples: ``fit`` and ``validate`` refuse it.

    Args:
        root: the KITTI Odometry folder holding ``sequences/`` and ``poses/``.
        sequences: sequence names (``"00"``; numbers are read as two digits).
        split_points: per sequence, the first query frame (frames before it are the database); given entries
            replace BEVPlace's (:data:`BEVPLACE_SPLIT_POINTS`), which hold for the others.
        positive_radius_m: a database frame closer than this (ground plane, m) is a positive.
        transform: resize and crop of the images to the network input (KITTI's 1241×376 → 845×256 → 704×256:
            the sides are cropped).
        camera_height_m: height of the level camera above the ground, for the BEV extrinsics.
        batch_size: images per batch.
        num_workers: DataLoader worker processes (``None``: the usable cores, at most 8).
        pin_memory: pin batches in page-locked memory (``None``: when CUDA is there).
    """

    def __init__(self, root: str, sequences: Sequence[str | int] = TABLE6_SEQUENCES,
                 split_points: Mapping[str, int] | None = None, positive_radius_m: float = KITTI_POSITIVE_RADIUS_M,
                 transform: ResizeCrop = ResizeCrop(), camera_height_m: float = KITTI_CAMERA_HEIGHT_M,
                 batch_size: int = 16, num_workers: int | None = None, pin_memory: bool | None = None) -> None:
        super().__init__()
        if isinstance(sequences, (str, int)):
            sequences = [sequences]
        names = [sequence_name(s) for s in sequences]
        if not names or len(set(names)) != len(names):
            raise DatasetError(f"sequences must name at least one KITTI sequence, each once; got {list(sequences)}")
        given = {sequence_name(k): v for k, v in (split_points or {}).items()}
        splits = {**BEVPLACE_SPLIT_POINTS, **given}
        for s in names:
            if s not in splits:
                raise DatasetError(f"sequence {s} has no split point: give split_points={{'{s}': N}} (frames before N "
                                   f"are the database); BEVPlace's are "
                                   f"{', '.join(f'{k}: {v}' for k, v in BEVPLACE_SPLIT_POINTS.items())}")
            _check_int(f"split_points[{s!r}]", splits[s], 1)
        for name, v in (("positive_radius_m", positive_radius_m), ("camera_height_m", camera_height_m)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise DatasetError(f"{name} must be a finite number > 0 (metres), got {v!r}")
        _check_int("batch_size", batch_size, 1)
        if num_workers is None:
            num_workers = default_num_workers()
        _check_int("num_workers", num_workers, 0)
        self.root, self.sequence_names = str(root), tuple(names)
        self.split_points = {s: int(splits[s]) for s in names}
        self.positive_radius_m, self.camera_height_m = float(positive_radius_m), float(camera_height_m)
        self.transform = as_config(ResizeCrop, transform, "transform")
        self.batch_size, self.num_workers = batch_size, num_workers
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.sequences: list[KITTISequence] | None = None
        args = locals()
        self.save_hyperparameters({k: plain(args[k]) for k in init_args(type(self))})

    # --- the protocol ---------------------------------------------------------------------------------------
    def setup(self, stage: str | None = None) -> None:
        """Read the sequences and build the protocol (once); ``fit`` and ``validate`` are refused."""
        if stage in ("fit", "validate"):
            raise DatasetError(f"KITTIOdometryDataModule is for evaluation only (BEVPlace's database / query "
                               f"protocol, no training tuples): run `bev2pr vpr test` or `predict` with it; {stage} "
                               f"a model on VPR-NuScenes with bev2pr.data.VPRDataModule")
        if self.sequences is not None:
            return
        sequences = [read_sequence(self.root, s) for s in self.sequence_names]
        for seq in sequences:
            self.transform.params(*seq.image_size)  # a crop that does not fit fails here, not in a worker
            split = self.split_points[seq.name]
            if split >= len(seq):
                raise DatasetError(f"sequence {seq.name} has {len(seq)} frames, so split point {split} leaves no "
                                   f"query: give split_points={{'{seq.name}': N}} with N < {len(seq)}")
        sizes = [len(s) for s in sequences]
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.sequence_index = np.repeat(np.arange(len(sequences)), sizes)
        self.frame = np.concatenate([np.arange(n) for n in sizes]).astype(np.int64)
        self.positions = np.concatenate([s.positions for s in sequences])
        self.database = self.frame < np.array([self.split_points[s.name] for s in sequences])[self.sequence_index]
        pairs = [database_positives(s.positions, self.split_points[s.name], self.positive_radius_m) + off
                 for s, off in zip(sequences, offsets)]
        self.positives = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
        has_positive = np.zeros(len(self.frame), bool)
        has_positive[self.positives[:, 0]] = True
        self.role = np.where(self.database, "database", np.where(has_positive, "query", "left_out"))
        self.counts = {s.name: {r: int((self.role[self.sequence_index == i] == r).sum())
                                for r in ("database", "query", "left_out")} | {"frames": len(s)}
                       for i, s in enumerate(sequences)}
        if not has_positive.any():
            raise DatasetError(f"no query of {', '.join(self.sequence_names)} has a database frame within "
                               f"{self.positive_radius_m:g} m: recall is undefined (check the poses, the split "
                               f"points and positive_radius_m)")
        self.sequences = sequences
        self.bev_from_camera = level_camera_bev_from_camera(self.camera_height_m)

    def rows(self, which: str) -> np.ndarray:
        """Frame rows of ``database``, ``query`` (the queries kept), ``left_out`` (queries without positive),
        ``test`` (database + kept queries) or ``all``."""
        self._need_setup()
        if which == "all":
            return np.arange(len(self.frame))
        if which == "test":
            return np.nonzero(self.role != "left_out")[0]
        if which not in ("database", "query", "left_out"):
            raise DatasetError(f"rows() takes database, query, left_out, test or all; got {which!r}")
        return np.nonzero(self.role == which)[0]

    def retrieval_ground_truth(self) -> RetrievalGroundTruth:
        """The :class:`~bev2pr.eval.RetrievalGroundTruth` of the protocol over every frame row: each frame its
        own scene (no same-scene exclusion), a split per sequence, the ``database`` mask, group ``seq<XX>``,
        no difficulty (``none``)."""
        self._need_setup()
        n = len(self.frame)
        names = np.array([f"seq{s.name}" for s in self.sequences])
        return RetrievalGroundTruth(np.arange(n), self.sequence_index.astype(np.int64), np.full(n, "none"),
                                    self.positives, database=self.database.copy(), group=names[self.sequence_index])

    def summary(self) -> str:
        """A Markdown table of the protocol per sequence: frames, split point, database, queries kept, left out."""
        self._need_setup()
        lines = ["| sequence | frames | split | database | queries | left out |", "|---|---|---|---|---|---|"]
        for s in self.sequence_names:
            c = self.counts[s]
            lines.append(f"| {s} | {c['frames']} | {self.split_points[s]} | {c['database']} | {c['query']} | "
                         f"{c['left_out']} |")
        return "\n".join(lines)

    def content_key(self) -> str:
        """A sha256 of what a model sees of every frame: the protocol's settings, the transform, each sequence's
        calib and poses, and each image file's size and modification time (to key caches of model outputs)."""
        self._need_setup()
        h = hashlib.sha256(json.dumps({"root": str(Path(self.root).resolve()), "sequences": self.sequence_names,
                                       "transform": plain(self.transform), "height": self.camera_height_m,
                                       "version": KITTI_DATA_VERSION}, sort_keys=True).encode())
        for seq in self.sequences:
            h.update(seq.intrinsics.tobytes() + seq.centre.tobytes() + seq.poses.tobytes())
            for i in range(len(seq)):
                try:
                    st = seq.image_path(i).stat()
                    h.update(f"{seq.name}/{i}:{st.st_size}:{st.st_mtime_ns};".encode())
                except OSError:
                    h.update(f"{seq.name}/{i}:missing;".encode())
        return h.hexdigest()

    def _need_setup(self) -> None:
        if self.sequences is None:
            self.setup("test")

    # --- loaders --------------------------------------------------------------------------------------------
    def _dataset(self, rows: np.ndarray) -> KITTIFrames:
        return KITTIFrames(rows, self.sequences, self.sequence_index, self.frame, self.transform,
                           self.camera_height_m)

    def image_loader(self, rows: np.ndarray, batch_size: int | None = None) -> DataLoader:
        """Images and cameras of any frame rows (e.g. to precompute a model's frozen features)."""
        self._need_setup()
        return DataLoader(self._dataset(rows), batch_size=batch_size or self.batch_size, shuffle=False,
                          num_workers=self.num_workers, pin_memory=self.pin_memory)

    def test_dataloader(self) -> DataLoader:
        return self.image_loader(self.rows("test"))

    def predict_dataloader(self) -> DataLoader:
        return self.image_loader(self.rows("all"))


__all__ = ["BEVPLACE_SPLIT_POINTS", "KITTIFrames", "KITTIOdometryDataModule", "KITTISequence", "TABLE6_SEQUENCES",
           "camera_from_projection", "database_positives", "ground_positions", "level_camera_bev_from_camera",
           "level_camera_pose",
           "read_calib", "read_poses", "read_sequence", "sequence_name"]
