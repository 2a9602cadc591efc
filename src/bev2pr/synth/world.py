"""The procedural town: a warped street grid with lanes, markings, crossings, curbs and roadside structure.

Everything is laid out on a regular grid in a *plan* frame and then mapped through one smooth warp
``W(plan) = global`` (metres, the nuScenes global frame, z up), so that straight streets become
curves while intersections, widths and markings stay consistent. All geometry that leaves this
module — map layers, ground raster, 3-D objects, vehicle paths — is in the global frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient
from shapely.ops import unary_union

from bev2pr.errors import Bev2prError

LANE_WIDTH = 3.5  # m
SIDEWALK_WIDTH = 3.0  # m
CROSSING_DEPTH = 3.0  # m along the street
CROSSING_GAP = 0.6  # m between the intersection box and the crossing
DIVIDER_STOP = CROSSING_GAP + CROSSING_DEPTH + 1.0  # dividers end before the crossing
MARKING_WIDTH = 0.15  # m
DASH, GAP = 3.0, 6.0  # m, lane-divider dash pattern
MARGIN = 45.0  # m of land around the outermost streets


@dataclass(frozen=True)
class Warp:
    """``global = plan + A·sin(2π·(other axis)/L + φ)``: smooth, near-isometric (|∇| ≤ 2πA/L)."""

    ax: float
    ay: float
    lx: float
    ly: float
    phx: float
    phy: float
    origin: tuple[float, float]

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64)
        x, y = pts[..., 0], pts[..., 1]
        gx = x + self.ax * np.sin(2 * np.pi * y / self.ly + self.phx) + self.origin[0]
        gy = y + self.ay * np.sin(2 * np.pi * x / self.lx + self.phy) + self.origin[1]
        return np.stack([gx, gy], axis=-1)


def densify(poly: np.ndarray, step: float = 1.0, closed: bool = False) -> np.ndarray:
    """Insert points so that consecutive points are at most ``step`` apart (plan frame)."""
    poly = np.asarray(poly, dtype=np.float64)
    if closed:
        poly = np.vstack([poly, poly[:1]])
    out = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    res = np.vstack(out)
    return res[:-1] if closed else res


def rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Counter-clockwise rectangle corners."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


@dataclass
class Street:
    """One full row (``axis=0``: runs along x at ``y=coord``) or column (``axis=1``) of the grid."""

    axis: int
    index: int
    coord: float
    lanes_per_dir: int

    @property
    def half_width(self) -> float:
        """Half the road's width, m: ``lanes_per_dir`` lanes of ``LANE_WIDTH`` on each side of the centre line."""
        return self.lanes_per_dir * LANE_WIDTH


@dataclass
class MapElement:
    """A map record in the global frame, before it is written as nuScenes map-expansion JSON."""

    layer: str
    geom: np.ndarray  # (N, 2): polygon exterior (not repeated) or line nodes
    holes: list[np.ndarray] = field(default_factory=list)
    attrs: dict = field(default_factory=dict)
    key: str = ""  # stable identity, e.g. "edge:0:1:2"; used for tokens and cross-references


@dataclass
class Box3D:
    """A vertical prism on the ground: footprint corners CCW in the global frame, height, look."""

    footprint: np.ndarray  # (4, 2)
    height: float
    color: tuple[float, float, float]  # linear RGB albedo 0..1
    kind: str  # building | sign | kiosk
    windows: bool = False
    floor_height: float = 3.2
    window_color: tuple[float, float, float] = (0.15, 0.18, 0.22)
    lit_fraction: float = 0.0
    band_color: tuple[float, float, float] | None = None  # shop front / awning band
    seed: int = 0


