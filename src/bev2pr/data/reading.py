"""Front-camera keyframes read through nuscenes-devkit, with the camera pose of DESIGN.md.

Frames: the global frame is nuScenes' (metres, z up). A camera pose is ``R`` (camera → global
rotation, OpenCV camera axes x right, y down, z forward) and ``t`` (camera centre, global), both taken
from the CAM_FRONT ``sample_data``'s own ``ego_pose`` and ``calibrated_sensor``.
"""
from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

from bev2pr.data.errors import DatasetError
from bev2pr.data.tables import INT, STR, TableReader, load_nuscenes, load_table, vector
from bev2pr.protocol import NUSCENES_TABLES, SYNTH_FORMAT, condition_from_description, names_condition
from bev2pr.utils.io import read_output_marker
from bev2pr.utils.warn import warn

CHANNEL = "CAM_FRONT"
HASHED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "log")

class ConditionWarning(UserWarning):
    """Scene descriptions that name no condition and are read as Day (dry)."""


def report_implicit_conditions(scenes: list[tuple[str, str]], where: str, strict: bool = False) -> None:
    """Warn (or, with ``strict``, raise) about ``(name, description)`` pairs that name no condition."""
    silent = [(n, d) for n, d in scenes if not names_condition(d)]
    if not silent:
        return
    names = ", ".join(n for n, _ in silent[:3]) + (", …" if len(silent) > 3 else "")
    text = (f"{len(silent)} of {len(scenes)} scenes in {where} name no condition in their description and are "
            f"read as Day (nuScenes leaves day and dry unsaid): {names}")
    if strict:
        raise DatasetError(text + "; without --strict-conditions (strict_conditions=True) they are read as Day")
    warn(text + "; --strict-conditions (strict_conditions=True) makes this an error", ConditionWarning)


def check_dataroot(dataroot: str | os.PathLike, version: str) -> Path:
    """Raise one :class:`DatasetError` naming the missing path unless ``dataroot/version`` holds all 13 tables."""
    if not isinstance(version, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", version) or version in (".", ".."):
        raise DatasetError(f"version {version!r} is not a table folder name: nuScenes keeps its tables in "
                           f"<dataroot>/<version>/, e.g. v1.0-trainval or v1.0-mini")
    root = Path(dataroot)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"nuScenes dataroot {root} is a file; expected a folder holding '{version}/' (the tables), "
                           f"'samples/' and 'maps/'")
    if not root.is_dir():
        raise DatasetError(f"nuScenes dataroot {root} does not exist; expected a folder holding '{version}/' "
                           f"(the tables), 'samples/' and 'maps/'")
    check_synth_format(root)
    tdir = root / version
    if not tdir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DatasetError(f"version folder {tdir} does not exist; nuScenes keeps its tables in "
                           f"<dataroot>/<version>/ (found versions: {', '.join(found) or 'none'})")
    missing = [t for t in NUSCENES_TABLES if not (tdir / f"{t}.json").is_file()]
    if missing:
        raise DatasetError(f"{tdir} lacks the table(s) {', '.join(f'{m}.json' for m in missing)}; a nuScenes "
                           f"version folder holds all 13: {', '.join(NUSCENES_TABLES)}")
    reader = TableReader(tdir, lambda t, tok: None)
    for rec in load_table(tdir / "map.json"):
        png = root / reader.field("map", rec, "filename", STR)
        if not png.is_file():
            raise DatasetError(f"map raster {png} (named in {tdir / 'map.json'}) is missing; nuScenes ships it "
                               f"under <dataroot>/maps/ and nuscenes-devkit needs it to load")
    return root


