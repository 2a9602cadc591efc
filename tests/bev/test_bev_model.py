"""Stage I: the splat against a per-point reference, lifting geometry, training, checkpoints, CLI."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bev2pr.app.cli import main as cli_main
from bev2pr.backbone import EfficientNetTrunk, WeightsError
from bev2pr.bev import BEVPretrainModule, CameraToBEV, VoxelPooling, frustum, lift
from bev2pr.bev.model import BEVHead
from bev2pr.data import BEVPretrainDataModule, IndexConfig, ResizeCrop
from bev2pr.geometry import BEVGrid, apply_post, bev_from_camera, camera_from_bev
from bev2pr.synth.nuscenes_format import camera_mount_rotation, scaled_intrinsics
from helpers import ROOT, TINY_MODEL, _timm_name, warm_hub_cache

SMALL_GRID = BEVGrid(x_max=4.0, x_min=-2.0, y_half=2.0, resolution=0.5)  # 12 × 8 cells


# --- VoxelPooling against a naive per-point loop ---------------------------------------------------------

def naive_splat(points: np.ndarray, feats: np.ndarray, grid: BEVGrid, z_range) -> np.ndarray:
    """Per-point, per-cell reference: cell ``(r, c)`` holds ``x_max − (r+1)·res ≤ x < x_max − r·res`` and
    ``y_half − (c+1)·res ≤ y < y_half − c·res`` (the grid's half-open cells ``[lo, hi)``, DESIGN.md)."""
    B, N, C = feats.shape
    H, W = grid.shape
    res = grid.resolution
    out = np.zeros((B, C, H, W))
    for b in range(B):
        for n in range(N):
            x, y, z = points[b, n]
            if not (z_range[0] <= z < z_range[1]):
                continue
            for r in range(H):
                for c in range(W):
                    if grid.x_max - (r + 1) * res <= x < grid.x_max - r * res and \
                            grid.y_half - (c + 1) * res <= y < grid.y_half - c * res:
                        out[b, :, r, c] += feats[b, n]
    return out



def test_onnx_splat_sums_match_naive_reference(monkeypatch):
    """Under ONNX export VoxelPooling sums by sort and running sum (``segment_sum``, no scatter that adds): the
    naive reference's sums, float32 in, on points that share cells; and ``segment_sum`` itself against a loop,
    empty and one-row inputs included."""
    from bev2pr.bev.lift import segment_sum

    rng = np.random.default_rng(5)
    points = np.concatenate([rng.uniform(-2, 4, (2, 300, 2)), rng.uniform(-1, 1, (2, 300, 1))], axis=2)
    points[:, 150:] = points[:, :150]  # every cell of the second half holds a point twice
    feats = rng.normal(size=(2, 300, 3))
    pool = VoxelPooling(SMALL_GRID, (-0.5, 0.5))
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    out = pool(torch.tensor(points, dtype=torch.float32), torch.tensor(feats, dtype=torch.float32))
    assert out.dtype == torch.float32
    assert np.allclose(out.numpy(), naive_splat(points, feats, SMALL_GRID, (-0.5, 0.5)), atol=1e-5)
    for k, size in ((0, 4), (1, 4), (500, 7)):
        index = torch.from_numpy(rng.integers(0, size, k))
        values = torch.from_numpy(rng.normal(size=(k, 2)))
        ref = np.zeros((size, 2))
        for i, v in zip(index.tolist(), values.numpy()):
            ref[i] += v
        assert np.allclose(segment_sum(index, values, size).numpy(), ref, atol=1e-12)

EDGES_X = [SMALL_GRID.x_min, SMALL_GRID.x_max, SMALL_GRID.x_min - 1e-4, SMALL_GRID.x_max - 1e-4, 0.0, 1.5, -0.25]
EDGES_Y = [-SMALL_GRID.y_half, SMALL_GRID.y_half, -SMALL_GRID.y_half - 1e-4, SMALL_GRID.y_half - 1e-4, 0.0, 0.5]
# Exact edges, points a hair inside/outside them, and a fine lattice (values whose arithmetic is exact, so
# that the reference's interval test and floor() agree on what "on the edge" means).
coord = st.one_of(st.sampled_from(EDGES_X + EDGES_Y), st.integers(-192, 320).map(lambda k: k / 64))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(coord, coord, st.sampled_from([-1.0, -0.5, 0.0, 0.49, 0.5, 2.0])), min_size=1, max_size=40),
       st.integers(0, 2 ** 31 - 1))
