"""Writing the town as a genuine nuScenes dataroot: the 13 tables, the map PNG and the map expansion."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
from pyquaternion import Quaternion

from bev2pr.synth.config import LOCATIONS  # noqa: F401 - re-exported
from bev2pr.synth.world import Town, drivable_union
from bev2pr.utils.io import write_text_atomic

# nuScenes CAM_FRONT (1600x900) intrinsics and mount, from the public v1.0 calibration.
NUSCENES_CAM_FRONT_K = np.array([[1266.417203046554, 0.0, 816.2670197447984],
                                 [0.0, 1266.417203046554, 491.50706579294757],
                                 [0.0, 0.0, 1.0]])
NUSCENES_CAM_SIZE = (1600, 900)
CAM_MOUNT = np.array([1.70, 0.016, 1.51])  # ego frame: ahead, left, up (m)

# Camera axes (OpenCV: x right, y down, z forward) expressed in the ego frame (x forward, y left, z up).
EGO_FROM_CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class TokenFactory:
    """Deterministic 32-hex tokens: md5 of the world seed and a key."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def __call__(self, *key) -> str:
        return hashlib.md5(f"{self.seed}|{'|'.join(map(str, key))}".encode()).hexdigest()


def scaled_intrinsics(width: int, height: int) -> np.ndarray:
    """nuScenes CAM_FRONT intrinsics scaled to an image of ``width × height``."""
    k = NUSCENES_CAM_FRONT_K.copy()
    k[0] *= width / NUSCENES_CAM_SIZE[0]
    k[1] *= height / NUSCENES_CAM_SIZE[1]
    return k


def camera_mount_rotation(pitch_down_deg: float, yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Rotation ego ← camera for a front camera pitched down by ``pitch_down_deg``."""
    p, y, r = np.deg2rad([pitch_down_deg, yaw_deg, roll_deg])
    # Pitch about the camera x axis (down = optical axis towards +y_cam), roll about z_cam, yaw about ego z.
    rx = np.array([[1, 0, 0], [0, np.cos(p), np.sin(p)], [0, -np.sin(p), np.cos(p)]])
    rz_cam = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    rz_ego = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz_ego @ EGO_FROM_CAM_BASE @ rx @ rz_cam


def quat(R: np.ndarray) -> list[float]:
    """nuScenes quaternion ``[w, x, y, z]`` of the rotation matrix ``R``, with ``w ≥ 0``."""
    q = Quaternion(matrix=R, rtol=1e-6, atol=1e-6)
    if q.w < 0:
        q = -q
    return [float(v) for v in q.elements]


def yaw_rotation(heading: np.ndarray) -> np.ndarray:
    """Rotation global ← ego, about z, of a car facing ``heading`` ``(2,)`` (global xy direction, any length)."""
    c, s = heading / np.linalg.norm(heading)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def write_json(path: Path, obj) -> None:
    """Write ``obj`` to ``path`` as JSON (indent 1), atomically."""
    write_text_atomic(path, json.dumps(obj, indent=1))


def _round(pts: np.ndarray) -> list[tuple[float, float]]:
    return [(round(float(x), 4), round(float(y), 4)) for x, y in pts]


def map_expansion(town: Town, tok: TokenFactory) -> dict:
    """The map expansion JSON (version 1.3) of the town."""
    nodes: list[dict] = []
    lines: list[dict] = []
    polygons: list[dict] = []

    def add_nodes(key: str, pts: np.ndarray) -> list[str]:
        out = []
        for k, (x, y) in enumerate(_round(pts)):
            t = tok("node", key, k)
            nodes.append({"token": t, "x": x, "y": y})
            out.append(t)
        return out

    def add_polygon(key: str, ext: np.ndarray, holes: list[np.ndarray] = ()) -> str:
        t = tok("polygon", key)
        polygons.append({
            "token": t,
            "exterior_node_tokens": add_nodes(f"{key}/ext", ext),
            "holes": [{"node_tokens": add_nodes(f"{key}/hole{h}", hole)} for h, hole in enumerate(holes)],
        })
        return t

    def add_line(key: str, pts: np.ndarray) -> str:
        t = tok("line", key)
        lines.append({"token": t, "node_tokens": add_nodes(f"{key}/line", pts)})
        return t

    layers: dict[str, list[dict]] = {name: [] for name in (
        "drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
        "carpark_area", "road_divider", "lane_divider", "traffic_light", "lane_connector")}
    da_token = tok("drivable_area", 0)
    roads = town.layer("road_segment")
    union = drivable_union(town)
    parts = list(union.geoms) if union.geom_type == "MultiPolygon" else [union]
    da_polys = []
    for k, part in enumerate(parts):
        ext = np.asarray(part.exterior.coords)[:-1]
        holes = [np.asarray(h.coords)[:-1] for h in part.interiors]
        da_polys.append(add_polygon(f"drivable/{k}", ext, holes))
    layers["drivable_area"].append({"token": da_token, "polygon_tokens": da_polys})
    seg_token = {}
    for e in roads:
        t = tok("road_segment", e.key)
        seg_token[e.key] = t
        layers["road_segment"].append({"token": t, "polygon_token": add_polygon(e.key, e.geom),
                                       "is_intersection": bool(e.attrs["is_intersection"]),
                                       "drivable_area_token": da_token})
    for e in town.layer("lane"):
        g = e.geom
        layers["lane"].append({
            "token": tok("lane", e.key), "polygon_token": add_polygon(e.key, g), "lane_type": "CAR",
            "from_edge_line_token": add_line(f"{e.key}/from", g[[0, -1]]),
            "to_edge_line_token": add_line(f"{e.key}/to", g[[len(g) // 2 - 1, len(g) // 2]]),
            "left_lane_divider_segments": [], "right_lane_divider_segments": [],
        })
    for e in town.layer("ped_crossing"):
        layers["ped_crossing"].append({"token": tok("ped_crossing", e.key), "polygon_token": add_polygon(e.key, e.geom),
                                       "road_segment_token": seg_token[e.attrs["road_segment"]]})
    for e in town.layer("walkway"):
        layers["walkway"].append({"token": tok("walkway", e.key), "polygon_token": add_polygon(e.key, e.geom, e.holes)})
    for e in town.layer("road_divider"):
        edge = e.key.rsplit(":", 1)[0]
        layers["road_divider"].append({"token": tok("road_divider", e.key), "line_token": add_line(e.key, e.geom),
                                       "road_segment_token": seg_token[edge]})
    for e in town.layer("lane_divider"):
        lt = add_line(e.key, e.geom)
        node_tokens = lines[-1]["node_tokens"]
        layers["lane_divider"].append({
            "token": tok("lane_divider", e.key), "line_token": lt,
            "lane_divider_segments": [{"node_token": n, "segment_type": "SINGLE_DASHED_WHITE"} for n in node_tokens],
        })
    return {
        "version": "1.3",
        "canvas_edge": [float(town.extent[0]), float(town.extent[1])],
        "polygon": polygons, "line": lines, "node": nodes,
        **layers,
        "arcline_path_3": {}, "connectivity": {},
    }


def map_png(town: Town) -> np.ndarray:
    """The semantic prior raster of nuScenes' ``map`` table: drivable area, 10 px/m, row 0 = max y."""
    res = 0.1
    w, h = int(np.ceil(town.extent[0] / res)), int(np.ceil(town.extent[1] / res))
    img = np.zeros((h, w), np.uint8)
    polys = [np.round((e.geom / res - 0.5) * 16).astype(np.int32) for e in town.layer("road_segment")]
    cv2.fillPoly(img, polys, 255, shift=4)
    return img[::-1].copy()
