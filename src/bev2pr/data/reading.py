"""Front-camera keyframes read through nuscenes-devkit, with the camera pose of DESIGN.md.

Frames: the global frame is nuScenes' (metres, z up). A camera pose is ``R`` (camera → global
rotation, OpenCV camera axes x right, y down, z forward) and ``t`` (camera centre, global), both taken
from the CAM_FRONT ``sample_data``'s own ``ego_pose`` and ``calibrated_sensor``.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
CONDITIONS = ("day", "night", "day_rain", "night_rain")
CHANNEL = "CAM_FRONT"
HASHED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "log")


class DatasetError(ValueError):
    """A dataroot, table, image or index that is not what bev2pr needs; the message says what is expected."""


def condition_from_description(description: str) -> str:
    """``day`` / ``night`` / ``day_rain`` / ``night_rain`` from the words *night* and *rain* (case-insensitive)."""
    d = description.lower()
    night = re.search(r"\bnight\b", d) is not None
    rain = re.search(r"\brain\w*\b", d) is not None
    return ("night" if night else "day") + ("_rain" if rain else "")


def check_dataroot(dataroot: str | os.PathLike, version: str) -> Path:
    """Raise one :class:`DatasetError` naming the missing path unless ``dataroot/version`` holds all 13 tables."""
    root = Path(dataroot)
    if not root.is_dir():
        raise DatasetError(f"nuScenes dataroot {root} does not exist; expected a folder holding '{version}/' "
                           f"(the tables), 'samples/' and 'maps/'")
    tdir = root / version
    if not tdir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DatasetError(f"version folder {tdir} does not exist; nuScenes keeps its tables in "
                           f"<dataroot>/<version>/ (found versions: {', '.join(found) or 'none'})")
    missing = [t for t in TABLES if not (tdir / f"{t}.json").is_file()]
    if missing:
        raise DatasetError(f"{tdir} lacks the table(s) {', '.join(f'{m}.json' for m in missing)}; a nuScenes "
                           f"version folder holds all 13: {', '.join(TABLES)}")
    try:
        maps = json.loads((tdir / "map.json").read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{tdir / 'map.json'} is not valid JSON: {err}") from None
    for rec in maps:
        png = root / rec.get("filename", "")
        if not png.is_file():
            raise DatasetError(f"map raster {png} (named in {tdir / 'map.json'}) is missing; nuScenes ships it "
                               f"under <dataroot>/maps/ and nuscenes-devkit needs it to load")
    return root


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


def read_front_camera(dataroot: str | os.PathLike, version: str, nusc=None) -> FrontCameraSamples:
    """Read the CAM_FRONT keyframes of ``dataroot/version`` with nuscenes-devkit.

    Args:
        dataroot: the nuScenes dataroot (real or synthetic).
        version: the table folder, e.g. ``v1.0-trainval`` or ``v1.0-mini``.
        nusc: an already loaded ``nuscenes.nuscenes.NuScenes`` of the same dataroot (saves loading twice).
    """
    root = check_dataroot(dataroot, version)
    if nusc is None:
        from nuscenes.nuscenes import NuScenes

        nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
    rows: dict[str, list] = {k: [] for k in ("token", "sample_token", "scene", "location", "timestamp", "condition",
                                             "image", "width", "height", "K", "R", "t")}
    for scene in sorted(nusc.scene, key=lambda s: s["name"]):
        log = nusc.get("log", scene["log_token"])
        cond = condition_from_description(scene.get("description", ""))
        tok = scene["first_sample_token"]
        while tok:
            sample = nusc.get("sample", tok)
            sd_token = sample["data"].get(CHANNEL)
            if sd_token is not None:
                sd = nusc.get("sample_data", sd_token)
                ep = nusc.get("ego_pose", sd["ego_pose_token"])
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                R_ego = Quaternion(ep["rotation"]).rotation_matrix
                rows["token"].append(sd_token)
                rows["sample_token"].append(tok)
                rows["scene"].append(scene["name"])
                rows["location"].append(log["location"])
                rows["timestamp"].append(int(sd["timestamp"]))
                rows["condition"].append(cond)
                rows["image"].append(sd["filename"])
                rows["width"].append(int(sd["width"]))
                rows["height"].append(int(sd["height"]))
                rows["K"].append(np.asarray(cs["camera_intrinsic"], dtype=np.float64))
                rows["R"].append(R_ego @ Quaternion(cs["rotation"]).rotation_matrix)
                rows["t"].append(np.asarray(ep["translation"]) + R_ego @ np.asarray(cs["translation"]))
            tok = sample["next"]
    if not rows["token"]:
        raise DatasetError(f"{root / version} has no {CHANNEL} keyframes")
    return FrontCameraSamples(
        dataroot=root, version=version,
        token=np.array(rows["token"]), sample_token=np.array(rows["sample_token"]),
        scene=np.array(rows["scene"]), location=np.array(rows["location"]),
        timestamp=np.array(rows["timestamp"], dtype=np.int64), condition=np.array(rows["condition"]),
        image=np.array(rows["image"]), width=np.array(rows["width"]), height=np.array(rows["height"]),
        intrinsics=np.stack(rows["K"]), rotation=np.stack(rows["R"]), translation=np.stack(rows["t"]),
        tables_sha256=tables_hash(root, version),
    )