def test_voxel_pooling_matches_naive_reference(pts, seed):
    rng = np.random.default_rng(seed)
    B = 2
    points = np.array([pts, pts[::-1]], dtype=np.float32)
    feats = rng.normal(size=(B, len(pts), 3)).astype(np.float32)
    z_range = (-0.5, 0.5)
    pool = VoxelPooling(SMALL_GRID, z_range)
    f = torch.tensor(feats, dtype=torch.float64, requires_grad=True)
    out = pool(torch.tensor(points, dtype=torch.float64), f)
    ref = naive_splat(points.astype(np.float64), feats.astype(np.float64), SMALL_GRID, z_range)
    assert np.allclose(out.detach().numpy(), ref, atol=1e-12)
    # Gradients: d out[b, c, r, q] / d feat[b, n, c] = 1 when point n is in cell (r, q).
    w = torch.tensor(rng.normal(size=out.shape))
    (out * w).sum().backward()
    grad_ref = np.zeros_like(feats, dtype=np.float64)
    for b in range(B):
        for n in range(len(pts)):
            one = np.zeros_like(feats, dtype=np.float64)
            one[b, n] = 1.0
            cell = naive_splat(points.astype(np.float64), one, SMALL_GRID, z_range)
            grad_ref[b, n] = (cell * w.numpy()).sum(axis=(0, 2, 3))
    assert np.allclose(f.grad.numpy(), grad_ref, atol=1e-12)


def test_points_just_below_a_lower_bound_are_dropped():
    """``.long()`` truncates -0.3 to 0: floor must send it out of the grid instead."""
    g = SMALL_GRID
    eps = 0.15 * g.resolution
    pts = torch.tensor([[[g.x_max + eps, 0.1, 0.0], [0.1, g.y_half + eps, 0.0], [g.x_max - eps, 0.1, 0.0]]])
    out = VoxelPooling(g)(pts, torch.ones(1, 3, 1))
    assert out.sum() == 1.0 and out[0, 0, 0].sum() == 1.0


# --- the documented cells [lo, hi) at their exact edges (DESIGN.md: x ∈ [0, 50), y ∈ [−25, 25), 0.25 m) --------

EPS = 2.0 ** -10  # exact in float32 and float64, far below a cell
Y_MID, X_MID = 0.1, 10.1  # inside column 99 (y ∈ [0, 0.25)) and row 159 (x ∈ [10, 10.25))
# (x, y) → documented (row, col), or None when the point is outside the grid.
DOCUMENTED_EDGES = [
    ((0.0, Y_MID), (199, 99)),  # x = 0: the near edge is in, in the last row
    ((0.25, Y_MID), (198, 99)),
    ((-EPS, Y_MID), None),
    ((25.0, Y_MID), (99, 99)),  # x = 25 starts row 99, x ∈ [25, 25.25)
    ((25.0 - EPS, Y_MID), (100, 99)),
    ((49.75, Y_MID), (0, 99)),
    ((50.0 - EPS, Y_MID), (0, 99)),
    ((50.0, Y_MID), None),  # x = 50: the far edge is out
    ((X_MID, -25.0), (159, 199)),  # y = −25: the right edge is in, in the last column
    ((X_MID, -25.0 - EPS), None),
    ((X_MID, -EPS), (159, 100)),
    ((X_MID, 0.0), (159, 99)),  # y = 0 starts column 99, y ∈ [0, 0.25)
    ((X_MID, 24.75), (159, 0)),
    ((X_MID, 25.0 - EPS), (159, 0)),
    ((X_MID, 25.0), None),  # y = 25: the left edge is out
    ((0.0, -25.0), (199, 199)),  # the four corners
    ((0.0, 25.0 - EPS), (199, 0)),
    ((50.0 - EPS, -25.0), (0, 199)),
    ((50.0 - EPS, 25.0 - EPS), (0, 0)),
    ((50.0, 25.0), None),
    ((25.0, 0.0), (99, 99)),  # the grid centre, p_img
]