def check_synth_format(root: Path) -> None:
    """Raise a :class:`DatasetError` if ``root`` is a ``bev2pr synth`` town of another format than this bev2pr's.

    A dataroot that ``bev2pr synth`` did not write (real nuScenes) has no output marker and passes.
    """
    marker = read_output_marker(root)
    if marker is None or marker.get("command") != "synth":
        return
    got = marker.get("format", 1)  # towns before format 2 recorded none
    if got != SYNTH_FORMAT:
        raise DatasetError(f"{root} is a synthetic town of format {got} (bev2pr synth {marker.get('bev2pr', '?')}); "
                           f"this bev2pr reads town format {SYNTH_FORMAT}, whose map records use nuScenes' own map "
                           f"token and file name and whose lanes run in the ego's direction of travel: generate it "
                           f"again, `bev2pr synth --out {root} --overwrite` with the options it was made with")


@dataclass
class FrontCameraSamples:
    """Every CAM_FRONT keyframe of a dataroot, one row per sample, in scene then time order."""

    dataroot: Path
    version: str
    token: np.ndarray  # (N,) str, the sample_data token
    sample_token: np.ndarray  # (N,) str
    scene: np.ndarray  # (N,) str, scene name
    location: np.ndarray  # (N,) str
    timestamp: np.ndarray  # (N,) int64, µs
    condition: np.ndarray  # (N,) str, one of CONDITIONS
    image: np.ndarray  # (N,) str, path relative to the dataroot
    width: np.ndarray  # (N,) int
    height: np.ndarray  # (N,) int
    intrinsics: np.ndarray  # (N, 3, 3)
    rotation: np.ndarray  # (N, 3, 3) camera → global
    translation: np.ndarray  # (N, 3) camera centre, global
    tables_sha256: str = ""  # of the tables that define samples and poses: names this exact data

    def __len__(self) -> int:
        return len(self.token)

    def cache_root(self, cache_dir: str | os.PathLike) -> Path:
        """``cache_dir/<tables hash>``: caches of this exact dataset never mix with another's."""
        return Path(cache_dir) / self.tables_sha256[:12]

    def image_path(self, i: int) -> Path:
        """Path of sample ``i``'s image file, ``dataroot / image[i]``."""
        return self.dataroot / self.image[i]

    def check_images(self) -> None:
        """Raise naming the first missing image file and how many are missing."""
        missing = [p for p in self.image if not (self.dataroot / p).is_file()]
        if missing:
            raise DatasetError(f"{len(missing)} of {len(self.image)} CAM_FRONT images are missing under "
                               f"{self.dataroot}; the first is {missing[0]}")


