"""BEV ground truth: a 3-class raster per sample from NuScenesMap geometry, in the DESIGN.md layout.

Classes (channel order): 0 lane divider (``lane_divider`` + ``road_divider``), 1 pedestrian crossing
(``ped_crossing``), 2 lane boundary (contours of ``road_segment`` ∪ ``lane``).

How they are drawn, and why: dividers and boundaries are *lines* (HDMapNet-style) of
``line_width_m`` (default 0.5 m = 2 cells): they are thin in the world, and a band of two cells keeps
a one-cell localisation error from erasing the target. Crossings are *filled polygons*: they are
areas of 3–4 m, and a fill is a larger, unambiguous target that agrees with the devkit's own
``get_map_mask`` for the layer.

The patch is centred on the image position (25 m ahead of the camera's ground point) and rotated
with the camera heading ψ, so the raster is the BEV frame: row 0 = farthest (x = 50 m), column 0 =
leftmost (y = +25 m).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from shapely import affinity
from shapely.geometry import LineString, MultiLineString, Polygon, box
from shapely.ops import unary_union
from shapely.strtree import STRtree

from bev2pr.data.geometry import BEVGrid, camera_heading

CLASSES = ("lane_divider", "ped_crossing", "lane_boundary")
LINE_LAYERS = {0: ("lane_divider", "road_divider")}
POLYGON_LAYERS = {1: ("ped_crossing",), 2: ("road_segment", "lane")}


class MapGeometry:
    """Shapely geometry of the layers bev2pr uses, for one ``NuScenesMap``, with an R-tree per layer."""

    def __init__(self, nusc_map) -> None:
        self.map = nusc_map
        self.geoms: dict[str, list] = {}
        self.trees: dict[str, STRtree] = {}
        for layer in ("lane_divider", "road_divider"):
            self.geoms[layer] = [g for g in (nusc_map.extract_line(r["line_token"]) for r in getattr(nusc_map, layer))
                                 if not g.is_empty]
        for layer in ("ped_crossing", "road_segment", "lane"):
            polys = []
            for r in getattr(nusc_map, layer):
                p = nusc_map.extract_polygon(r["polygon_token"])
                if not p.is_valid:
                    p = p.buffer(0)
                if not p.is_empty:
                    polys.append(p)
            self.geoms[layer] = polys
        for layer, geoms in self.geoms.items():
            self.trees[layer] = STRtree(geoms)

    def query(self, layer: str, patch: Polygon) -> list:
        idx = self.trees[layer].query(patch)
        return [self.geoms[layer][i] for i in idx]


def _to_local(geom, cx: float, cy: float, heading_deg: float):
    """Global → patch frame: origin at the patch centre, x along the heading."""
    g = affinity.affine_transform(geom, [1.0, 0.0, 0.0, 1.0, -cx, -cy])
    return affinity.rotate(g, -heading_deg, origin=(0.0, 0.0), use_radians=False)


def _lines(geom) -> list[np.ndarray]:
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [np.asarray(geom.coords)]
    if isinstance(geom, MultiLineString) or hasattr(geom, "geoms"):
        out = []
        for g in geom.geoms:
            out += _lines(g)
        return out
    if isinstance(geom, Polygon):
        return [np.asarray(geom.exterior.coords)] + [np.asarray(r.coords) for r in geom.interiors]
    return []


def _polygons(geom) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if hasattr(geom, "geoms"):
        out = []
        for g in geom.geoms:
            out += _polygons(g)
        return out
    return []


@dataclass(frozen=True)
class RasterConfig:
    grid: BEVGrid = BEVGrid()
    line_width_m: float = 0.5

    def key(self) -> str:
        g = self.grid
        text = f"{g.x_min},{g.x_max},{g.y_half},{g.resolution},{self.line_width_m},v1"
        return hashlib.sha1(text.encode()).hexdigest()[:10]


def rasterize_bev(geometry: MapGeometry, rotation: np.ndarray, translation: np.ndarray,
                  config: RasterConfig = RasterConfig()) -> np.ndarray:
    """``(3, H, W)`` uint8 {0, 1} ground truth for a camera pose (camera → global ``rotation``, ``translation``)."""
    grid = config.grid
    H, W = grid.shape
    psi = float(camera_heading(rotation))
    c, s = np.cos(psi), np.sin(psi)
    xc = (grid.x_min + grid.x_max) / 2
    cx, cy = translation[0] + c * xc, translation[1] + s * xc
    half_x, half_y = (grid.x_max - grid.x_min) / 2, grid.y_half
    margin = 5.0
    local_patch = box(-half_x, -half_y, half_x, half_y)
    big = affinity.rotate(box(cx - half_x - margin, cy - half_y - margin, cx + half_x + margin, cy + half_y + margin),
                          np.rad2deg(psi), origin=(cx, cy))
    out = np.zeros((3, H, W), np.uint8)
    thick = max(1, int(round(config.line_width_m / grid.resolution)))

    def px(local_xy: np.ndarray) -> np.ndarray:
        # local x (forward from the patch centre) → row, local y (left) → column; pixel centres at integers.
        col = (grid.y_half - local_xy[:, 1]) / grid.resolution - 0.5
        row = (half_x - local_xy[:, 0]) / grid.resolution - 0.5
        return np.round(np.stack([col, row], axis=1) * 8).astype(np.int32)

    def draw_lines(ch: int, lines: list[np.ndarray]) -> None:
        canvas = np.zeros((H, W), np.uint8)
        pts = [px(ln) for ln in lines if len(ln) >= 2]
        if pts:
            cv2.polylines(canvas, pts, False, 1, thickness=thick, lineType=cv2.LINE_8, shift=3)
        out[ch] |= canvas

    deg = np.rad2deg(psi)
    lines = []
    for layer in LINE_LAYERS[0]:
        for g in geometry.query(layer, big):
            lines += _lines(_to_local(g, cx, cy, deg).intersection(local_patch.buffer(margin)))
    draw_lines(0, lines)
    # Areas: a cell belongs to a crossing when at least half of it is covered (4×4 supersampling).
    ss = 4
    crossings = [_to_local(g, cx, cy, deg).intersection(local_patch) for g in geometry.query("ped_crossing", big)]
    canvas = np.zeros((H * ss, W * ss), np.uint8)

    def px_fine(local_xy: np.ndarray) -> np.ndarray:
        col = (grid.y_half - local_xy[:, 1]) / grid.resolution * ss - 0.5
        row = (half_x - local_xy[:, 0]) / grid.resolution * ss - 0.5
        return np.round(np.stack([col, row], axis=1) * 8).astype(np.int32)

    for poly in (p for g in crossings for p in _polygons(g)):
        cv2.fillPoly(canvas, [px_fine(np.asarray(poly.exterior.coords))], 1, shift=3)
        for hole in poly.interiors:
            cv2.fillPoly(canvas, [px_fine(np.asarray(hole.coords))], 0, shift=3)
    out[1] = canvas.reshape(H, ss, W, ss).mean(axis=(1, 3)) >= 0.5
    road = [_to_local(g, cx, cy, deg) for layer in POLYGON_LAYERS[2] for g in geometry.query(layer, big)]
    if road:
        # Union inside the enlarged patch: its cut edges lie outside the raster, so they never draw.
        union = unary_union([g.intersection(local_patch.buffer(margin, join_style=2)) for g in road])
        draw_lines(2, _lines(union.boundary))
    return out


class BEVGroundTruth:
    """Ground truth rasters of a dataroot's samples, cached per sample as PNG (atomic writes).

    Args:
        dataroot: the nuScenes dataroot (its ``maps/expansion`` is read through ``NuScenesMap``).
        cache_dir: where rasters are cached (``None``: no cache).
        config: grid and line width.
    """

    def __init__(self, dataroot: str | os.PathLike, cache_dir: str | os.PathLike | None = None,
                 config: RasterConfig = RasterConfig()) -> None:
        self.dataroot = Path(dataroot)
        self.config = config
        self.cache_dir = Path(cache_dir) / f"bev_gt_{config.key()}" if cache_dir is not None else None
        self._maps: dict[str, MapGeometry] = {}

    def geometry(self, location: str) -> MapGeometry:
        if location not in self._maps:
            from nuscenes.map_expansion.map_api import NuScenesMap

            path = self.dataroot / "maps" / "expansion" / f"{location}.json"
            if not path.is_file():
                raise FileNotFoundError(f"map expansion {path} is missing; nuScenes keeps it at "
                                        f"<dataroot>/maps/expansion/<location>.json (map expansion v1.3)")
            self._maps[location] = MapGeometry(NuScenesMap(str(self.dataroot), location))
        return self._maps[location]

    def __call__(self, token: str, location: str, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """``(3, H, W)`` uint8 raster of one sample (from the cache when present)."""
        if self.cache_dir is not None:
            path = self.cache_dir / f"{token}.png"
            if path.is_file():
                img = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if img is not None:
                    return (img[..., ::-1].transpose(2, 0, 1) > 127).astype(np.uint8)
        bev = rasterize_bev(self.geometry(location), rotation, translation, self.config)
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            tmp = self.cache_dir / f".{token}.{os.getpid()}.part.png"
            cv2.imwrite(str(tmp), (bev.transpose(1, 2, 0)[..., ::-1] * 255).astype(np.uint8))
            os.replace(tmp, path)
        return bev
