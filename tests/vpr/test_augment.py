"""BEVMotionAugment and BEVRangeCut: a moved or short-sighted camera's map, checked against the BEV grid's own
geometry."""
import math

import numpy as np
import pytest
import torch

from bev2pr.geometry import BEVGrid
from bev2pr.vpr import BEVAugment, BEVMotionAugment, BEVRangeCut
from bev2pr.vpr.augment import make_bev_augment


def _dot_map(grid: BEVGrid, xy: tuple[float, float]) -> torch.Tensor:
    """A ``(1, 1, H, W)`` map with one lit cell at the BEV point ``xy`` (m)."""
    r, c = (int(v) for v in grid.to_cells(np.asarray(xy))[None][0])
    bev = torch.zeros(1, 1, *grid.shape)
    bev[0, 0, r, c] = 1.0
    return bev


@pytest.mark.parametrize("grid", [BEVGrid(resolution=1.0), BEVGrid.ahead(25.0, 40.0, 0.5)])
@pytest.mark.parametrize("shift,yaw_deg", [((0.0, 0.0), 0.0), ((3.0, -2.0), 0.0), ((0.0, 0.0), 20.0),
                                           ((2.0, 4.0), -15.0)])
def test_a_point_moves_where_the_moved_camera_sees_it(grid, shift, yaw_deg):
    point = np.array([30.2, 6.3])  # BEV metres of a landmark in the original camera's frame
    aug = BEVMotionAugment(grid)
    out = aug.apply(_dot_map(grid, tuple(point)), torch.tensor([shift]), torch.tensor([math.radians(yaw_deg)]))
    # The camera moved by t and turned by ψ: the landmark lies at p' = R(ψ)ᵀ (p − t) in its frame.
    a = math.radians(yaw_deg)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    expected = grid.to_cells(R.T @ (grid.cell_centres()[tuple(grid.to_cells(point).astype(int))] - np.asarray(shift)))
    r, c = np.unravel_index(int(out[0, 0].argmax()), grid.shape)
    assert abs(r + 0.5 - expected[0]) <= 1.0 and abs(c + 0.5 - expected[1]) <= 1.0
    assert out.sum().item() == pytest.approx(1.0, abs=0.05)  # bilinear resampling keeps the mass


def test_content_from_outside_the_grid_reads_zero_and_no_motion_is_the_identity():
    grid = BEVGrid(resolution=1.0)
    bev = torch.rand(2, 3, *grid.shape)
    aug = BEVMotionAugment(grid, shift_m=0.0, yaw_deg=0.0)
    assert torch.equal(aug(bev), bev)
    ahead = BEVMotionAugment(grid).apply(bev, torch.tensor([[10.0, 0.0], [10.0, 0.0]]), torch.zeros(2))
    assert torch.all(ahead[:, :, :9] == 0)  # 10 m forward: the farthest 10 rows were never seen
    assert torch.allclose(ahead[:, :, 11:], bev[:, :, 1:-10], atol=1e-5)


def test_random_motions_stay_in_their_ranges_and_differ_per_map():
    grid = BEVGrid(resolution=1.0)
    aug = BEVMotionAugment(grid, shift_m=2.0, yaw_deg=10.0)
    bev = _dot_map(grid, (25.0, 0.0)).expand(64, 1, -1, -1)
    out = aug(bev, generator=torch.Generator().manual_seed(0))
    moved = np.array([np.unravel_index(int(m.argmax()), grid.shape) for m in out[:, 0]]) + 0.5
    start = grid.to_cells(np.array([25.0, 0.0]))
    # A point 25 m ahead moves at most |t| + 25 m · ψ_max ≈ 2√2 + 4.4 m.
    assert np.abs(moved - start).max() <= 2 * math.sqrt(2) + 25 * math.radians(10) + 1
    assert len({tuple(m) for m in moved}) > 10


@pytest.mark.parametrize("grid", [BEVGrid(resolution=1.0), BEVGrid.ahead(25.0, 40.0, 0.5)])
def test_a_cut_map_keeps_exactly_the_cells_within_reach(grid):
    bev = torch.rand(3, 2, *grid.shape) + 0.1
    reach = torch.tensor([12.0, 30.5, 1e3])
    out = BEVRangeCut(grid).apply(bev, reach)
    dist = np.linalg.norm(grid.cell_centres(), axis=-1)  # camera ground point to each cell centre, m
    for b, r in enumerate(reach.tolist()):
        seen = torch.from_numpy(dist <= r)
        assert torch.equal(out[b][:, seen], bev[b][:, seen]) and torch.all(out[b][:, ~seen] == 0)
    assert torch.equal(out[2], bev[2])


def test_random_cuts_follow_their_range_and_probability():
    grid = BEVGrid(resolution=1.0)
    bev = torch.ones(400, 1, *grid.shape)
    dist = np.linalg.norm(grid.cell_centres(), axis=-1)
    out = BEVRangeCut(grid, range_m=10.0, p=0.5)(bev, generator=torch.Generator().manual_seed(0))
    cut = (out == 0).flatten(1).any(1).numpy()
    assert 0.4 < cut.mean() < 0.6
    reach = np.array([dist[m[0].numpy() > 0].max() for m in out[torch.from_numpy(cut)]])  # farthest cell kept
    assert reach.min() >= 10.0 - 1 and reach.max() <= dist.max()
    assert torch.equal(BEVRangeCut(grid, p=0.0)(bev[:2]), bev[:2])


def test_augment_without_a_cut_draws_the_motions_alone():
    grid = BEVGrid(resolution=1.0)
    bev = torch.rand(4, 3, *grid.shape)
    a = BEVAugment(grid, 2.0, 10.0)(bev, generator=torch.Generator().manual_seed(3))
    b = BEVMotionAugment(grid, 2.0, 10.0)(bev, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)  # configs without range_m train exactly as before
    cut = BEVAugment(grid, 2.0, 10.0, range_m=5.0, range_p=1.0)(bev, generator=torch.Generator().manual_seed(3))
    assert torch.all(cut <= a + 1e-6) and (cut == 0).sum() > (a == 0).sum()


@pytest.mark.parametrize("options,message", [
    ({"shift": 2}, "unknown option shift; valid: shift_m, yaw_deg, range_m, range_p"),
    ({"shift_m": -1}, "shift_m must be a number ≥ 0"), ({"yaw_deg": 270}, "yaw_deg must lie in"),
    ({"range_m": -5}, "range_m must be a number ≥ 0"),
    ({"range_m": 10, "range_p": 2}, r"range_p must lie in \[0, 1\]"), ({"range_p": 0.5}, "needs range_m")])
def test_bad_options_name_what_is_wrong(options, message):
    with pytest.raises(ValueError, match=message):
        make_bev_augment(options, BEVGrid())
    with pytest.raises(ValueError, match="needs structural=True"):
        make_bev_augment({"shift_m": 1.0}, None)