def tables_hash(dataroot: Path, version: str) -> str:
    """sha256 of the tables that define the samples and their poses."""
    h = hashlib.sha256()
    for name in HASHED_TABLES:
        h.update(name.encode())
        with open(dataroot / version / f"{name}.json", "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                h.update(chunk)
    return h.hexdigest()


def _pinhole(v) -> bool:
    return (isinstance(v, list) and len(v) == 3 and all(vector(3)[0](r) for r in v) and v[0][0] > 0 and v[1][1] > 0
            and v[1][0] == 0 and list(v[2]) == [0, 0, 1])


INTRINSICS = (_pinhole, "a 3x3 pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
RELATIVE_PATH = (lambda v: isinstance(v, str) and bool(v) and not os.path.isabs(v) and ".." not in Path(v).parts,
                 "a path relative to the dataroot, inside it (e.g. samples/CAM_FRONT/….jpg)")
POSITIVE_INT = (lambda v: INT[0](v) and v > 0, "a positive integer")
QUATERNION = (lambda v: vector(4)[0](v) and sum(x * x for x in v) > 1e-12, "a non-zero quaternion [w, x, y, z]")


def read_front_camera(dataroot: str | os.PathLike, version: str, nusc=None,
                      strict_conditions: bool = False) -> FrontCameraSamples:
    """Read the CAM_FRONT keyframes of ``dataroot/version`` with nuscenes-devkit.

    Args:
        dataroot: the nuScenes dataroot (real or synthetic).
        version: the table folder, e.g. ``v1.0-trainval`` or ``v1.0-mini``.
        nusc: an already loaded ``nuscenes.nuscenes.NuScenes`` of the same dataroot (saves loading twice).
        strict_conditions: raise, instead of warning (:class:`ConditionWarning`), when a scene
            description names no condition (see :func:`condition_from_description`).

    Raises:
        DatasetError: a missing or broken dataroot, naming the file, the record and the field.
    """
    root = check_dataroot(dataroot, version)
    if nusc is None:
        nusc = load_nuscenes(root, version)
    tab = TableReader(root / version, nusc.get)
    rows: dict[str, list] = {k: [] for k in ("token", "sample_token", "scene", "location", "timestamp", "condition",
                                             "image", "width", "height", "K", "R", "t")}
    described = []
    for scene in sorted(nusc.scene, key=lambda s: str(s.get("name", ""))):
        name = tab.field("scene", scene, "name", STR)
        log = tab.follow("scene", scene, "log_token", "log")
        location = tab.field("log", log, "location", STR)
        description = tab.field("scene", scene, "description", STR)
        described.append((name, description))
        cond = condition_from_description(description)
        sample = tab.follow("scene", scene, "first_sample_token", "sample")
        seen = set()
        while True:
            if sample["token"] in seen:
                raise DatasetError(f"{tab.where('sample', sample)}: the 'next' chain of scene {name} comes back "
                                   f"to this sample; a scene's samples must form a chain")
            seen.add(sample["token"])
            if sample.get("scene_token") != scene["token"]:
                raise DatasetError(f"{tab.where('sample', sample)} is reached from scene {name} but its field "
                                   f"'scene_token' names {sample.get('scene_token')!r}")
            sd_token = sample.get("data", {}).get(CHANNEL)
            if sd_token is not None:
                sd = nusc.get("sample_data", sd_token)
                ep = tab.follow("sample_data", sd, "ego_pose_token", "ego_pose")
                cs = tab.follow("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
                R_ego = Quaternion(tab.field("ego_pose", ep, "rotation", QUATERNION)).rotation_matrix
                R_cam = Quaternion(tab.field("calibrated_sensor", cs, "rotation", QUATERNION)).rotation_matrix
                rows["token"].append(sd_token)
                rows["sample_token"].append(sample["token"])
                rows["scene"].append(name)
                rows["location"].append(location)
                rows["timestamp"].append(int(tab.field("sample_data", sd, "timestamp", INT)))
                rows["condition"].append(cond)
                rows["image"].append(tab.field("sample_data", sd, "filename", RELATIVE_PATH))
                rows["width"].append(int(tab.field("sample_data", sd, "width", POSITIVE_INT)))
                rows["height"].append(int(tab.field("sample_data", sd, "height", POSITIVE_INT)))
                rows["K"].append(np.asarray(tab.field("calibrated_sensor", cs, "camera_intrinsic", INTRINSICS),
                                            dtype=np.float64))
                rows["R"].append(R_ego @ R_cam)
                rows["t"].append(np.asarray(tab.field("ego_pose", ep, "translation", vector(3)))
                                 + R_ego @ np.asarray(tab.field("calibrated_sensor", cs, "translation", vector(3))))
            nxt = tab.field("sample", sample, "next", STR)
            if not nxt:
                break
            sample = tab.follow("sample", sample, "next", "sample")
    if not rows["token"]:
        raise DatasetError(f"{root / version} has no {CHANNEL} keyframes")
    report_implicit_conditions(described, str(root / version), strict_conditions)
    return FrontCameraSamples(
        dataroot=root, version=version,
        token=np.array(rows["token"]), sample_token=np.array(rows["sample_token"]),
        scene=np.array(rows["scene"]), location=np.array(rows["location"]),
        timestamp=np.array(rows["timestamp"], dtype=np.int64), condition=np.array(rows["condition"]),
        image=np.array(rows["image"]), width=np.array(rows["width"]), height=np.array(rows["height"]),
        intrinsics=np.stack(rows["K"]), rotation=np.stack(rows["R"]), translation=np.stack(rows["t"]),
        tables_sha256=tables_hash(root, version),
    )