def brute_force_cell(x: float, y: float, grid: BEVGrid):
    """The one cell ``(r, c)`` with ``lo <= p < hi`` along both axes, by trying every cell; None outside."""
    H, W = grid.shape
    res = grid.resolution
    found = [(r, c) for r in range(H) if grid.x_max - (r + 1) * res <= x < grid.x_max - r * res
             for c in range(W) if grid.y_half - (c + 1) * res <= y < grid.y_half - c * res]
    assert len(found) <= 1
    return found[0] if found else None


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_splat_cells_are_half_open_at_the_documented_edges(dtype):
    grid = BEVGrid()
    assert grid.shape == (200, 200)
    xy = torch.tensor([p for p, _ in DOCUMENTED_EDGES], dtype=dtype)
    points = torch.cat([xy, torch.zeros(len(xy), 1, dtype=dtype)], dim=1)[None]
    flat, keep = VoxelPooling(grid).cells(points)
    expected = [cell for _, cell in DOCUMENTED_EDGES]
    assert keep.tolist() == [cell is not None for cell in expected]
    assert flat.tolist() == [r * 200 + c for cell in expected if cell is not None for r, c in [cell]]
    for (x, y), cell in DOCUMENTED_EDGES:
        assert brute_force_cell(x, y, grid) == cell  # the table itself is the [lo, hi) convention
    # Through forward too: one unit of feature per kept point, in its cell.
    out = VoxelPooling(grid)(points, torch.ones(1, len(xy), 1, dtype=dtype))
    want = torch.zeros(200, 200, dtype=dtype)
    for cell in expected:
        if cell is not None:
            want[cell] += 1
    assert torch.equal(out[0, 0], want)


def test_grid_cell_index_is_half_open_at_the_documented_edges():
    grid = BEVGrid()
    rc, inside = grid.cell_index(np.array([p for p, _ in DOCUMENTED_EDGES]))
    for (p, cell), got, ok in zip(DOCUMENTED_EDGES, rc.tolist(), inside.tolist()):
        assert (tuple(got) if ok else None) == cell, p
        if not ok:
            assert got == [-1, -1]
    # Each cell's centre lies inside it and maps back to it; its lo edges are in it, its hi edges are not.
    centres = grid.cell_centres()
    rc, inside = grid.cell_index(centres)
    rows, cols = np.meshgrid(np.arange(200), np.arange(200), indexing="ij")
    assert inside.all() and np.array_equal(rc, np.stack([rows, cols], axis=-1))
    lo = centres - grid.resolution / 2
    assert np.array_equal(grid.cell_index(lo)[0], rc)
    hi_rc, hi_inside = grid.cell_index(centres + grid.resolution / 2)
    assert np.array_equal(hi_rc[1:, 1:], rc[:-1, :-1]) and not hi_inside[0].any() and not hi_inside[:, 0].any()
    # to_cells stays continuous: the far / left edges at 0, the near / right edges at 200.
    assert np.array_equal(grid.to_cells(np.array([[50.0, 25.0], [0.0, -25.0]])), [[0.0, 0.0], [200.0, 200.0]])
    _, inside = grid.cell_index(np.array([[np.nan, 0.0], [np.inf, 0.0], [10.0, -np.inf]]))
    assert not inside.any()


GRIDS = [BEVGrid(), BEVGrid().coarsen(2), BEVGrid.ahead(20.0, 50.0, 0.25), SMALL_GRID]