@dataclass
class Pole:
    """A thin vertical element: street lamp, utility pole, sign post or tree trunk."""

    xy: np.ndarray  # (2,)
    height: float
    radius: float
    color: tuple[float, float, float]
    kind: str  # lamp | pole | sign | tree
    head_radius: float = 0.0  # crown (tree) or plate half-size (sign)
    head_color: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Town:
    """The whole world: streets, map elements, 3-D objects and loops for driving."""

    warp: Warp
    xs: np.ndarray  # plan x of the column streets
    ys: np.ndarray  # plan y of the row streets
    rows: list[Street]
    cols: list[Street]
    elements: list[MapElement]
    boxes: list[Box3D]
    poles: list[Pole]
    lamps: np.ndarray  # (M, 2) global positions of street lamps (light sources at night)
    extent: tuple[float, float]  # canvas size in metres (x, y); global coords lie in [0, extent]
    crossings_at: set[tuple[int, int]]
    seed: int

    def layer(self, name: str) -> list[MapElement]:
        """Elements of one map layer (nuScenes names; ``lot`` = block interiors, not written to the map)."""
        return [e for e in self.elements if e.layer == name]


def drivable_union(town: Town):
    """Union of all road segments (shapely, global frame): its boundary is the lane-boundary / curb line."""
    return unary_union([Polygon(e.geom).buffer(0) for e in town.layer("road_segment")])


def _block_sizes(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 100.0, size=n - 1))])


def build_town(seed: int = 0, nx: int = 4, ny: int = 3, drive_left: bool = False) -> Town:
    """Build the town for ``seed``: ``nx`` column streets × ``ny`` row streets.

    ``drive_left``: its lanes keep left (Singapore) instead of right (Boston); only their direction of travel
    changes, not the town. Deterministic: the same arguments give the same town.
    """
    if nx < 2 or ny < 2:
        raise Bev2prError(f"a town needs at least 2x2 streets, got nx={nx}, ny={ny}")
    rng = np.random.default_rng(seed)
    xs = _block_sizes(rng, nx) + MARGIN
    ys = _block_sizes(rng, ny) + MARGIN
    size = (float(xs[-1] + MARGIN), float(ys[-1] + MARGIN))
    amp = rng.uniform(4.0, 7.0, size=2)
    warp = Warp(
        ax=float(amp[0]), ay=float(amp[1]),
        lx=float(rng.uniform(180, 260)), ly=float(rng.uniform(180, 260)),
        phx=float(rng.uniform(0, 2 * np.pi)), phy=float(rng.uniform(0, 2 * np.pi)),
        origin=(10.0, 10.0),
    )
    extent = (size[0] + 20.0, size[1] + 20.0)
    rows = [Street(0, j, float(ys[j]), int(rng.choice([1, 2], p=[0.45, 0.55]))) for j in range(ny)]
    cols = [Street(1, i, float(xs[i]), int(rng.choice([1, 2], p=[0.45, 0.55]))) for i in range(nx)]
    crossings_at = {(i, j) for i in range(nx) for j in range(ny) if rng.random() < 0.8}

    elements: list[MapElement] = []
    _road_elements(elements, warp, xs, ys, rows, cols, crossings_at, drive_left)
    boxes, poles, lamps = _roadside(elements, warp, xs, ys, rows, cols, size, rng)
    return Town(warp, xs, ys, rows, cols, elements, boxes, poles, lamps, extent, crossings_at, seed)


def _lane(warp: Warp, start: np.ndarray, end: np.ndarray, attrs: dict, key: str) -> MapElement:
    """A lane from plan point ``start`` to ``end`` (its centre line, in its direction of travel), LANE_WIDTH wide.

    Its polygon runs start-right → end-right → end-left → start-left (counter-clockwise), and ``attrs`` gets
    ``from_edge`` and ``to_edge``, the indices of the polygon's nodes across its start and its end (right to left),
    and ``centre``, its centre line in the global frame every 0.5 m, start to end.
    """
    t = (end - start) / np.linalg.norm(end - start)
    r = 0.5 * LANE_WIDTH * np.array([t[1], -t[0]])  # to the right of the direction of travel
    corners = np.array([start + r, end + r, end - r, start - r])
    sides = np.linalg.norm(np.diff(np.vstack([corners, corners[:1]]), axis=0), axis=1)
    # Node index of each corner in the polygon densified every 1 m (as densify splits each side).
    first = np.concatenate([[0], np.cumsum(np.maximum(1, np.ceil(sides / 1.0)).astype(int))])
    n = int(first[4])
    attrs = {**attrs, "from_edge": [0, *range(n - 1, int(first[3]) - 1, -1)],
             "to_edge": list(range(int(first[1]), int(first[2]) + 1)),
             "centre": warp(densify(np.array([start, end]), 0.5))}
    geom = warp(densify(corners, 1.0, closed=True))
    assert len(geom) == n
    return MapElement("lane", geom, attrs=attrs, key=key)


