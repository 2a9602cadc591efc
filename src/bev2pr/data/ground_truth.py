"""BEV ground truth: a 3-class raster per sample from NuScenesMap geometry, in the DESIGN.md layout.

Part of ``data/``: it reads the dataset's maps through the devkit; models never import it.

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

from bev2pr.data.errors import DatasetError
from bev2pr.geometry import BEVGrid, camera_heading
from bev2pr.utils.io import file_sha256, write_image_atomic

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
        """Geometries of ``layer`` whose bounding boxes meet ``patch`` (global frame; R-tree candidates, not exact)."""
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
    """How the BEV ground truth is drawn; the map is centred on the image position (the index's ``ahead_m``).

    Args:
        line_width_m: width of the line classes (lane divider, lane boundary), m.
        size_m: side of the square BEV map, m (50 m: 25 m either side of the image position).
        resolution: cell size, m (0.25 m: a 200 × 200 map).
    """

    line_width_m: float = 0.5
    size_m: float = 50.0
    resolution: float = 0.25

    def __post_init__(self) -> None:
        for name in ("line_width_m", "size_m", "resolution"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise DatasetError(f"RasterConfig.{name} must be a finite number > 0, got {v!r}")

    def grid(self, ahead_m: float = 25.0) -> BEVGrid:
        """The BEV grid of a map centred ``ahead_m`` ahead of the camera."""
        return BEVGrid.ahead(ahead_m, self.size_m, self.resolution)


def raster_key(grid: BEVGrid, line_width_m: float) -> str:
    """Short hash of everything that changes the drawing: grid, line width, :data:`RASTER_VERSION`."""
    text = f"{grid.x_min},{grid.x_max},{grid.y_half},{grid.resolution},{line_width_m},v{RASTER_VERSION}"
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def rasterize_bev(geometry: MapGeometry, rotation: np.ndarray, translation: np.ndarray, grid: BEVGrid = BEVGrid(),
                  line_width_m: float = 0.5) -> np.ndarray:
    """``(3, H, W)`` uint8 {0, 1} ground truth for a camera pose (camera → global ``rotation``, ``translation``),
    in the BEV frame of ``grid``; classes in :data:`bev2pr.geometry.CLASSES` order."""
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
            # Cell (r, c) is the ss × ss block of pixels from (r·ss, c·ss): the grid's cell [lo, hi) of
            # BEVGrid.cell_index (drawn by area, so which side owns an edge makes no difference here).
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
        return _polygons(lines.buffer(line_width_m / 2, cap_style="flat").intersection(local_patch))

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


def load_map_geometry(dataroot: Path, location: str) -> MapGeometry:
    """The :class:`MapGeometry` of ``maps/expansion/<location>.json`` through ``NuScenesMap``.

    Raises one :class:`DatasetError` naming the file and what is wrong: missing, not JSON, a version
    below 1.3, a layer missing, a reference to a node, line or polygon the file lacks.
    """
    from nuscenes.map_expansion.map_api import NuScenesMap

    path = map_expansion_path(dataroot, location)
    _check_map_file(path)
    try:
        return MapGeometry(NuScenesMap(str(dataroot), location))
    except Exception as err:  # noqa: BLE001 - the devkit raises anything from KeyError to bare Exception
        problem = _map_problem(path)
        if problem:
            raise DatasetError(f"{path} {problem}") from None
        raise DatasetError(f"nuscenes-devkit could not load the map {path}: {type(err).__name__}: {err}") from err


def _check_map_file(path: Path) -> None:
    if path.is_dir():
        raise DatasetError(f"map expansion {path} is a folder; nuScenes keeps the map of a location in the file "
                           f"<dataroot>/maps/expansion/<location>.json (map expansion v1.3)")
    if not path.is_file():
        raise DatasetError(f"map expansion {path} is missing; nuScenes keeps it at "
                           f"<dataroot>/maps/expansion/<location>.json (map expansion v1.3)")


def _map_problem(path: Path) -> str | None:
    """What is wrong with a map expansion file, read directly: the structure nuscenes-devkit and bev2pr need."""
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
            if not isinstance(rec, dict) or key not in rec:
                who = rec.get("token") if isinstance(rec, dict) else repr(rec)[:40]
                return f"holds a {layer} record {who} without the field '{key}'"
            tokens = rec[key] if isinstance(rec[key], list) else [rec[key]]
            for tok in tokens:
                if tok not in have[target]:
                    return (f"holds a {layer} record {rec.get('token')} whose field '{key}' names {target} "
                            f"{tok!r}, which the file lacks")
    except (KeyError, TypeError) as err:
        return f"has a malformed node, line or polygon record ({type(err).__name__}: {err})"
    return None


def map_expansion_path(dataroot: Path, location: str) -> Path:
    """``<dataroot>/maps/expansion/<location>.json``, the map expansion file of a location."""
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
        grid: the BEV grid (see :meth:`RasterConfig.grid`).
        line_width_m: width of the line classes, m.
    """

    def __init__(self, dataroot: str | os.PathLike, cache_dir: str | os.PathLike | None = None,
                 grid: BEVGrid = BEVGrid(), line_width_m: float = 0.5) -> None:
        self.dataroot = Path(dataroot)
        self.grid, self.line_width_m = grid, float(line_width_m)
        key = raster_key(grid, self.line_width_m)
        self.cache_dir = Path(cache_dir) / f"bev_gt_{key}" if cache_dir is not None else None
        self._maps: dict[str, MapGeometry] = {}
        self._map_keys: dict[str, str] = {}

    def map_key(self, location: str) -> str:
        """``<location>-<sha256[:12]>`` of the location's map expansion file (checked to exist)."""
        if location not in self._map_keys:
            path = map_expansion_path(self.dataroot, location)
            _check_map_file(path)
            self._map_keys[location] = f"{location}-{file_sha256(path)[:12]}"
        return self._map_keys[location]

    def prepare(self, locations) -> None:
        """Check and hash the map files of ``locations`` now, in this process (before DataLoader workers
        copy this object): a missing or broken map fails here with one :class:`DatasetError`."""
        for loc in sorted(set(locations)):
            self.map_key(loc)
            problem = _map_problem(map_expansion_path(self.dataroot, loc))
            if problem:
                raise DatasetError(f"{map_expansion_path(self.dataroot, loc)} {problem}")

    def geometry(self, location: str) -> MapGeometry:
        """The map geometry of ``location``; from then on its cache entries are filed under the hash of
        the very bytes it was built from, so an edit after :meth:`prepare` never files a raster of the
        edited map under the hash of the old one."""
        if location not in self._maps:
            path = map_expansion_path(self.dataroot, location)
            before = file_sha256(path) if path.is_file() else None
            geometry = load_map_geometry(self.dataroot, location)
            after = file_sha256(path)
            if before != after:
                raise DatasetError(f"{path} changed while bev2pr was reading it; run again once it is complete")
            self._maps[location] = geometry
            self._map_keys[location] = f"{location}-{after[:12]}"
        return self._maps[location]

    def cache_path(self, token: str, location: str) -> Path | None:
        """Where the raster of sample ``token`` is cached (``None`` without a cache); a missing map file raises
        :class:`DatasetError`."""
        if self.cache_dir is None:
            return None
        return self.cache_dir / self.map_key(location) / f"{token}.png"

    def __call__(self, token: str, location: str, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """``(3, H, W)`` uint8 raster of one sample (from the cache when present)."""
        path = self.cache_path(token, location)
        if path is not None and path.is_file():
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is not None and img.shape[:2] == self.grid.shape:
                return (img[..., ::-1].transpose(2, 0, 1) > 127).astype(np.uint8)
        bev = rasterize_bev(self.geometry(location), rotation, translation, self.grid, self.line_width_m)
        path = self.cache_path(token, location)  # under the hash of the map the raster was drawn from
        if path is not None:
            write_image_atomic(path, (bev.transpose(1, 2, 0)[..., ::-1] * 255).astype(np.uint8))
        return bev
