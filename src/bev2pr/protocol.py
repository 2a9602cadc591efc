"""The VPR-NuScenes protocol's vocabulary: conditions, Table 1 difficulty, splits, the nuScenes tables.

The bottom of the house, shared by the dataset reader, the index, the metric and the synthetic world;
it imports numpy only.

* Conditions: Day, Night, Day&Rain, Night&Rain (:data:`CONDITIONS`), read from a scene's
  description (:func:`condition_from_description`).
* Pair difficulty, paper Table 1: same light and weather → Easy; same light, other weather →
  Semi-Hard; other light → Hard. A query is Easy if any positive is Easy, else Semi-Hard if any is
  Semi-Hard, else Hard (:data:`DIFFICULTIES` in that precedence; ``none`` without positives).
* Splits: ``train``, ``test`` (scene-disjoint) and ``bev_only`` (isolated scenes, Stage I only); both stages
  validate on :data:`DEFAULT_VAL_FRACTION` of the training scenes by default.
* The same place: image positions closer than 10 m and views within 30° (:func:`same_place` for one pair,
  :func:`positive_pairs` for all positives of a dataset, which also need different scenes of one location).
* KITTI Odometry in BEVPlace's protocol (the paper's Table 6): its sequences, split points, positive radius and
  camera height, shared by the KITTI reader (:mod:`bev2pr.data.kitti`) and the synthetic KITTI layout.
"""
from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from bev2pr.errors import Bev2prError

CONDITIONS = ("day", "night", "day_rain", "night_rain")
#: How the paper writes each condition (Table 2).
CONDITION_TITLES = {"day": "Day", "night": "Night", "day_rain": "Day&Rain", "night_rain": "Night&Rain"}
DIFFICULTIES = ("easy", "semi_hard", "hard")
SPLITS = ("train", "test", "bev_only")
#: The share of the training scenes both stages validate on (``data.val_fraction``), carved from train.
DEFAULT_VAL_FRACTION = 0.15
#: The format of a ``bev2pr synth`` town, in its output marker (``"format"``; none before format 2). Bumped when
#: the town's files change; the dataset readers refuse a town of another format. 2: the map records use
#: nuScenes' map token and file name of the location, ``maps/basemap/<location>.png`` exists, and lanes have edge
#: lines across their start and end and arcline paths, in their direction of travel.
SYNTH_FORMAT = 2
#: The 13 tables of a nuScenes version folder, all of which nuscenes-devkit needs.
NUSCENES_TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
                   "log", "scene", "sample", "sample_data", "sample_annotation", "map")

#: The KITTI Odometry sequences of the paper's Table 6.
TABLE6_SEQUENCES = ("00", "02", "05", "06")
#: BEVPlace's split points: a sequence's frames before them are the database, the rest the queries.
BEVPLACE_SPLIT_POINTS = {"00": 3000, "02": 3400, "05": 1000, "06": 600}
#: Frames of those sequences in the KITTI Odometry download (image_2 PNGs, lines of poses/XX.txt).
KITTI_SEQUENCE_FRAMES = {"00": 4541, "02": 4661, "05": 2761, "06": 1101}
#: A KITTI positive: a database frame closer than this in the ground plane, m (BEVPlace's rule, no heading).
KITTI_POSITIVE_RADIUS_M = 5.0
#: Height of KITTI's cameras above the road, m (the KITTI setup).
KITTI_CAMERA_HEIGHT_M = 1.65

# The words that set a scene's condition (case-insensitive, whole words). nuScenes names night and rain
# in the description and leaves day and dry unsaid, so a description without any of them reads as Day.
_NIGHT = re.compile(r"\b(?:night|night-?time)\b")
_DAY = re.compile(r"\b(?:day|daytime|daylight)\b")
_RAIN = re.compile(r"\brain(?:y|ing|fall)?\b")
_NO_RAIN = re.compile(r"\b(?:no|not|without)\s+rain(?:y|ing|fall)?\b")


def condition_from_description(description: str) -> str:
    """``day`` / ``night`` / ``day_rain`` / ``night_rain`` from a scene description.

    *Night* (or *nighttime*) makes it night, *rain* (*rainy*, *raining*, *rainfall*) makes it rain
    unless negated (*no rain*, *not raining*, *without rain*), all case-insensitive whole words;
    anything else is day and dry, as nuScenes leaves them unsaid.
    """
    d = description.lower()
    rain = _RAIN.search(_NO_RAIN.sub(" ", d)) is not None
    return ("night" if _NIGHT.search(d) else "day") + ("_rain" if rain else "")


