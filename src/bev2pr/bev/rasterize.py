"""BEV ground truth: a 3-class raster per sample from NuScenesMap geometry, in the DESIGN.md layout.

Classes (channel order): 0 lane divider (``lane_divider`` + ``road_divider``), 1 pedestrian crossing
(``ped_crossing``), 2 lane boundary (contours of ``road_segment`` ∪ ``lane``).

How they are drawn, and why: dividers and boundaries are *lines* (HDMapNet-style), drawn as bands
``line_width_m`` wide (default 0.5 m = 2 cells): they are thin in the world, and a band of two cells
keeps a one-cell localisation error from erasing the target. Crossings are *filled polygons*: they
are areas of 3–4 m, and a fill is a larger, unambiguous target that agrees with the devkit's own
``get_map_mask`` for the layer. Every class is rasterised with 4×4 supersampling: a cell is on when
at least half of it is covered.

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
from shapely.geometry import Polygon, box
from shapely.ops import unary_union
from shapely.strtree import STRtree

from bev2pr.data.geometry import BEVGrid, camera_heading
from bev2pr.utils.io import write_image_atomic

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
        text = f"{g.x_min},{g.x_max},{g.y_half},{g.resolution},{self.line_width_m},v2"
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
    deg = np.rad2deg(psi)
    ss = 4  # supersampling: a cell is on when at least half of it is covered

    def fill(polys: list[Polygon]) -> np.ndarray:
        canvas = np.zeros((H * ss, W * ss), np.uint8)

        def px(local_xy: np.ndarray) -> np.ndarray:
            # local x (forward from the patch centre) → row, local y (left) → column; pixel centres at integers.
            col = (grid.y_half - local_xy[:, 1]) / grid.resolution * ss - 0.5
            row = (half_x - local_xy[:, 0]) / grid.resolution * ss - 0.5
            return np.round(np.stack([col, row], axis=1) * 8).astype(np.int32)

        for poly in polys:
            cv2.fillPoly(canvas, [px(np.asarray(poly.exterior.coords))], 1, shift=3)
            for hole in poly.interiors:
                cv2.fillPoly(canvas, [px(np.asarray(hole.coords))], 0, shift=3)
        return (canvas.reshape(H, ss, W, ss).mean(axis=(1, 3)) >= 0.5).astype(np.uint8)

    def bands(lines) -> list[Polygon]:
        """Lines as bands of ``line_width_m`` (flat ends), clipped to the raster."""
        if lines.is_empty:
            return []
        return _polygons(lines.buffer(config.line_width_m / 2, cap_style="flat").intersection(local_patch))

    clip = local_patch.buffer(margin, join_style="mitre")
    dividers = [_to_local(g, cx, cy, deg).intersection(clip) for layer in LINE_LAYERS[0]
                for g in geometry.query(layer, big)]
    out[0] = fill(bands(unary_union(dividers))) if dividers else 0
    crossings = [_to_local(g, cx, cy, deg).intersection(local_patch) for g in geometry.query("ped_crossing", big)]
    out[1] = fill([p for g in crossings for p in _polygons(g)])
    road = [_to_local(g, cx, cy, deg).intersection(clip) for layer in POLYGON_LAYERS[2]
            for g in geometry.query(layer, big)]
    if road:
        # The union's cut edges lie on the enlarged patch, outside the raster, so they never draw.
        out[2] = fill(bands(unary_union(road).boundary))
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
            write_image_atomic(path, (bev.transpose(1, 2, 0)[..., ::-1] * 255).astype(np.uint8))
        return bev