def _road_elements(elements, warp, xs, ys, rows, cols, crossings_at, drive_left=False) -> None:
    """Road segments, lanes, dividers and crossings of every intersection and street edge."""
    nx, ny = len(xs), len(ys)

    def W(poly, closed=True, step=1.0):
        return warp(densify(poly, step, closed))

    for i in range(nx):
        for j in range(ny):
            hx, hy = cols[i].half_width, rows[j].half_width
            elements.append(MapElement(
                "road_segment", W(rect(xs[i] - hx, ys[j] - hy, xs[i] + hx, ys[j] + hy)),
                attrs={"is_intersection": True}, key=f"node:{i}:{j}",
            ))

    # Edges: along a street between two consecutive cross streets.
    for street, others, along in [(s, cols, xs) for s in rows] + [(s, rows, ys) for s in cols]:
        for k in range(len(along) - 1):
            a = along[k] + others[k].half_width
            b = along[k + 1] - others[k + 1].half_width
            c, hw = street.coord, street.half_width
            key = f"edge:{street.axis}:{street.index}:{k}"

            def P(u0, v0, u1, v1, street=street):
                """Plan rectangle from along-street (u) and across-street (v) ranges."""
                return rect(u0, v0, u1, v1) if street.axis == 0 else rect(v0, u0, v1, u1)

            def L(u0, u1, v, street=street):
                pts = np.array([[u0, v], [u1, v]]) if street.axis == 0 else np.array([[v, u0], [v, u1]])
                return warp(densify(pts, 1.0))

            elements.append(MapElement("road_segment", W(P(a, c - hw, b, c + hw)),
                                       attrs={"is_intersection": False}, key=key))
            # Lanes: "pos" travels +u, "neg" -u, each on its traffic side of the centre line. The right of +u is
            # -v on rows (x, y) and +v on columns (v = x, u = y); left-hand traffic keeps to the other side.
            right = -1.0 if street.axis == 0 else 1.0
            keep = -right if drive_left else right
            for d, sign, (u_from, u_to) in (("pos", keep, (a, b)), ("neg", -keep, (b, a))):
                for lane in range(street.lanes_per_dir):
                    v = c + sign * (lane + 0.5) * LANE_WIDTH
                    start, end = (np.array([u, v]) if street.axis == 0 else np.array([v, u]) for u in (u_from, u_to))
                    elements.append(_lane(warp, start, end, attrs={"direction": d, "lane": lane},
                                          key=f"{key}:lane:{d}:{lane}"))
            u0, u1 = a + DIVIDER_STOP, b - DIVIDER_STOP
            if u1 > u0:
                elements.append(MapElement("road_divider", L(u0, u1, c), key=f"{key}:road_divider"))
                for sign in (-1.0, 1.0):
                    for lane in range(1, street.lanes_per_dir):
                        elements.append(MapElement("lane_divider", L(u0, u1, c + sign * lane * LANE_WIDTH),
                                                   key=f"{key}:lane_divider:{int(sign)}:{lane}"))
            # Crossings at both ends of the edge, where the intersection has them.
            ends = [(k, a + CROSSING_GAP, a + CROSSING_GAP + CROSSING_DEPTH),
                    (k + 1, b - CROSSING_GAP - CROSSING_DEPTH, b - CROSSING_GAP)]
            for node_k, c0, c1 in ends:
                node_ij = (node_k, street.index) if street.axis == 0 else (street.index, node_k)
                if node_ij in crossings_at:
                    elements.append(MapElement("ped_crossing", W(P(c0, c - hw, c1, c + hw)),
                                               attrs={"road_segment": key}, key=f"{key}:crossing:{node_k}"))