@pytest.mark.parametrize("grid", GRIDS, ids=["default", "splat-0.5m", "ahead-20m", "small"])
def test_cells_agree_with_a_brute_force_loop_over_cells(grid):
    """Random points, exact multiples of the resolution (every edge), cell centres, and points one ulp either
    side of an edge, in float64 and float32: ``VoxelPooling.cells`` and ``BEVGrid.cell_index`` find the cell
    that trying every cell with ``lo <= p < hi`` finds."""
    rng = np.random.default_rng(0)
    res = grid.resolution
    W = grid.shape[1]
    lo = np.array([grid.x_min, -grid.y_half]) - 2 * res
    hi = np.array([grid.x_max, grid.y_half]) + 2 * res
    lattice = np.round(rng.uniform(lo, hi, size=(200, 2)) / res) * res  # exact multiples: on the edges
    centres = lattice + res / 2
    on_one_edge = np.concatenate([np.column_stack([lattice[:, 0], centres[::-1, 1]]),
                                  np.column_stack([centres[:, 0], lattice[::-1, 1]])])
    exact = np.concatenate([lattice, centres, on_one_edge])
    for dtype in (np.float64, np.float32):
        near = exact.astype(dtype)
        hair = np.concatenate([np.nextafter(near, dtype(-np.inf)), np.nextafter(near, dtype(np.inf))])
        pts = np.concatenate([rng.uniform(lo, hi, size=(200, 2)).astype(dtype), near, hair])
        ref = [brute_force_cell(x, y, grid) for x, y in pts.astype(np.float64).tolist()]
        assert sum(cell is None for cell in ref) > 50 and sum(cell is not None for cell in ref) > 500
        rc, inside = grid.cell_index(pts)
        assert [tuple(v) if ok else None for v, ok in zip(rc.tolist(), inside.tolist())] == ref
        flat, keep = VoxelPooling(grid).cells(torch.from_numpy(np.column_stack([pts, np.zeros_like(pts[:, 0])]))[None])
        assert keep.tolist() == [cell is not None for cell in ref]
        assert flat.tolist() == [r * W + c for cell in ref if cell is not None for r, c in [cell]]


# --- geometry ------------------------------------------------------------------------------------------

def test_lift_puts_a_ground_point_in_its_bev_cell():
    """A ground point seen by a pitched camera, through the real resize/crop, lifts back to its BEV cell."""
    W0, H0 = 800, 450
    K = scaled_intrinsics(W0, H0)
    R = camera_mount_rotation(pitch_down_deg=1.5)  # camera → ego, ego = global here
    t = np.array([10.0, -3.0, 1.5])
    T_cb = camera_from_bev(R, t)
    grid = BEVGrid()
    for x, y in [(20.3, 3.1), (7.9, -2.2), (41.0, 10.4)]:
        X = T_cb @ np.array([x, y, 0.0, 1.0])
        d = X[2]
        u, v = (K @ X[:3])[:2] / d
        post_rot, post_tran = ResizeCrop((352, 128)).matrices(W0, H0)
        uvd_net = apply_post(post_rot, post_tran, np.array([u, v, d]))
        pts = lift(torch.tensor(uvd_net, dtype=torch.float64).view(1, 1, 1, 3),
                   torch.tensor(K)[None], torch.tensor(post_rot)[None], torch.tensor(post_tran)[None],
                   torch.tensor(bev_from_camera(R, t))[None])
        assert np.allclose(pts.view(3).numpy(), [x, y, 0.0], atol=1e-4)  # lifting runs in float32
        bev = VoxelPooling(grid)(pts.view(1, 1, 3), torch.ones(1, 1, 1, dtype=torch.float64))
        r, c = np.argwhere(bev[0, 0].numpy() > 0)[0]
        # x = 41.0 lies on an edge: the lo edge of row 35 ([41, 41.25)), which float32 lifting hits exactly.
        assert (r, c) == tuple(grid.cell_index(np.array([x, y]))[0])


def test_frustum_pixel_centres():
    f = frustum(2, 3, 16, torch.tensor([4.0, 5.0]))
    assert f.shape == (2, 2, 3, 3)
    assert torch.equal(f[0, 1, 2], torch.tensor([2.5 * 16 - 0.5, 1.5 * 16 - 0.5, 4.0]))


# --- the model -----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bev_dm(tiny_root, tmp_path_factory):
    dm = BEVPretrainDataModule(str(tiny_root), index_dir=str(tmp_path_factory.mktemp("bev") / "index"),
                               transform=ResizeCrop((176, 64)), batch_size=2, num_workers=0, pin_memory=False)
    dm.setup("fit")
    return dm


def _batch(dm, n=2):
    return torch.utils.data.default_collate([dm.train_set[k] for k in range(n)])


