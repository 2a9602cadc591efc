"""BEV ground truth: orientation on hand-placed map elements, agreement with the devkit, cache, pictures."""
import json

import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap

from bev2pr.bev import draw_bev, draw_bev_on_image
from bev2pr.data import BEVGroundTruth, MapGeometry, rasterize_bev, read_front_camera
from bev2pr.geometry import BEVGrid, camera_from_bev
from bev2pr.synth.nuscenes_format import EGO_FROM_CAM_BASE, camera_mount_rotation

LAYERS = ["polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
          "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light", "lane_connector"]


def write_map(root, crossings, dividers):
    """A map expansion holding only the given crossings (polygons) and lane dividers (lines), global frame."""
    js = {k: [] for k in LAYERS}
    js.update(version="1.3", canvas_edge=[1000.0, 1000.0], arcline_path_3={}, connectivity={})
    n = 0

    def nodes(pts):
        nonlocal n
        toks = []
        for x, y in pts:
            js["node"].append({"token": f"n{n}", "x": float(x), "y": float(y)})
            toks.append(f"n{n}")
            n += 1
        return toks

    js["road_segment"].append({"token": "rs0", "polygon_token": "p_rs", "is_intersection": False,
                               "drivable_area_token": ""})
    js["polygon"].append({"token": "p_rs", "exterior_node_tokens": nodes([(0, 0), (1, 0), (1, 1)]), "holes": []})
    for k, poly in enumerate(crossings):
        js["polygon"].append({"token": f"p{k}", "exterior_node_tokens": nodes(poly), "holes": []})
        js["ped_crossing"].append({"token": f"pc{k}", "polygon_token": f"p{k}", "road_segment_token": "rs0"})
    for k, line in enumerate(dividers):
        js["line"].append({"token": f"l{k}", "node_tokens": nodes(line)})
        js["lane_divider"].append({"token": f"ld{k}", "line_token": f"l{k}", "lane_divider_segments": []})
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "expansion" / "boston-seaport.json").write_text(json.dumps(js))
    return NuScenesMap(str(root), "boston-seaport")


def camera(heading_deg, position=(500.0, 500.0)):
    """Camera → global rotation and centre of a front camera 1.5 m up, heading ψ, pitched 1° down."""
    c, s = np.cos(np.deg2rad(heading_deg)), np.sin(np.deg2rad(heading_deg))
    yaw = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return yaw @ camera_mount_rotation(1.0), np.array([position[0], position[1], 1.5])


def to_global(bev_xy, heading_deg, position=(500.0, 500.0)):
    h = np.deg2rad(heading_deg)
    f, l = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    return np.asarray(position) + bev_xy[0] * f + bev_xy[1] * l


def square(centre_bev, half, heading_deg):
    corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
    return [to_global((centre_bev[0] + a, centre_bev[1] + b), heading_deg) for a, b in corners]


QUADRANTS = {"far-left": (40.0, 15.0), "far-right": (40.0, -15.0), "near-left": (5.0, 10.0), "near-right": (5.0, -10.0)}


@pytest.mark.parametrize("heading", [0.0, 90.0, 213.0, -47.0])
def test_orientation_every_quadrant(tmp_path, heading):
    crossings = [square(c, 1.0, heading) for c in QUADRANTS.values()]
    divider = [to_global((x, 3.0), heading) for x in np.linspace(-5, 60, 200)]
    m = write_map(tmp_path, crossings, [divider])
    R, t = camera(heading)
    bev = rasterize_bev(MapGeometry(m), R, t)
    assert bev.shape == (3, 200, 200)
    expected = np.zeros((200, 200), bool)
    for x, y in QUADRANTS.values():
        # Row 0 is x = 50 m, column 0 is y = +25 m; each square covers 2 m = 8 cells.
        r0, c0 = int((50 - x - 1) / 0.25), int((25 - y - 1) / 0.25)
        expected[r0:r0 + 8, c0:c0 + 8] = True
    got = bev[1].astype(bool)
    assert (got & expected).sum() / expected.sum() > 0.9
    ring = np.zeros_like(expected)  # boundary cells may go either way: ±1 cell (0.25 m)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            ring |= np.roll(np.roll(expected, dr, 0), dc, 1)
    assert not (got & ~ring).any()
    # Front-left really is top-left when printed: rows < 100 (far), columns < 100 (left).
    r, c = np.nonzero(bev[1][:100, :100])
    assert len(r) > 0
    # The divider 3 m to the left, 0.5 m wide, covers y ∈ [2.75, 3.25]: columns 87 and 88, every row.
    cols = np.nonzero(bev[0].any(axis=0))[0]
    assert cols.tolist() == [87, 88] and bev[0][:, 87:89].all()