def _roadside(elements, warp, xs, ys, rows, cols, size, rng):
    """Sidewalks (walkway layer), buildings, lamps, trees, poles and signs of every block."""
    bx = np.concatenate([[0.0], xs, [size[0]]])
    by = np.concatenate([[0.0], ys, [size[1]]])
    nx, ny = len(xs), len(ys)
    boxes: list[Box3D] = []
    poles: list[Pole] = []
    lamps: list[np.ndarray] = []
    palette = [
        (0.55, 0.25, 0.18), (0.72, 0.62, 0.48), (0.55, 0.55, 0.57), (0.80, 0.78, 0.72), (0.30, 0.38, 0.50),
        (0.62, 0.45, 0.30), (0.40, 0.42, 0.36), (0.85, 0.70, 0.55), (0.25, 0.28, 0.30), (0.70, 0.30, 0.25),
    ]
    bands = [(0.75, 0.15, 0.12), (0.10, 0.35, 0.70), (0.90, 0.70, 0.10), (0.15, 0.55, 0.25), (0.85, 0.85, 0.85)]
    sign_colors = [(0.80, 0.08, 0.08), (0.05, 0.30, 0.65), (0.95, 0.80, 0.05), (0.10, 0.50, 0.20)]

    for bi in range(nx + 1):
        for bj in range(ny + 1):
            # Block cell between street lines bx[bi]..bx[bi+1], by[bj]..by[bj+1] (index 0/-1 = margin).
            x0, x1, y0, y1 = bx[bi], bx[bi + 1], by[bj], by[bj + 1]
            # Which sides face a real street edge (and how far the road reaches into the cell).
            sides = {}
            col_l, col_r = bi - 1, bi  # column street indices at x0, x1
            row_b, row_t = bj - 1, bj  # row street indices at y0, y1
            in_y = 0 <= row_b and row_t <= ny - 1  # the cell spans a real row interval
            in_x = 0 <= col_l and col_r <= nx - 1
            if col_l >= 0 and in_y:
                sides["W"] = cols[col_l].half_width
            if col_r <= nx - 1 and in_y:
                sides["E"] = cols[col_r].half_width
            if row_b >= 0 and in_x:
                sides["S"] = rows[row_b].half_width
            if row_t <= ny - 1 and in_x:
                sides["N"] = rows[row_t].half_width
            # Road edges inside the cell.
            ex0 = x0 + (cols[col_l].half_width if col_l >= 0 else 0.0)
            ex1 = x1 - (cols[col_r].half_width if col_r <= nx - 1 else 0.0)
            ey0 = y0 + (rows[row_b].half_width if row_b >= 0 else 0.0)
            ey1 = y1 - (rows[row_t].half_width if row_t <= ny - 1 else 0.0)
            if not sides:
                _corner_park((x0, y0, x1, y1), warp, rng, palette, boxes, poles)
                continue
            # Sidewalk: the cell inside the curbs minus its inner part, on street sides only.
            ix0 = ex0 + (SIDEWALK_WIDTH if "W" in sides else 0.0)
            ix1 = ex1 - (SIDEWALK_WIDTH if "E" in sides else 0.0)
            iy0 = ey0 + (SIDEWALK_WIDTH if "S" in sides else 0.0)
            iy1 = ey1 - (SIDEWALK_WIDTH if "N" in sides else 0.0)
            inner = rect(ix0, iy0, ix1, iy1)
            walk = Polygon(rect(ex0, ey0, ex1, ey1)).difference(Polygon(inner))
            for k, part in enumerate(getattr(walk, "geoms", [walk])):
                part = orient(part)  # exterior CCW, holes CW
                elements.append(MapElement(
                    "walkway", warp(densify(np.asarray(part.exterior.coords)[:-1], 1.0, True)),
                    holes=[warp(densify(np.asarray(h.coords)[:-1], 1.0, True)) for h in part.interiors],
                    key=f"walk:{bi}:{bj}:{k}"))
            elements.append(MapElement("lot", warp(densify(inner, 1.0, True)), key=f"lot:{bi}:{bj}"))
            style = rng.integers(0, 3)  # 0 dense downtown, 1 mixed, 2 leafy residential
            for side in sides:
                ends = {"S": ("W", "E"), "N": ("W", "E"), "W": ("S", "N"), "E": ("S", "N")}[side]
                corners = tuple(16.0 if e in sides else 2.0 for e in ends)
                _side_objects(side, corners, (ix0, iy0, ix1, iy1), (ex0, ey0, ex1, ey1), style, warp, rng,
                              palette, bands, sign_colors, boxes, poles, lamps)
    _backdrop(xs, ys, warp, rng, palette, boxes)
    return boxes, poles, np.array(lamps).reshape(-1, 2)


