"""Writing the town as a genuine nuScenes dataroot: the 13 tables, the map rasters and the map expansion."""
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
#: nuScenes' own ``map`` token of each location: its semantic prior is ``maps/<token>.png``, the name
#: nuscenes-devkit's ``BitMap(dataroot, location, 'semantic_prior')`` opens.
NUSCENES_MAP_TOKENS = {
    "singapore-onenorth": "53992ee3023e5494b90c316c183be829",
    "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
    "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
    "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3",
}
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
    arclines: dict[str, list[dict]] = {}
    for e in town.layer("lane"):
        token = tok("lane", e.key)
        polygon_token = add_polygon(e.key, e.geom)
        ext = polygons[-1]["exterior_node_tokens"]
        # The edge lines are the polygon's own nodes across its start and its end: the devkit's get_next_roads
        # looks for a lane's to-edge nodes among the exterior nodes of the records that follow it.
        edge_lines = {}
        for end in ("from", "to"):
            edge_lines[end] = tok("line", f"{e.key}/{end}")
            lines.append({"token": edge_lines[end], "node_tokens": [ext[k] for k in e.attrs[f"{end}_edge"]]})
        layers["lane"].append({
            "token": token, "polygon_token": polygon_token, "lane_type": "CAR",
            "from_edge_line_token": edge_lines["from"], "to_edge_line_token": edge_lines["to"],
            "left_lane_divider_segments": [], "right_lane_divider_segments": [],
        })
        arclines[token] = arcline_paths(e.attrs["centre"])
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
        "arcline_path_3": arclines, "connectivity": {},
    }


ARCLINE_PIECE = 5.0  # m of a lane's centre line per arcline path


def arcline_paths(centre: np.ndarray) -> list[dict]:
    """A centre line ``(N, 2)`` (start to end, points ~0.5 m apart) as nuScenes arcline paths, ~5 m each.

    Each path is one circular arc (shape ``LSL`` or ``RSR``, all of its length in the first segment) from a point of
    the line, tangent to it there, to the path's last point: nuscenes-devkit's ``discretize_lane`` and
    ``pose_at_length`` retrace the line to a few millimetres on the town's gentle curves.
    """
    centre = np.asarray(centre, dtype=np.float64)
    step = np.gradient(centre, axis=0)
    yaw = np.arctan2(step[:, 1], step[:, 0])
    length = float(np.linalg.norm(np.diff(centre, axis=0), axis=1).sum())
    n = max(1, int(round(length / ARCLINE_PIECE)))
    cuts = np.unique(np.round(np.linspace(0, len(centre) - 1, n + 1)).astype(int))
    paths = []
    for i, j in zip(cuts[:-1], cuts[1:]):
        chord = centre[j] - centre[i]
        dist = float(np.linalg.norm(chord))
        half_turn = float(np.angle(np.exp(1j * (np.arctan2(chord[1], chord[0]) - yaw[i]))))  # chord vs tangent
        if abs(half_turn) < 1e-9:
            shape, radius, arc = "LSR", 999.999, [0.0, dist, 0.0]  # straight (nuScenes' radius of a straight path)
        else:
            radius = dist / (2 * abs(np.sin(half_turn)))
            shape, arc = ("LSL" if half_turn > 0 else "RSR"), [2 * abs(half_turn) * radius, 0.0, 0.0]
        end_yaw = float(np.angle(np.exp(1j * (yaw[i] + 2 * half_turn))))
        paths.append({"start_pose": [float(centre[i, 0]), float(centre[i, 1]), float(yaw[i])],
                      "end_pose": [float(centre[j, 0]), float(centre[j, 1]), end_yaw],
                      "shape": shape, "radius": float(radius), "segment_length": [float(v) for v in arc]})
    return paths


def map_png(town: Town) -> np.ndarray:
    """The semantic prior raster of nuScenes' ``map`` table: drivable area, 10 px/m, row 0 = max y."""
    res = 0.1
    w, h = int(np.ceil(town.extent[0] / res)), int(np.ceil(town.extent[1] / res))
    img = np.zeros((h, w), np.uint8)
    polys = [np.round((e.geom / res - 0.5) * 16).astype(np.int32) for e in town.layer("road_segment")]
    cv2.fillPoly(img, polys, 255, shift=4)
    return img[::-1].copy()


def basemap_png(ground_10px_per_m: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The basemap raster (``maps/basemap/<location>.png``): the ground's brightness at 10 px/m, row 0 = max y.

    nuScenes' basemap is a lidar intensity map, where paint is bright on dark asphalt; the town's stand-in is the
    luminance of its ground texture (``ground_10px_per_m``: RGB, row 0 = min y), cut or padded to ``shape``, the
    semantic prior's (height, width).
    """
    gray = cv2.cvtColor(np.ascontiguousarray(ground_10px_per_m[: shape[0], : shape[1]]), cv2.COLOR_RGB2GRAY)
    out = np.zeros(shape, np.uint8)
    out[: gray.shape[0], : gray.shape[1]] = gray
    return out[::-1].copy()