def test_trunk_split_matches_timm():
    """bottom → block 11 and top → block 16 equal timm's own stride-16 / stride-32 features, and the
    head equals timm's forward_features, for the same weights."""
    import timm

    torch.manual_seed(0)
    trunk = EfficientNetTrunk().eval()
    state = {_timm_name(k): v for k, v in trunk.state_dict().items()}
    full = timm.create_model("efficientnet_b0", pretrained=False).eval()
    full.load_state_dict(state, strict=False)
    feats = timm.create_model("efficientnet_b0", pretrained=False, features_only=True, out_indices=(3, 4)).eval()
    feats.load_state_dict({k: v for k, v in state.items() if not k.startswith(("conv_head", "bn2"))})
    x = torch.randint(0, 256, (2, 3, 64, 176), dtype=torch.uint8)
    mean = torch.tensor(full.pretrained_cfg["mean"]).view(1, 3, 1, 1)
    std = torch.tensor(full.pretrained_cfg["std"]).view(1, 3, 1, 1)
    ref_in = (x / 255.0 - mean) / std
    with torch.no_grad():
        out = trunk(x)
        f11, f16 = feats(ref_in)
        head = full.forward_features(ref_in)
    assert out["block11"].shape[1] == 112 and out["block16"].shape[1] == 320
    assert torch.allclose(out["block11"], f11, atol=1e-5)
    assert torch.allclose(out["block16"], f16, atol=1e-5)
    assert torch.allclose(out["head"], head, atol=1e-5)


def test_weights_errors(tmp_path, monkeypatch):
    with pytest.raises(WeightsError, match="neither 'none', 'imagenet' nor an existing file"):
        EfficientNetTrunk(weights="resnet")
    with pytest.raises(WeightsError, match="neither .* nor an existing file"):
        EfficientNetTrunk(weights=str(tmp_path / "missing.pth"))
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match=r"could not load efficientnet_b0 weights from .*bad\.pth"):
        EfficientNetTrunk(weights=str(bad))
    import timm

    good = tmp_path / "b0.pth"
    src = EfficientNetTrunk()
    ref = timm.create_model("efficientnet_b0", pretrained=False)
    torch.save(ref.state_dict(), good)
    loaded = EfficientNetTrunk(weights=str(good))
    assert torch.equal(loaded.bottom[0].weight, ref.conv_stem.weight)
    assert not torch.equal(src.bottom[0].weight, ref.conv_stem.weight)