def _backdrop(xs, ys, warp, rng, palette, boxes):
    """A ring of tall buildings near the edge of the land, so that views out of the town end in a skyline."""
    x0, x1 = xs[0] - MARGIN + 3.0, xs[-1] + MARGIN - 3.0
    y0, y1 = ys[0] - MARGIN + 3.0, ys[-1] + MARGIN - 3.0
    depth = 6.0
    for side in range(4):
        a, b = [(x0, x1), (y0, y1), (x0, x1), (y0, y1)][side]
        u = a
        while u < b - 4:
            w = min(float(rng.uniform(10, 24)), b - u)
            if side == 0:
                r = rect(u, y0, u + w, y0 + depth)
            elif side == 1:
                r = rect(x1 - depth, u, x1, u + w)
            elif side == 2:
                r = rect(u, y1 - depth, u + w, y1)
            else:
                r = rect(x0, u, x0 + depth, u + w)
            boxes.append(Box3D(_ccw(warp(r)), float(rng.uniform(12, 40)), palette[rng.integers(len(palette))],
                               "building", windows=True, lit_fraction=float(rng.uniform(0.1, 0.5)),
                               seed=int(rng.integers(2**31))))
            u += w + float(rng.uniform(0.5, 3.0))


def _ccw(fp: np.ndarray) -> np.ndarray:
    area = 0.5 * np.sum(fp[:, 0] * np.roll(fp[:, 1], -1) - np.roll(fp[:, 0], -1) * fp[:, 1])
    return fp[::-1].copy() if area < 0 else fp


def _corner_park(cell, warp, rng, palette, boxes, poles):
    """Town corners with no street: a tall landmark building among trees, so no view ends in a void."""
    x0, y0, x1, y1 = cell
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w, d = rng.uniform(12, 20, size=2)
    fp = _ccw(warp(rect(cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2)))
    boxes.append(Box3D(fp, float(rng.uniform(25, 45)), palette[rng.integers(len(palette))], "building",
                       windows=True, lit_fraction=float(rng.uniform(0.2, 0.5)), seed=int(rng.integers(2**31))))
    for _ in range(8):
        p = warp(np.array([rng.uniform(x0 + 3, x1 - 3), rng.uniform(y0 + 3, y1 - 3)]))
        poles.append(Pole(p, float(rng.uniform(5, 8)), 0.2, (0.30, 0.22, 0.15), "tree",
                          head_radius=float(rng.uniform(2.0, 3.2)), head_color=(0.14, 0.33, 0.12)))


