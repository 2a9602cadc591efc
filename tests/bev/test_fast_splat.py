"""Stage I's default splat (cached per-camera geometry, a sparse product) against the straightforward one it
replaces (lift, ground prior and cells every call, the full depth ⊗ context product, ``VoxelPooling.forward``),
which ``CameraToBEV.fast_splat = False`` keeps and tracing always uses."""
import importlib

import pytest
import torch

from bev2pr.app.export.inputs import example_inputs
from bev2pr.bev import CameraToBEV, VoxelPooling
from bev2pr.geometry import BEVGrid
from bev2pr.vpr import BEV2PRNet
from helpers import SIZE, TINY_MODEL, TINY_VPR

SMALL_GRID = BEVGrid(x_max=4.0, x_min=-2.0, y_half=2.0, resolution=0.5)  # 12 × 8 cells
lift_module = importlib.import_module("bev2pr.bev.lift")  # bev2pr.bev.lift is also the function's name


def _frustum_case(seed: int, B: int = 3, D: int = 5, h: int = 3, w: int = 4, C: int = 6):
    """Random frustum points on a coarse lattice, some outside the grid or its heights, three depths of one pixel
    in one cell, and random depth weights and context."""
    gen = torch.Generator().manual_seed(seed)
    points = torch.randint(-12, 14, (B, D * h * w, 3), generator=gen).float() * 0.375
    points[..., 2] = torch.randint(-3, 4, (B, D * h * w), generator=gen).float()
    points[:, [0, h * w, 2 * h * w]] = torch.tensor([1.1, 0.2, 0.0])  # pixel 0 at depths 0, 1, 2: one cell
    prob = torch.rand(B, D, h, w, generator=gen).softmax(dim=1)
    context = torch.randn(B, C, h, w, generator=gen)
    return points, prob, context


def _straightforward(pool: VoxelPooling, points, prob, context):
    feats = prob.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)  # (B, D, h, w, C)
    return pool(points, feats.reshape(len(points), -1, feats.shape[-1]))