def test_agrees_with_devkit_mask(tiny_root):
    """Filled crossings vs devkit get_map_mask (same patch, same angle), re-oriented to our layout."""
    samples = read_front_camera(tiny_root, "v1.0-trainval")
    m = NuScenesMap(str(tiny_root), "boston-seaport")
    geo = MapGeometry(m)
    inter = union = 0
    for i in range(0, len(samples), 3):
        R, t = samples.rotation[i], samples.translation[i]
        ours = rasterize_bev(geo, R, t)[1].astype(bool)
        z = R[:, 2]
        psi = np.arctan2(z[1], z[0])
        c = t[:2] + 25.0 * np.array([np.cos(psi), np.sin(psi)])
        # The devkit rounds vertices to pixel corners (half a cell off a centre-sampled raster): ask it at
        # 4× resolution and take the majority of each 4×4 block.
        dev = m.get_map_mask((c[0], c[1], 50.0, 50.0), np.rad2deg(psi), ["ped_crossing"], (800, 800))[0]
        dev = dev.reshape(200, 4, 200, 4).mean(axis=(1, 3)) >= 0.5
        # devkit: row = local y ascending (right → left), column = local x ascending (near → far).
        dev = dev.T[::-1, ::-1]
        inter += (ours & dev).sum()
        union += (ours | dev).sum()
    assert union > 500
    assert inter / union >= 0.95


def test_cache_is_used_and_atomic(tiny_root, tmp_path):
    samples = read_front_camera(tiny_root, "v1.0-trainval")
    gt = BEVGroundTruth(tiny_root, cache_dir=tmp_path)
    a = gt(samples.token[3], samples.location[3], samples.rotation[3], samples.translation[3])
    files = [p.relative_to(gt.cache_dir) for p in gt.cache_dir.rglob("*") if p.is_file()]
    assert [str(f) for f in files] == [f"{gt.map_key(samples.location[3])}/{samples.token[3]}.png"]
    fresh = BEVGroundTruth(tiny_root, cache_dir=tmp_path)
    fresh._maps = {}  # a cache hit needs no map

    def no_map(_):
        raise AssertionError("the cache should answer")

    fresh.geometry = no_map
    b = fresh(samples.token[3], samples.location[3], samples.rotation[3], samples.translation[3])
    assert np.array_equal(a, b) and b.dtype == np.uint8


def test_camera_from_bev_formula():
    R, t = camera(30.0, (100.0, 50.0))
    T = camera_from_bev(R, t)
    for bx, by in [(20.0, 0.0), (5.0, -7.0), (45.0, 12.0)]:
        g = np.array([*to_global((bx, by), 30.0, (100.0, 50.0)), 0.0])
        cam = R.T @ (g - t)
        assert np.allclose(T @ [bx, by, 0.0, 1.0], [*cam, 1.0])
    # The optical axis is level with the BEV x axis up to the pitch.
    fwd = T[:3, :3] @ [1.0, 0.0, 0.0]
    assert fwd[2] > 0.99 and abs(fwd[0]) < 1e-9
    assert np.allclose(EGO_FROM_CAM_BASE[:, 2], [1, 0, 0])