def names_condition(description: str) -> bool:
    """Whether the description holds any condition word (night, day, rain and their variants)."""
    d = description.lower()
    return bool(_NIGHT.search(d) or _DAY.search(d) or _RAIN.search(d))


def pair_difficulty(query_condition: str, positive_condition: str) -> str:
    """Table 1: same light and weather → easy; same light, other weather → semi_hard; other light → hard."""
    for c in (query_condition, positive_condition):
        if c not in CONDITIONS:
            raise Bev2prError(f"unknown condition {c!r}; valid: {', '.join(CONDITIONS)}")
    q_night, p_night = query_condition.startswith("night"), positive_condition.startswith("night")
    if q_night != p_night:
        return "hard"
    return "easy" if query_condition.endswith("rain") == positive_condition.endswith("rain") else "semi_hard"


def query_difficulty(query_condition: str, positive_conditions: Sequence[str]) -> str:
    """Easy > Semi-Hard > Hard precedence over a query's positives; ``none`` without positives."""
    kinds = {pair_difficulty(query_condition, c) for c in positive_conditions}
    for d in DIFFICULTIES:
        if d in kinds:
            return d
    return "none"


def is_night(conditions) -> np.ndarray:
    """Elementwise whether conditions (any array-like of :data:`CONDITIONS`) are at night: Table 1's light."""
    return np.char.startswith(np.asarray(conditions).astype(str), "night")


def difficulties_from_pairs(n: int, cond: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``(n,)`` query difficulty of every sample from its positive pairs (either order; Table 1 + precedence)."""
    out = np.full(n, "none", dtype="<U9")
    if len(pairs) == 0:
        return out
    night = is_night(cond)
    rain = np.char.endswith(cond.astype(str), "rain")
    q = np.concatenate([pairs[:, 0], pairs[:, 1]])
    p = np.concatenate([pairs[:, 1], pairs[:, 0]])
    code = np.where(night[q] != night[p], 2, np.where(rain[q] == rain[p], 0, 1))
    best = np.full(n, 3)
    np.minimum.at(best, q, code)
    has = best < 3
    out[has] = np.array(DIFFICULTIES)[best[has]]
    return out


# --- the same place ---------------------------------------------------------------------------------------

def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Absolute angle (radians, in [0, π]) between headings ``a`` and ``b``."""
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def positive_pairs(xy: np.ndarray, heading: np.ndarray, scene: np.ndarray, location: np.ndarray,
                   dist_m: float = 10.0, angle_deg: float = 30.0) -> np.ndarray:
    """All unordered positive pairs ``(P, 2)`` with ``i < j``, found with a k-d tree (not O(n²)).

    Args:
        xy: ``(N, 2)`` image positions (global). heading: ``(N,)`` view directions ψ (radians).
        scene, location: ``(N,)`` labels; pairs need different scenes and the same location.
    """
    xy = np.asarray(xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    scene, location = np.asarray(scene), np.asarray(location)
    if len(xy) < 2:
        return np.zeros((0, 2), np.int64)
    from scipy.spatial import cKDTree  # here, not at import: `bev2pr --help` reads IndexConfig

    pairs = cKDTree(xy).query_pairs(r=dist_m, output_type="ndarray").astype(np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    keep = (np.linalg.norm(xy[i] - xy[j], axis=1) < dist_m)
    keep &= angle_between(heading[i], heading[j]) < np.deg2rad(angle_deg)
    keep &= (scene[i] != scene[j]) & (location[i] == location[j])
    pairs = np.sort(pairs[keep], axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def same_place(xy_a: Sequence[float], xy_b: Sequence[float], heading_a: float | None = None,
               heading_b: float | None = None, dist_m: float = 10.0, angle_deg: float = 30.0) -> bool:
    """The rule of :func:`positive_pairs` for one pair: image positions ``(2,)`` (metres) closer than ``dist_m``
    and, where both headings (radians) are known and finite, views within ``angle_deg``. Scene and location are
    the caller's to compare."""
    close = float(np.hypot(*(np.asarray(xy_a, np.float64) - np.asarray(xy_b, np.float64)))) < dist_m
    if heading_a is None or heading_b is None or not (np.isfinite(heading_a) and np.isfinite(heading_b)):
        return close
    return close and bool(float(angle_between(heading_a, heading_b)) < np.deg2rad(angle_deg))