def _trunk_in_a_fresh_process(hf_home, out):
    """``EfficientNetTrunk(weights="imagenet")`` offline (``HF_HUB_OFFLINE=1``) with ``HF_HOME=hf_home``: the
    huggingface_hub reads its cache location when it is imported, so only a new process can be pointed at one."""
    code = ("import sys, torch\nfrom bev2pr.backbone import EfficientNetTrunk\n"
            "torch.save(EfficientNetTrunk(weights='imagenet').bottom[0].weight, sys.argv[1])\n")
    env = {**os.environ, "HF_HOME": str(hf_home), "HF_HUB_OFFLINE": "1"}
    env.pop("HF_HUB_CACHE", None)
    return subprocess.run([sys.executable, "-c", code, str(out)], env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.slow
def test_imagenet_weights_come_through_timm_and_its_hub_cache(tmp_path):
    """``weights: imagenet`` is timm's own download: offline, a warm huggingface_hub cache (timm's layout, here
    holding a random state dict) is read; a cold one gives one line naming the file option."""
    ref = warm_hub_cache(tmp_path / "warm")
    run = _trunk_in_a_fresh_process(tmp_path / "warm", tmp_path / "stem.pt")
    assert run.returncode == 0, run.stderr[-2000:]
    assert torch.equal(torch.load(tmp_path / "stem.pt", weights_only=True), ref.conv_stem.weight)
    cold = _trunk_in_a_fresh_process(tmp_path / "cold", tmp_path / "none.pt")
    assert cold.returncode != 0
    last = cold.stderr.strip().splitlines()[-1]
    assert "WeightsError: weights='imagenet': timm could not get timm/efficientnet_b0.ra_in1k" in last
    assert "--model.weights=/path/to/efficientnet_b0.safetensors" in last


def test_forward_shapes_and_bev_features(bev_dm):
    model = CameraToBEV(bev_dm.bev_grid, **TINY_MODEL).eval()
    batch = _batch(bev_dm)
    cams = [batch[k] for k in ("intrinsics", "post_rot", "post_tran", "bev_from_camera")]
    with torch.no_grad():
        logits = model(batch["image"], *cams)
        f11 = model.trunk(batch["image"])["block11"]
        feats = model.bev_features(f11, *cams)
        taps = {t: model.bev_features(f11, *cams, tap=t) for t in ("splat", "decoder", "map")}
    assert logits.shape == (2, 3, 200, 200) and torch.isfinite(logits).all()
    assert feats.shape == (2, 16, 13, 13)
    assert taps["splat"].shape == (2, 8, 100, 100) and taps["decoder"].shape == (2, 8, 100, 100)
    # the deeper taps are the model's own forward pass, cut later: the head of "decoder" gives the logits,
    # and "map" is their probabilities averaged over 4 × 4 cells
    assert torch.allclose(model.head(taps["decoder"]), logits, atol=1e-5)
    assert torch.allclose(taps["map"], torch.nn.functional.avg_pool2d(logits.sigmoid(), 4), atol=1e-6)
    assert torch.allclose(model.encoder.encode(taps["splat"])[-1], feats, atol=1e-5)


def test_head_starts_at_its_prior():
    x = torch.zeros(2, 8, 5, 5)  # the bias alone: every cell's probability is the prior
    assert torch.allclose(BEVHead(8, 3, 2, prior=0.02)(x).sigmoid(), torch.full((2, 3, 10, 10), 0.02))
    with pytest.raises(ValueError, match=r"head_prior must be a probability in \(0, 1\)"):
        BEVHead(8, 3, 2, prior=1.0)


def test_bf16_autocast_on_cpu(bev_dm):
    model = CameraToBEV(bev_dm.bev_grid, **TINY_MODEL)
    batch = _batch(bev_dm)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = model(batch["image"], batch["intrinsics"], batch["post_rot"], batch["post_tran"],
                       batch["bev_from_camera"])
        logits.float().mean().backward()
    assert torch.isfinite(logits.float()).all()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_tiny_model_overfits_two_samples(bev_dm):
    torch.manual_seed(0)
    module = BEVPretrainModule(bev_dm.bev_grid, **TINY_MODEL, lr=1e-2)
    batch = _batch(bev_dm)
    opt = module.configure_optimizers()
    losses = []
    for _ in range(40):
        opt.zero_grad()
        loss = module.loss(module(batch), module.targets(batch))
        loss.backward()
        opt.step()
        losses.append(loss.item())
    # the head starts near a constant map (head_prior); overfitting must go well below the best constant map,
    # per class q = w·p / (w·p + 1 − p) for a positive rate p and pos_weight w
    gt = module.targets(batch)
    p, w = gt.mean((0, 2, 3), keepdim=True)[0], module.pos_weight
    q = (w * p / (w * p + 1 - p)).expand_as(gt)
    constant = torch.nn.functional.binary_cross_entropy(q, gt, weight=1 + (w - 1) * gt).item()
    assert losses[-1] <= 0.75 * constant, (constant, losses[::5])


def test_class_subset(bev_dm):
    module = BEVPretrainModule(bev_dm.bev_grid, classes=["lane_boundary", "lane_divider"], **TINY_MODEL)
    assert module.classes == ("lane_divider", "lane_boundary")  # channel order of CLASSES
    batch = _batch(bev_dm)
    gt = module.targets(batch)
    assert torch.equal(gt, batch["gt"][:, [0, 2]].float())
    assert module(batch).shape[1] == 2
    pics = module.pictures(batch, module(batch).sigmoid().detach())
    assert len(pics) == 2 and pics[0].ndim == 3
    with pytest.raises(ValueError, match="classes must be a non-empty subset"):
        BEVPretrainModule(bev_dm.bev_grid, classes=["crosswalk"], **TINY_MODEL)


def test_checkpoint_round_trip(bev_dm, tmp_path):
    import lightning as L

    module = BEVPretrainModule(bev_dm.bev_grid, **TINY_MODEL, pictures=0)
    trainer = L.Trainer(max_steps=2, limit_val_batches=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(module, datamodule=bev_dm)
    ckpt = tmp_path / "m.ckpt"
    trainer.save_checkpoint(ckpt)
    back = BEVPretrainModule.load_from_checkpoint(ckpt, weights_only=False)
    batch = _batch(bev_dm)
    module.eval()
    back.eval()
    with torch.no_grad():
        assert torch.equal(module(batch), back(batch))
    assert back.model.grid == bev_dm.bev_grid and back.hparams.context_channels == 8


def test_grid_mismatch_is_refused(bev_dm):
    module = BEVPretrainModule(BEVGrid(resolution=0.5), **TINY_MODEL)
    with pytest.raises(ValueError, match=r"ground truth is \(200, 200\) cells but the model's grid is \(100, 100\)"):
        module.targets(_batch(bev_dm))


def test_cli_fit_validate_predict(tiny_root, bev_dm, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    common = ["--config", str(ROOT / "configs/synthetic/bev_pretrain.yaml"), f"--data.dataroot={tiny_root}",
              f"--data.index_dir={bev_dm.index_dir}", "--data.transform.size=[176, 64]", "--data.num_workers=0",
              "--data.batch_size=2", "--data.cache_dir=null", "--model.context_channels=8",
              "--model.encoder_channels=[8, 8, 16]", "--model.pictures=2"]
    short = ["--trainer.limit_train_batches=2", "--trainer.limit_val_batches=2", "--trainer.num_sanity_val_steps=0",
             "--trainer.max_time=null"]
    cli_main(["bev", "fit", *common, *short, "--trainer.max_epochs=1", "--trainer.enable_model_summary=false"])
    run = tmp_path / "runs" / "bev_synthetic" / "version_0"
    assert (run / "config.yaml").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert list((run / "pictures").glob("*.png")) and list(run.glob("events.out.tfevents.*"))
    # Resuming continues in the same folder.
    cli_main(["bev", "fit", *common, *short, "--trainer.max_epochs=2",
              f"--ckpt_path={run / 'checkpoints' / 'last.ckpt'}"])
    assert not (tmp_path / "runs" / "bev_synthetic" / "version_1").exists()
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["epoch"] == 1
    cli_main(["bev", "predict", *common, f"--ckpt_path={run / 'checkpoints' / 'last.ckpt'}",
              "--trainer.limit_predict_batches=2", f"--prediction_writer.output_dir={tmp_path / 'pred'}"])
    pngs = list((tmp_path / "pred").glob("*.png"))
    assert len(pngs) == 4 and (tmp_path / "pred" / "tokens.csv").read_text().startswith("token\n")


def test_every_config_parses(capsys):
    for cfg in sorted((ROOT / "configs").rglob("bev*.yaml")) + sorted((ROOT / "configs" / "bev").glob("*.yaml")):
        with pytest.raises(SystemExit) as err:
            cli_main(["bev", "fit", "--config", str(cfg), "--print_config"])
        assert err.value.code in (0, None), cfg
        assert "model:" in capsys.readouterr().out


def test_index_config_reaches_the_grid(tiny_root):
    dm = BEVPretrainDataModule(str(tiny_root), index=IndexConfig(ahead_m=20.0), num_workers=0)
    assert dm.bev_grid == BEVGrid(x_max=45.0, x_min=-5.0, y_half=25.0, resolution=0.25)


@pytest.mark.parametrize("classes", [1, 3])
def test_class_iou_is_the_brute_force_for_one_class_and_several(classes):
    """Table 5's Stage I models of one class log their IoU too: |P ∩ G| / |P ∪ G| per class at 0.5."""
    from bev2pr.bev.module import class_iou

    g = torch.Generator().manual_seed(classes)
    prob, gt = torch.rand(2, classes, 8, 8, generator=g), (torch.rand(2, classes, 8, 8, generator=g) > 0.6).int()
    metric = class_iou(classes)
    metric.update(prob, gt)
    pred, true = prob >= 0.5, gt == 1
    want = [((pred[:, c] & true[:, c]).sum() / (pred[:, c] | true[:, c]).sum()).item() for c in range(classes)]
    np.testing.assert_allclose(metric.compute().reshape(-1).numpy(), want, rtol=1e-6)