def test_pictures(tiny_root):
    samples = read_front_camera(tiny_root, "v1.0-trainval")
    gt = BEVGroundTruth(tiny_root)
    bev = gt(samples.token[0], samples.location[0], samples.rotation[0], samples.translation[0])
    top = draw_bev(bev, pred=np.random.default_rng(0).random(bev.shape))
    assert top.shape == (400, 804, 3) and top.dtype == np.uint8
    import cv2

    img = cv2.imread(str(samples.image_path(0)))[..., ::-1].copy()
    over = draw_bev_on_image(img, bev, samples.intrinsics[0], camera_from_bev(samples.rotation[0],
                                                                            samples.translation[0]))
    assert over.shape == img.shape
    changed = np.abs(over.astype(int) - img).sum(-1) > 0
    assert changed[img.shape[0] // 2:].mean() > changed[: img.shape[0] // 3].mean()  # ground, not sky
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        draw_bev(np.zeros((2, 10, 10)))
    assert BEVGrid().shape == (200, 200)


# --- the documented cells [lo, hi) at the edges of the extent (DESIGN.md: x ∈ [0, 50), y ∈ [−25, 25)) ----------

RES = 0.25
# BEV-frame lo corner (x0, y0) of one cell [x0, x0 + 0.25) × [y0, y0 + 0.25) → its documented (row, col).
EDGE_CELLS = {
    (0.0, -25.0): (199, 199),  # x = 0 and y = −25 are in the grid: the near-right corner cell
    (0.0, 24.75): (199, 0),  # up to y = 25 (out): the near-left corner
    (49.75, -25.0): (0, 199),  # up to x = 50 (out): the far-right corner
    (49.75, 24.75): (0, 0),  # the far-left corner
    (25.0, 0.0): (99, 99),  # x = 25 starts row 99, y = 0 starts column 99
    (25.0, -0.25): (99, 100),
    (24.75, 0.25): (100, 98),
}
OUTSIDE_CELLS = [(50.0, 0.0), (-0.25, 0.0), (10.0, 25.0), (10.0, -25.25)]  # one cell past each edge: never drawn


def rectangle(x0, y0, x1, y1, heading_deg):
    """Global corners of the BEV-frame rectangle ``[x0, x1] × [y0, y1]``."""
    return [to_global((x, y), heading_deg) for x, y in [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]]


def brute_force_raster(rects, grid: BEVGrid) -> np.ndarray:
    """Cells ``(r, c)`` whose ``[lo, hi)`` square lies in one of the cell-aligned BEV-frame ``rects``."""
    H, W = grid.shape
    out = np.zeros((H, W), np.uint8)
    for r in range(H):
        x_lo, x_hi = grid.x_max - (r + 1) * grid.resolution, grid.x_max - r * grid.resolution
        for c in range(W):
            y_lo, y_hi = grid.y_half - (c + 1) * grid.resolution, grid.y_half - c * grid.resolution
            out[r, c] = any(x0 <= x_lo and x_hi <= x1 and y0 <= y_lo and y_hi <= y1 for x0, y0, x1, y1 in rects)
    return out


@pytest.mark.parametrize("heading", [0.0, 90.0, 213.0])
def test_edge_cells_land_where_documented(tmp_path, heading):
    cells = list(EDGE_CELLS) + OUTSIDE_CELLS
    m = write_map(tmp_path, [rectangle(x, y, x + RES, y + RES, heading) for x, y in cells], [])
    bev = rasterize_bev(MapGeometry(m), *camera(heading))
    want = np.zeros((200, 200), np.uint8)
    for rc in EDGE_CELLS.values():
        want[rc] = 1
    assert np.array_equal(bev[1], want)
    grid = BEVGrid()
    rc, inside = grid.cell_index(np.array(cells) + RES / 2)  # the same cells through the grid's own lookup
    assert [tuple(v) for v in rc[inside].tolist()] == list(EDGE_CELLS.values()) and inside.sum() == len(EDGE_CELLS)


def test_raster_agrees_with_a_brute_force_loop_over_cells(tmp_path):
    """Cell-aligned rectangles, some across the edges of the extent: the raster lights exactly the cells that lie
    in one, cell ``(r, c)`` being ``[x_max − (r+1)·res, x_max − r·res) × [y_half − (c+1)·res, y_half − c·res)``."""
    rng = np.random.default_rng(0)
    rects = [(-1.0, 2.0, 0.5, 3.0), (49.5, -3.0, 51.0, -1.0), (10.0, 24.5, 12.0, 26.0), (30.0, -26.0, 31.0, -24.75)]
    for _ in range(20):
        x0, y0 = rng.integers(-8, 204) * RES, rng.integers(-108, 104) * RES
        rects.append((x0, y0, x0 + rng.integers(1, 16) * RES, y0 + rng.integers(1, 16) * RES))
    m = write_map(tmp_path, [rectangle(*r, 0.0) for r in rects], [])
    bev = rasterize_bev(MapGeometry(m), *camera(0.0))
    ref = brute_force_raster(rects, BEVGrid())
    assert ref.sum() > 100 and ref[0].any() and ref[-1].any() and ref[:, 0].any() and ref[:, -1].any()
    assert np.array_equal(bev[1], ref)
