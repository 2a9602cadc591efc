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
import json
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


#: Bumped whenever :func:`rasterize_bev` draws differently: cached rasters of another version are not reused.
RASTER_VERSION = 2


@dataclass(frozen=True)
class RasterConfig:
    """How ground truth is drawn: the BEV grid and the width of line classes (m)."""

    grid: BEVGrid = BEVGrid()
    line_width_m: float = 0.5

    def __post_init__(self) -> None:
        g = self.grid
        for name, v in (("line_width_m", self.line_width_m), ("grid.resolution", g.resolution),
                        ("grid.y_half", g.y_half)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (np.isfinite(g.x_min) and np.isfinite(g.x_max) and g.x_max > g.x_min):
            raise ValueError(f"grid.x_max must be finite and > grid.x_min, got x_min={g.x_min!r}, x_max={g.x_max!r}")

    def key(self) -> str:
        """Short hash of everything that changes the drawing: grid, line width, rasteriser version."""
        g = self.grid
        text = f"{g.x_min},{g.x_max},{g.y_half},{g.resolution},{self.line_width_m},v{RASTER_VERSION}"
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


MAP_LAYERS = ("polygon", "line", "node", "canvas_edge", "lane_divider", "road_divider", "ped_crossing",
              "road_segment", "lane")


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def load_map_geometry(dataroot: Path, location: str) -> MapGeometry:
    """The :class:`MapGeometry` of ``maps/expansion/<location>.json`` through ``NuScenesMap``.

    Raises one :class:`DatasetError` naming the file and what is wrong: missing, not JSON, a version
    below 1.3, a layer missing, a reference to a node, line or polygon the file lacks.
    """
    from nuscenes.map_expansion.map_api import NuScenesMap

    from bev2pr.data.errors import DatasetError

    path = map_expansion_path(dataroot, location)
    if not path.is_file():
        raise DatasetError(f"map expansion {path} is missing; nuScenes keeps it at "
                           f"<dataroot>/maps/expansion/<location>.json (map expansion v1.3)")
    try:
        return MapGeometry(NuScenesMap(str(dataroot), location))
    except Exception as err:  # noqa: BLE001 - the devkit raises anything from KeyError to bare Exception
        problem = _map_problem(path)
        if problem:
            raise DatasetError(f"{path} {problem}") from None
        raise DatasetError(f"nuscenes-devkit could not load the map {path}: {type(err).__name__}: {err}") from err


def _map_problem(path: Path) -> str | None:
    """What is wrong with a map expansion file, read directly (only called after the devkit failed)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as err:
        return f"is not valid JSON ({err}); was it cut short by an interrupted download? Download it again"
    if not isinstance(data, dict):
        return f"must hold a JSON object of map layers, found {type(data).__name__}"
    version = data.get("version")
    if not isinstance(version, str) or version < "1.3":
        return f"has map version {version!r}; nuscenes-devkit needs the map expansion v1.3 (\"version\": \"1.3\")"
    missing = [k for k in MAP_LAYERS if k not in data]
    if missing:
        return f"lacks the layer(s) {', '.join(missing)}; a v1.3 map expansion has them all"
    dangling = _dangling_map_token(data)
    if dangling:
        return f"{dangling}; the map expansion is incomplete or of mixed versions, download it again"
    return None


def _dangling_map_token(data: dict) -> str | None:
    """The first reference of the map expansion to a node, line or polygon that it lacks, described."""
    try:
        have = {k: {r["token"] for r in data[k]} for k in ("node", "line", "polygon")}
        refs = [("polygon", r, "exterior_node_tokens", "node") for r in data["polygon"]]
        refs += [("line", r, "node_tokens", "node") for r in data["line"]]
        for layer in ("lane_divider", "road_divider"):
            refs += [(layer, r, "line_token", "line") for r in data[layer]]
        for layer in ("ped_crossing", "road_segment", "lane"):
            refs += [(layer, r, "polygon_token", "polygon") for r in data[layer]]
        for layer, rec, key, target in refs:
            tokens = rec[key] if isinstance(rec[key], list) else [rec[key]]
            for tok in tokens:
                if tok not in have[target]:
                    return (f"holds a {layer} record {rec.get('token')} whose field '{key}' names {target} "
                            f"{tok!r}, which the file lacks")
    except (KeyError, TypeError) as err:
        return f"a record lacks the field {err}" if isinstance(err, KeyError) else f"a malformed record ({err})"
    return None


def map_expansion_path(dataroot: Path, location: str) -> Path:
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


class BEVGroundTruth:
    """Ground truth rasters of a dataroot's samples, cached per sample as PNG (atomic writes).

    The cache of a sample lives at ``cache_dir/bev_gt_<raster key>/<location>-<map hash>/<token>.png``:
    the raster key covers the grid, the line width and :data:`RASTER_VERSION`; the map hash is the
    sha256 of ``maps/expansion/<location>.json``; ``cache_dir`` itself is per tables hash (poses), see
    ``FrontCameraSamples.cache_root``. A change to any of them is a cache miss, never a stale raster.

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
        self._map_keys: dict[str, str] = {}

    def map_key(self, location: str) -> str:
        """``<location>-<sha256[:12]>`` of the location's map expansion file (checked to exist)."""
        if location not in self._map_keys:
            from bev2pr.data.errors import DatasetError

            path = map_expansion_path(self.dataroot, location)
            if not path.is_file():
                raise DatasetError(f"map expansion {path} is missing; nuScenes keeps it at "
                                   f"<dataroot>/maps/expansion/<location>.json (map expansion v1.3)")
            self._map_keys[location] = f"{location}-{file_sha256(path)[:12]}"
        return self._map_keys[location]

    def prepare(self, locations) -> None:
        """Check and hash the map files of ``locations`` now (before worker processes copy this object)."""
        for loc in sorted(set(locations)):
            self.map_key(loc)

    def geometry(self, location: str) -> MapGeometry:
        if location not in self._maps:
            self._maps[location] = load_map_geometry(self.dataroot, location)
        return self._maps[location]

    def cache_path(self, token: str, location: str) -> Path | None:
        if self.cache_dir is None:
            return None
        return self.cache_dir / self.map_key(location) / f"{token}.png"

    def __call__(self, token: str, location: str, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """``(3, H, W)`` uint8 raster of one sample (from the cache when present)."""
        path = self.cache_path(token, location)
        if path is not None and path.is_file():
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is not None and img.shape[:2] == self.config.grid.shape:
                return (img[..., ::-1].transpose(2, 0, 1) > 127).astype(np.uint8)
        bev = rasterize_bev(self.geometry(location), rotation, translation, self.config)
        if path is not None:
            write_image_atomic(path, (bev.transpose(1, 2, 0)[..., ::-1] * 255).astype(np.uint8))
        return bev
