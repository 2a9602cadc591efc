"""The VPR-NuScenes index (paper §IV-A, made exact in DESIGN.md "Dataset rules").

* Positives of a query: samples of *other* scenes of the same location whose image positions are
  closer than ``dist_m`` (10 m) and whose view directions differ by less than ``angle_deg`` (30°).
  Both bounds are strict. Frames of the same scene are never positives nor negatives.
* Pair difficulty from Table 1; a query is Easy if it has an Easy positive, else Semi-Hard if it has a
  Semi-Hard one, else Hard.
* Scene graph: ``sim(A→B)`` = fraction of A's samples with a positive in B. Scenes with no edge are
  isolated: split ``bev_only`` (Stage I only).
* Train/test split: whole scenes, each condition split in the same proportion, deterministic for a
  seed; positives that cross the split are dropped and a sample with no positive left in its split is
  not a query (difficulty ``none``).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bev2pr.data.errors import DatasetError
from bev2pr.data.reading import FrontCameraSamples
from bev2pr.geometry import camera_heading, image_position, quaternions, rotation_matrices
from bev2pr.protocol import CONDITIONS, DIFFICULTIES, SPLITS, difficulties_from_pairs, is_night, positive_pairs
from bev2pr.utils.io import atomic_output_dir

INDEX_FILES = ("samples.csv", "positives.csv", "meta.json")
SAMPLE_COLUMNS = ("sample_data_token", "sample_token", "scene_name", "location", "timestamp", "condition", "split",
                  "difficulty", "x", "y", "heading_deg", "image", "width", "height",
                  # The camera, exactly (so that the datasets need no devkit): centre, camera → global
                  # rotation as a quaternion (w, x, y, z), pinhole intrinsics.
                  "cam_x", "cam_y", "cam_z", "qw", "qx", "qy", "qz", "fx", "fy", "cx", "cy", "skew")
EXACT_COLUMNS = ("cam_x", "cam_y", "cam_z", "qw", "qx", "qy", "qz", "fx", "fy", "cx", "cy", "skew")
INDEX_FORMAT = 2  # bumped when the files change; an index of another format is rebuilt


@dataclass(frozen=True)
class IndexConfig:
    """Thresholds and split options of the index; stored in ``meta.json`` and checked on load."""

    dist_m: float = 10.0
    angle_deg: float = 30.0
    ahead_m: float = 25.0
    seed: int = 0
    test_fraction: float = 0.3

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and its valid range."""
        checks = (("dist_m", lambda v: v > 0, "> 0"), ("angle_deg", lambda v: 0 < v <= 180, "in (0, 180]"),
                  ("ahead_m", lambda v: v >= 0, "≥ 0"), ("test_fraction", lambda v: 0 < v < 1, "in (0, 1)"))
        for name, ok, want in checks:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) \
                    or not ok(v):
                raise DatasetError(f"{name} must be a finite number {want}, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise DatasetError(f"seed must be an integer ≥ 0, got {self.seed!r}")


def scene_graph(pairs: np.ndarray, scene_ids: np.ndarray, n_scenes: int) -> np.ndarray:
    """``(S, S)`` similarity: ``sim[A, B]`` = fraction of A's samples with a positive in B."""
    counts = np.bincount(scene_ids, minlength=n_scenes).astype(np.float64)
    has = np.zeros((n_scenes, n_scenes), np.float64)
    if len(pairs):
        # (sample, other scene) incidences, each counted once.
        inc = np.concatenate([np.stack([pairs[:, 0], scene_ids[pairs[:, 1]]], 1),
                              np.stack([pairs[:, 1], scene_ids[pairs[:, 0]]], 1)])
        inc = np.unique(inc, axis=0)
        np.add.at(has, (scene_ids[inc[:, 0]], inc[:, 1]), 1.0)
    return has / np.maximum(counts, 1)[:, None]


def _split_score(split_of_scene, scene_ids, cond, pairs, pooled: np.ndarray | None = None) -> tuple:
    """``pooled``: every sample's kind over all ``pairs`` (the same for every draw), for test queries that rank
    both sides (validation against train); ``None`` counts their own split's pairs only."""
    split = split_of_scene[scene_ids]
    keep = split[pairs[:, 0]] == split[pairs[:, 1]] if len(pairs) else np.zeros(0, bool)
    kept = pairs[keep]
    diffs = difficulties_from_pairs(len(scene_ids), cond, kept)
    asked = diffs if pooled is None else pooled
    score = []
    for s, d in (("test", asked), ("train", diffs)):
        in_s = (split == s) & (d != "none")
        score.append(len(set(d[in_s])))
        score.append(len(set(cond[in_s])))
    kinds_test, conds_test, kinds_train, conds_train = score
    rest = (conds_test + conds_train, kinds_train, int(keep.sum()))
    if pooled is None:
        return (kinds_test, *rest)
    # Then the rarest kind's query count: a validation subset of two queries only adds noise to the mean.
    _, counts = np.unique(asked[(split == "test") & (asked != "none")], return_counts=True)
    return (kinds_test, int(counts.min()) if len(counts) else 0, *rest)


def split_scenes(scene_cond: np.ndarray, connected: np.ndarray, scene_ids: np.ndarray, cond: np.ndarray,
                 pairs: np.ndarray, test_fraction: float, seed: int, candidates: int = 64,
                 per_light: bool = False, pooled: bool = False) -> np.ndarray:
    """Split of each scene (``train`` / ``test`` / ``bev_only``), deterministic for ``seed``.

    Connected scenes of each condition go to test in the proportion ``test_fraction`` (at least one
    per condition when it has two or more scenes, never all). ``per_light`` also moves at least one scene
    of each light (day, night: Table 1's hard pairs) that has two or more, when its conditions moved none.
    Among ``candidates`` random draws the one keeping the most query kinds in test, then the most
    conditions, then the most positives wins. ``pooled`` counts a test query's kind over all ``pairs``, as a
    query that ranks both sides does (validation against train), instead of over its own split's, and next
    to the most kinds prefers the draw whose rarest kind has the most queries.
    """
    rng = np.random.default_rng(seed)
    n = len(scene_cond)
    asked = difficulties_from_pairs(len(scene_ids), cond, pairs) if pooled else None
    best, best_score = None, None
    for _ in range(candidates):
        split = np.where(connected, "train", "bev_only").astype("<U8")
        for c in CONDITIONS:
            members = np.nonzero(connected & (scene_cond == c))[0]
            if len(members) < 2:
                continue
            k = int(np.clip(round(test_fraction * len(members)), 1, len(members) - 1))
            split[rng.permutation(members)[:k]] = "test"
        if per_light:
            night = is_night(scene_cond)
            for light in (~night, night):
                members = np.nonzero(connected & light)[0]
                if len(members) >= 2 and not (split[members] == "test").any():
                    split[rng.choice(members)] = "test"
        score = _split_score(split, scene_ids, cond, pairs, asked)
        if best_score is None or score > best_score:
            best, best_score = split, score
    assert best is not None or n == 0
    return best if best is not None else np.zeros(0, "<U8")


def carve_validation(index: VPRIndex, fraction: float, seed: int = 0) -> np.ndarray:
    """``(N,)`` split of every row with whole ``train`` scenes moved to ``val``, for checkpoint selection.

    The same rule as the train/test split, applied inside ``train``: each condition's connected scenes go
    to ``val`` in the proportion ``fraction`` (at least one per condition that has two), and at least one
    scene of each light (day, night) that has two, so that validation holds hard queries (other light) where
    the town has them; among random draws the one with the most query kinds (easy, semi-hard, hard) in
    ``val``, as validation asks them (against ``val`` and ``train``), wins (:func:`split_scenes`),
    deterministic for ``seed``. Test is untouched, so it stays the
    paper's protocol. Stage I and Stage II carve alike and leave ``val`` out of their training.
    ``fraction = 0`` changes nothing; a ``fraction > 0`` that moves no scene (no light has two connected
    training scenes) raises :class:`DatasetError`.
    """
    split = np.asarray(index["split"]).astype("<U8").copy()
    if not 0 <= fraction < 1:
        raise DatasetError(f"val_fraction must lie in [0, 1), got {fraction!r}")
    rows = index.rows("train")
    if fraction == 0 or not len(rows):
        return split
    local = -np.ones(len(index), np.int64)
    local[rows] = np.arange(len(rows))
    pos = index.positives
    pos = local[pos[(local[pos[:, 0]] >= 0) & (local[pos[:, 1]] >= 0)]]
    pos = np.unique(np.sort(pos, axis=1), axis=0) if len(pos) else np.zeros((0, 2), np.int64)
    _, sid = np.unique(index["scene_name"][rows], return_inverse=True)
    cond = np.asarray(index["condition"][rows]).astype(str)
    n_scenes = int(sid.max()) + 1
    sim = scene_graph(pos, sid, n_scenes)
    connected = (sim.sum(axis=1) > 0) | (sim.sum(axis=0) > 0)
    _, first = np.unique(sid, return_index=True)
    of_scene = split_scenes(cond[first], connected, sid, cond, pos, fraction, seed, per_light=True, pooled=True)
    moved = of_scene[sid] == "test"
    if not moved.any():
        raise DatasetError(f"val_fraction = {fraction:g} carves no validation scene: no light (day, night) has "
                           "two connected training scenes; use a larger world, or val_fraction = 0 to validate on test")
    split[rows[moved]] = "val"
    return split


@dataclass
class VPRIndex:
    """The index: one row per CAM_FRONT sample, positives within one split, and its configuration."""

    config: IndexConfig
    columns: dict[str, np.ndarray]  # SAMPLE_COLUMNS → (N,) arrays
    positives: np.ndarray  # (P, 2) int row indices (query, positive), both directions, same split
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.columns["sample_data_token"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def tokens(self) -> np.ndarray:
        """``(N,)`` sample_data token of each row."""
        return self.columns["sample_data_token"]

    def rows(self, split: str | Sequence[str]) -> np.ndarray:
        """Row indices of the samples in a split (or several)."""
        splits = [split] if isinstance(split, str) else list(split)
        bad = [s for s in splits if s not in SPLITS]
        if bad:
            raise DatasetError(f"unknown split(s) {bad}; valid: {', '.join(SPLITS)}")
        return np.nonzero(np.isin(self.columns["split"], splits))[0]

    def samples(self, dataroot: str | os.PathLike) -> FrontCameraSamples:
        """The index's samples as :class:`FrontCameraSamples` of ``dataroot``, without the devkit.

        Row ``i`` of the result is row ``i`` of the index; ``tables_sha256`` is the index's.
        """
        c = self.columns
        n = len(self)
        K = np.zeros((n, 3, 3))
        K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 0, 1], K[:, 2, 2] = (
            c["fx"], c["fy"], c["cx"], c["cy"], c["skew"], 1.0)
        q = np.stack([c["qw"], c["qx"], c["qy"], c["qz"]], axis=1)
        return FrontCameraSamples(
            dataroot=Path(dataroot), version=str(self.meta.get("version", "")), token=c["sample_data_token"],
            sample_token=c["sample_token"], scene=c["scene_name"], location=c["location"],
            timestamp=c["timestamp"], condition=c["condition"], image=c["image"], width=c["width"],
            height=c["height"], intrinsics=K, rotation=rotation_matrices(q),
            translation=np.stack([c["cam_x"], c["cam_y"], c["cam_z"]], axis=1),
            tables_sha256=str(self.meta.get("tables_sha256", "")))

    def positives_of(self, row: int) -> np.ndarray:
        """``(k,)`` index rows of the positives of ``row`` (all in its split)."""
        p = self.positives
        return p[p[:, 0] == row, 1]

    def scene_ids(self) -> np.ndarray:
        """``(N,)`` int id of each row's scene (ids follow the sorted scene names)."""
        _, inv = np.unique(self.columns["scene_name"], return_inverse=True)
        return inv.astype(np.int64)

    # --- persistence -----------------------------------------------------------------------------------
    def save(self, out: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write ``samples.csv``, ``positives.csv`` and ``meta.json`` as one folder, atomically.

        The files are written into a hidden sibling folder that then replaces ``out`` in one rename, so
        readers never see files of two builds. ``out`` must be absent or empty, or — with ``overwrite`` —
        an earlier output of ``bev2pr index`` (see :func:`bev2pr.utils.io.atomic_output_dir`).
        """
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(SAMPLE_COLUMNS)
        cols = [self.columns[c] for c in SAMPLE_COLUMNS]
        exact = [c in EXACT_COLUMNS for c in SAMPLE_COLUMNS]
        for row in zip(*cols):
            w.writerow([_fmt(v, e) for v, e in zip(row, exact)])
        samples_csv = buf.getvalue()
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(("query_token", "positive_token"))
        tok = self.tokens
        for q, p in self.positives:
            w.writerow((tok[q], tok[p]))
        with atomic_output_dir(out, "index", overwrite) as tmp:
            (tmp / "samples.csv").write_text(samples_csv)
            (tmp / "positives.csv").write_text(buf.getvalue())
            meta = {k: asdict(v) if dataclasses.is_dataclass(v) else v for k, v in self.meta.items()}  # a loaded
            (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")  # index holds IndexConfig
        return Path(out)

    @classmethod
    def load(cls, path: str | os.PathLike, expect: IndexConfig | None = None,
             tables_sha256: str | None = None, source: str | None = None) -> VPRIndex:
        """Load an index folder.

        Args:
            expect: raise if the index was built with other thresholds or split options.
            tables_sha256: raise if the index was built from other tables (see ``FrontCameraSamples``).
            source: the table folder ``tables_sha256`` was read from, for the message.

        Raises:
            DatasetError: naming the file, the line and the field, for a missing, truncated or edited index.
        """
        path = Path(path)
        rebuild = f"rebuild it with `bev2pr index --out {path} --overwrite`"
        if not path.is_dir():
            raise DatasetError(f"index folder {path} does not exist; build it with `bev2pr index --out {path}`")
        for name in INDEX_FILES:
            if not (path / name).is_file():
                raise DatasetError(f"index folder {path} lacks {name}; build it with `bev2pr index --out {path}`")
        meta = _load_meta(path / "meta.json", rebuild)
        config = meta["config"]
        if expect is not None and expect != config:
            diff = {k: (v, getattr(expect, k)) for k, v in asdict(config).items() if getattr(expect, k) != v}
            pretty = ", ".join(f"{k}: index has {a}, asked {b}" for k, (a, b) in diff.items())
            raise DatasetError(f"index {path} was built with other settings ({pretty}); rebuild it or ask for "
                               f"the index's settings")
        if tables_sha256 is not None and meta.get("tables_sha256") != tables_sha256:
            built = f"{meta.get('dataroot')}/{meta.get('version')}"
            now = source or "the tables given"
            raise DatasetError(f"index {path} was built from the tables of {built} (sha256 "
                               f"{str(meta.get('tables_sha256'))[:12]}), not from those of {now} (sha256 "
                               f"{tables_sha256[:12]}): another dataroot, or tables changed since; {rebuild}")
        columns = _load_samples(path / "samples.csv", rebuild)
        row_of = {t: i for i, t in enumerate(columns["sample_data_token"])}
        pos = []
        with open(path / "positives.csv", newline="") as f:
            reader = csv.reader(f)
            if next(reader, None) != ["query_token", "positive_token"]:
                raise DatasetError(f"{path / 'positives.csv'}: line 1 must be the header "
                                   f"'query_token,positive_token'; {rebuild}")
            for line, rec in enumerate(reader, start=2):
                if len(rec) != 2:
                    raise DatasetError(f"{path / 'positives.csv'}: line {line} has {len(rec)} fields, expected 2 "
                                       f"(query_token, positive_token); {rebuild}")
                missing = [t for t in rec if t not in row_of]
                if missing:
                    raise DatasetError(f"{path / 'positives.csv'}: line {line} names sample {missing[0]} that "
                                       f"samples.csv lacks: the files are of different builds; {rebuild}")
                pos.append((row_of[rec[0]], row_of[rec[1]]))
        return cls(config, columns, np.array(pos, dtype=np.int64).reshape(-1, 2), meta)

    def table2(self) -> str:
        """The paper's Table 2 for this index: per split, samples per condition and per difficulty."""
        head = f"{'split':<9}{'D':>7}{'N':>7}{'D&R':>7}{'N&R':>7} |{'E':>7}{'SH':>7}{'H':>7}{'none':>7} |" \
               f"{'scenes':>7}{'samples':>8}"
        lines = [head, "-" * len(head)]
        for s in SPLITS:
            rows = self.rows(s)
            cond = self.columns["condition"][rows]
            diff = self.columns["difficulty"][rows]
            c = [int((cond == k).sum()) for k in CONDITIONS]
            d = [int((diff == k).sum()) for k in (*DIFFICULTIES, "none")]
            n_sc = len(set(self.columns["scene_name"][rows]))
            lines.append(f"{s:<9}" + "".join(f"{v:>7}" for v in c) + " |" + "".join(f"{v:>7}" for v in d)
                         + f" |{n_sc:>7}{len(rows):>8}")
        return "\n".join(lines)


def _fmt(v, exact: bool = False) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if exact else f"{float(v):.4f}"
    return str(v)


INT_COLUMNS = ("timestamp", "width", "height")
FLOAT_COLUMNS = ("x", "y", "heading_deg", *EXACT_COLUMNS)
ALLOWED_VALUES = {"condition": CONDITIONS, "split": SPLITS, "difficulty": (*DIFFICULTIES, "none")}


def _load_meta(path: Path, rebuild: str) -> dict:
    """``meta.json`` with its ``config`` parsed into an :class:`IndexConfig` (one clear error otherwise)."""
    try:
        meta = json.loads(path.read_text())
    except ValueError as err:
        raise DatasetError(f"{path} is not valid JSON ({err}); was it cut short? {rebuild}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise DatasetError(f"{path} must be a JSON object with a 'config' object (the index settings); {rebuild}")
    if meta.get("format") != INDEX_FORMAT:
        raise DatasetError(f"{path} is of index format {meta.get('format', 1)}, this bev2pr reads format "
                           f"{INDEX_FORMAT}; {rebuild}")
    fields = {f.name for f in dataclasses.fields(IndexConfig)}
    raw = meta["config"]
    if set(raw) != fields:
        missing, extra = sorted(fields - set(raw)), sorted(set(raw) - fields)
        raise DatasetError(f"{path}: 'config' must hold exactly {', '.join(sorted(fields))}"
                           + (f"; missing {', '.join(missing)}" if missing else "")
                           + (f"; unknown {', '.join(extra)}" if extra else "") + f"; {rebuild}")
    config = IndexConfig(**raw)
    try:
        config.validate()
    except ValueError as err:
        raise DatasetError(f"{path}: 'config' is invalid: {err}; {rebuild}") from None
    return {**meta, "config": config}


def _load_samples(path: Path, rebuild: str) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, [])
        missing = [c for c in SAMPLE_COLUMNS if c not in header]
        if missing:
            raise DatasetError(f"{path} lacks the column(s) {', '.join(missing)}; {rebuild}")
        data = []
        for line, rec in enumerate(reader, start=2):
            if len(rec) != len(header):
                raise DatasetError(f"{path}: line {line} has {len(rec)} fields, the header {len(header)}; {rebuild}")
            data.append(rec)
    if not data:
        raise DatasetError(f"{path} holds no samples; {rebuild}")
    col = {h: k for k, h in enumerate(header)}
    columns = {}
    for c in SAMPLE_COLUMNS:
        values = [r[col[c]] for r in data]
        kind = int if c in INT_COLUMNS else float if c in FLOAT_COLUMNS else str
        if kind is str:
            arr = np.array(values).astype(str)
            bad = ~np.isin(arr, ALLOWED_VALUES[c]) if c in ALLOWED_VALUES else np.zeros(len(arr), bool)
            want = f"one of {', '.join(ALLOWED_VALUES.get(c, ()))}"
        else:
            arr, bad = _numbers(values, kind)
            want = "an integer" if kind is int else "a finite number"
        if bad.any():
            k = int(np.argmax(bad))
            raise DatasetError(f"{path}: line {k + 2}, column {c} is {values[k]!r}, expected {want}; {rebuild}")
        columns[c] = arr
    tokens, counts = np.unique(columns["sample_data_token"], return_counts=True)
    if (counts > 1).any():
        raise DatasetError(f"{path}: sample {tokens[counts > 1][0]} appears {counts.max()} times; {rebuild}")
    return columns


def _numbers(values: list[str], kind: type) -> tuple[np.ndarray, np.ndarray]:
    """Parse strings as ``kind``; returns the array and a mask of the values that are not valid ``kind``."""
    out = np.zeros(len(values), np.int64 if kind is int else np.float64)
    bad = np.zeros(len(values), bool)
    for k, v in enumerate(values):
        try:
            out[k] = kind(v)
            bad[k] = kind is float and not math.isfinite(out[k])
        except (ValueError, OverflowError):
            bad[k] = True
    return out, bad


def build_index_arrays(scene: np.ndarray, location: np.ndarray, condition: np.ndarray, cam_xy: np.ndarray,
                       heading: np.ndarray, config: IndexConfig = IndexConfig()) -> dict[str, np.ndarray]:
    """The rules on plain arrays (one row per sample): image positions, positives, split and difficulty.

    Returns ``x``, ``y`` (image position), ``split``, ``difficulty``, ``positives`` (both directions,
    within one split) and ``scene_similarity`` (the scene graph, rows/cols in ``np.unique(scene)`` order).
    """
    config.validate()
    scene, location, condition = (np.asarray(a).astype(str) for a in (scene, location, condition))
    heading = np.asarray(heading, dtype=np.float64)
    bad = sorted(set(condition) - set(CONDITIONS))
    if bad:
        raise DatasetError(f"unknown condition(s) {bad}; valid: {', '.join(CONDITIONS)}")
    xy = image_position(np.asarray(cam_xy, dtype=np.float64), np.asarray(heading, dtype=np.float64), config.ahead_m)
    names, scene_ids = np.unique(scene, return_inverse=True)
    pairs = positive_pairs(xy, heading, scene, location, config.dist_m, config.angle_deg)
    sim = scene_graph(pairs, scene_ids, len(names))
    connected = (sim.sum(axis=1) > 0) | (sim.sum(axis=0) > 0)
    # A scene's condition is that of its samples (they share one description).
    _, first = np.unique(scene_ids, return_index=True)
    scene_cond = condition[first]
    split_of_scene = split_scenes(scene_cond, connected, scene_ids, condition, pairs, config.test_fraction,
                                  config.seed)
    split = split_of_scene[scene_ids] if len(names) else np.zeros(0, "<U8")
    if len(pairs):
        pairs = pairs[split[pairs[:, 0]] == split[pairs[:, 1]]]
    difficulty = difficulties_from_pairs(len(scene), condition, pairs)
    both = np.concatenate([pairs, pairs[:, ::-1]]) if len(pairs) else np.zeros((0, 2), np.int64)
    both = both[np.lexsort((both[:, 1], both[:, 0]))] if len(both) else both
    return {"x": xy[:, 0], "y": xy[:, 1], "split": split.astype(str), "difficulty": difficulty,
            "positives": both, "scene_similarity": sim}


def build_index(samples: FrontCameraSamples, config: IndexConfig = IndexConfig()) -> VPRIndex:
    """Build the index of every CAM_FRONT keyframe read from a dataroot."""
    from importlib.metadata import version as pkg_version

    from bev2pr import __version__

    heading = camera_heading(samples.rotation)
    res = build_index_arrays(samples.scene, samples.location, samples.condition, samples.translation[:, :2],
                             heading, config)
    if len(res["positives"]) == 0:
        raise DatasetError(
            f"no sample of {samples.dataroot / samples.version} has a positive (another scene's sample within "
            f"{config.dist_m} m and {config.angle_deg}°): place recognition needs revisits of the same places")
    K = samples.intrinsics
    quats = quaternions(samples.rotation)
    columns = {
        "sample_data_token": samples.token, "sample_token": samples.sample_token, "scene_name": samples.scene,
        "location": samples.location, "timestamp": samples.timestamp, "condition": samples.condition,
        "split": res["split"], "difficulty": res["difficulty"], "x": res["x"], "y": res["y"],
        "heading_deg": np.rad2deg(heading), "image": samples.image, "width": samples.width, "height": samples.height,
        "cam_x": samples.translation[:, 0], "cam_y": samples.translation[:, 1], "cam_z": samples.translation[:, 2],
        "qw": quats[:, 0], "qx": quats[:, 1], "qy": quats[:, 2], "qz": quats[:, 3],
        "fx": K[:, 0, 0], "fy": K[:, 1, 1], "cx": K[:, 0, 2], "cy": K[:, 1, 2], "skew": K[:, 0, 1],
    }
    meta = {
        "format": INDEX_FORMAT,
        "config": asdict(config),
        "dataroot": str(samples.dataroot), "version": samples.version,
        "tables_sha256": samples.tables_sha256,
        "nuscenes_devkit": pkg_version("nuscenes-devkit"), "bev2pr": __version__,
        "samples": int(len(samples)), "positive_pairs": int(len(res["positives"]) // 2),
        "isolated_scenes": sorted(set(samples.scene[res["split"] == "bev_only"])),
    }
    return VPRIndex(config, columns, res["positives"], meta)