def _side_objects(side, corners, inner, curb, style, warp, rng, palette, bands, sign_colors, boxes, poles, lamps):
    ix0, iy0, ix1, iy1 = inner
    ex0, ey0, ex1, ey1 = curb
    # Local frame of the side: u along the street (plan), n pointing away from the road into the block.
    if side in ("S", "N"):
        u0, u1 = ix0, ix1
        base = iy0 if side == "S" else iy1
        curb_v = ey0 if side == "S" else ey1
        n = 1.0 if side == "S" else -1.0

        def at(u, v):
            return np.array([u, v])
    else:
        u0, u1 = iy0, iy1
        base = ix0 if side == "W" else ix1
        curb_v = ex0 if side == "W" else ex1
        n = 1.0 if side == "W" else -1.0

        def at(u, v):
            return np.array([v, u])
    length = u1 - u0
    if length < 10:
        return
    # Block corners belong to the perpendicular side when it faces a street too.
    corner0, corner1 = corners
    # Buildings.
    u = u0 + corner0 + rng.uniform(0, 4)
    setback = rng.uniform(0.5, 3.0) if style != 2 else rng.uniform(4.0, 8.0)
    while u < u1 - corner1:
        w = rng.uniform(8, 22) if style != 2 else rng.uniform(9, 14)
        w = min(w, u1 - corner1 - u)
        if w < 5:
            break
        depth = rng.uniform(10, 18)
        h = rng.uniform(14, 35) if style == 0 else (rng.uniform(7, 18) if style == 1 else rng.uniform(5, 9))
        v0 = base + n * setback
        v1 = v0 + n * depth
        corners_ = [at(u, v0), at(u + w, v0), at(u + w, v1), at(u, v1)]
        # Counter-clockwise footprint: outward normals are then on the right of each edge.
        fp = _ccw(warp(np.array(corners_)))
        color = palette[rng.integers(len(palette))]
        color = tuple(float(np.clip(c * rng.uniform(0.85, 1.15), 0, 1)) for c in color)
        band = bands[rng.integers(len(bands))] if rng.random() < 0.45 else None
        boxes.append(Box3D(fp, float(h), color, "building", windows=True,
                           window_color=(0.12, 0.15, 0.2) if rng.random() < 0.6 else (0.35, 0.45, 0.55),
                           lit_fraction=float(rng.uniform(0.15, 0.6)), band_color=band,
                           seed=int(rng.integers(2**31))))
        u += w + (rng.uniform(0.0, 2.0) if style == 0 else rng.uniform(2.0, 9.0))
    # Street lamps on the curb side of the sidewalk, every ~25 m.
    lamp_v = curb_v + n * 0.7
    for lu in np.arange(u0 + rng.uniform(3, 12), u1 - 3, rng.uniform(22, 30)):
        p = warp(at(lu, lamp_v))
        poles.append(Pole(p, 7.0, 0.12, (0.25, 0.25, 0.27), "lamp", head_radius=0.35, head_color=(1.0, 0.85, 0.6)))
        lamps.append(p)
    # Trees: leafy streets get many, downtown few.
    spacing = {0: 30.0, 1: 16.0, 2: 9.0}[int(style)]
    for tu in np.arange(u0 + rng.uniform(2, 8), u1 - 2, spacing):
        if rng.random() < 0.25:
            continue
        p = warp(at(tu + rng.uniform(-1.5, 1.5), curb_v + n * rng.uniform(1.4, 2.2)))
        crown = (0.12 + rng.uniform(0, 0.12), 0.30 + rng.uniform(0, 0.2), 0.10 + rng.uniform(0, 0.08))
        poles.append(Pole(p, float(rng.uniform(4.5, 8.0)), 0.18, (0.30, 0.22, 0.15), "tree",
                          head_radius=float(rng.uniform(1.6, 3.0)), head_color=crown))
    # Signs near the block corners and a few utility poles.
    for su in (u0 + rng.uniform(2, 5), u1 - rng.uniform(2, 5)):
        if rng.random() < 0.6:
            p = warp(at(su, curb_v + n * 0.5))
            poles.append(Pole(p, 2.6, 0.05, (0.6, 0.6, 0.6), "sign", head_radius=float(rng.uniform(0.3, 0.5)),
                              head_color=sign_colors[rng.integers(len(sign_colors))]))
    for pu in np.arange(u0 + rng.uniform(5, 20), u1 - 5, rng.uniform(35, 60)):
        if rng.random() < 0.5:
            poles.append(Pole(warp(at(pu, curb_v + n * 0.4)), float(rng.uniform(8, 10)), 0.15,
                              (0.35, 0.28, 0.2), "pole"))
    # Now and then a kiosk, bus shelter or billboard box: strong, unique cues.
    if rng.random() < 0.5:
        ku = rng.uniform(u0 + 5, max(u0 + 6, u1 - 8))
        kv = curb_v + n * 1.2
        fp = _ccw(warp(np.array([at(ku, kv), at(ku + 3.0, kv), at(ku + 3.0, kv + n * 1.4), at(ku, kv + n * 1.4)])))
        boxes.append(Box3D(fp, float(rng.uniform(2.4, 3.2)), bands[rng.integers(len(bands))], "kiosk",
                           seed=int(rng.integers(2**31))))