@pytest.mark.parametrize("sparse", [True, False], ids=["sparse", "gather"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pool_outer_matches_the_full_product(seed, sparse, monkeypatch):
    """``pool_outer`` = ``VoxelPooling.forward`` of the formed ``(B, D·h·w, C)`` product, atol 1e-5: without
    autograd (the sparse matrix, points of one cell on one pixel summed first) and with it (gather and
    ``index_add_``), gradients included."""
    if not sparse:
        monkeypatch.setattr(lift_module, "_use_sparse", lambda device: False)
    pool = VoxelPooling(SMALL_GRID, (-2.0, 2.0))
    points, prob, context = _frustum_case(seed)
    plans = pool.plan(points, prob.shape[-2:])
    assert not all(p.distinct for p in plans)  # the case exercises the summing of duplicates
    with torch.no_grad():
        ref = _straightforward(pool, points, prob, context)
        out = pool.pool_outer(plans, prob, context)
    assert ref.abs().sum() > 0 and torch.allclose(out, ref, atol=1e-5)

    g = torch.randn_like(ref)
    p1, c1 = prob.clone().requires_grad_(), context.clone().requires_grad_()
    p2, c2 = prob.clone().requires_grad_(), context.clone().requires_grad_()
    (_straightforward(pool, points, p1, c1) * g).sum().backward()
    out = pool.pool_outer(plans, p2, c2)
    (out * g).sum().backward()
    assert torch.allclose(out, ref, atol=1e-5)
    assert torch.allclose(p2.grad, p1.grad, atol=1e-5) and torch.allclose(c2.grad, c1.grad, atol=1e-5)


def _cameras(rows):
    _, *cams = example_inputs(True, 3, SIZE, seed=4)
    return [c[rows] for c in cams]  # rows may repeat a camera


@pytest.fixture(scope="module")
def stage1():
    torch.manual_seed(0)
    return CameraToBEV(**TINY_MODEL).eval()


@pytest.mark.parametrize("tap", ["splat", "bottleneck", "map"])
def test_fast_splat_matches_the_straightforward_splat(stage1, tap):
    """Every tap, on a batch that repeats one camera among others, the first call (a new camera) and the second
    (the cache), atol 1e-5; the cache never holds more than its size."""
    rows = torch.tensor([0, 1, 0, 2])
    image = torch.randint(0, 256, (len(rows), 3, SIZE[1], SIZE[0]), generator=torch.Generator().manual_seed(1),
                          dtype=torch.uint8)
    cams = _cameras(rows)
    stage1.__dict__.pop("_geometry_cache", None)
    with torch.no_grad():
        f11 = stage1.trunk.bottom(stage1.trunk.normalize(image))
        stage1.fast_splat = False
        try:
            ref = stage1.bev_features(f11, *cams, tap=tap)
        finally:
            del stage1.fast_splat
        first = stage1.bev_features(f11, *cams, tap=tap)
        again = stage1.bev_features(f11, *cams, tap=tap)
    assert ref.abs().sum() > 0
    assert torch.allclose(first, ref, atol=1e-5) and torch.equal(again, first)
    assert len(stage1._geometry_cache) == 3  # three distinct cameras
    stage1.GEOMETRY_CACHE_SIZE = 1
    try:
        with torch.no_grad():
            stage1.bev_features(f11[:1], *_cameras(torch.tensor([2])), tap=tap)
        assert len(stage1._geometry_cache) == 1
    finally:
        del stage1.GEOMETRY_CACHE_SIZE
    stage1.float()  # .to() and the like start the geometry afresh
    assert "_geometry_cache" not in stage1.__dict__


def test_stage1_training_step_matches_the_straightforward_splat():
    """Stage I trains through the splat: the logits and every parameter's gradient (train mode, autograd's
    gather path) as with the straightforward splat, atol 1e-5."""
    torch.manual_seed(0)
    fast = CameraToBEV(**TINY_MODEL).train()
    slow = CameraToBEV(**TINY_MODEL).train()
    slow.load_state_dict(fast.state_dict())
    slow.fast_splat = False
    image, *cams = example_inputs(True, 2, SIZE, seed=2)
    outs = []
    for model in (slow, fast):
        out = model(image, *cams)
        out.square().mean().backward()
        outs.append(out)
    assert torch.allclose(outs[1], outs[0], atol=1e-5)
    for (name, a), b in zip(slow.named_parameters(), fast.parameters()):
        assert (a.grad is None) == (b.grad is None), name
        if a.grad is not None:
            assert torch.allclose(b.grad, a.grad, atol=1e-5), name


def test_a_trace_keeps_the_geometry_of_its_inputs(stage1):
    """Tracing takes the straightforward splat: a traced model lifts the cameras it is given, not the ones it
    was traced with (a cached geometry would be baked in)."""

    class Splat(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, f11, *cams):
            return self.model.bev_features(f11, *cams, tap="splat")

    f11 = torch.rand(2, 112, SIZE[1] // 16, SIZE[0] // 16)
    with torch.no_grad():
        stage1.bev_features(f11, *_cameras(torch.tensor([0, 0])), tap="splat")  # in the cache
        # traced on one camera twice: a per-camera lookup would repeat row 0's geometry
        traced = torch.jit.trace(Splat(stage1), (f11, *_cameras(torch.tensor([0, 0]))), check_trace=False)
        other = _cameras(torch.tensor([2, 1]))
        assert torch.allclose(traced(f11, *other), stage1.bev_features(f11, *other, tap="splat"), atol=1e-5)


@pytest.mark.parametrize("train", [False, True], ids=["eval", "train"])
def test_two_stream_descriptors_match_the_straightforward_splat(stage1, train):
    """BEV2PRNet's three descriptors, from images and from its frozen features (the feature cache's path), in
    eval and in train mode, as with the straightforward splat, atol 1e-5."""
    torch.manual_seed(3)
    net = BEV2PRNet(stage1, **TINY_VPR).train(train)
    image, *cams = example_inputs(True, 3, SIZE, seed=5)
    with torch.no_grad():
        stage1.fast_splat = False
        try:
            ref = net(image, *cams)
        finally:
            del stage1.fast_splat
        frozen = net.frozen(image, *cams)
        outs = [net(image, *cams), net.from_frozen(frozen)]
    for out in outs:
        for a, b in zip(out, ref):
            assert torch.allclose(a, b, atol=1e-5)
