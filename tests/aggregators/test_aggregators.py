"""Each built-in aggregator against the contract and a hand computation of its formula."""
import itertools

import pytest
import torch
import torch.nn.functional as F

from bev2pr.aggregators import PAPER_640, ConvAP, GeM, MixVPR, NetVLAD, SPoC, create_aggregator, list_aggregators

SIX = ["convap", "eigenplaces", "gem", "mixvpr", "netvlad", "spoc"]



def test_six_builtins_listed():
    assert set(SIX) <= set(list_aggregators())


@pytest.mark.parametrize("name", SIX)
def test_contract_small(name):
    torch.manual_seed(0)
    kwargs = {"mixvpr": {"in_h": 3, "in_w": 5}, "netvlad": {"num_clusters": 4}}.get(name, {})
    agg = create_aggregator(name, in_channels=16, out_dim=32, **kwargs)
    x = torch.randn(3, 16, 3, 5, requires_grad=True)
    y = agg(x)
    assert y.shape == (3, 32) and agg.out_dim == 32
    assert torch.allclose(y.norm(dim=1), torch.ones(3), atol=1e-5)
    y.pow(3).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    grads = [p.grad for p in agg.parameters() if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    agg.eval()
    with torch.no_grad():
        assert torch.equal(agg(x), agg(x))


@pytest.mark.parametrize("name,channels", list(itertools.product(SIX, [320, 1280])))
def test_paper_640(name, channels):
    agg = create_aggregator(name, in_channels=channels, out_dim=640, **PAPER_640[name])
    y = agg(torch.randn(2, channels, 8, 22))
    assert y.shape == (2, 640)


def test_spoc_is_mean():
    x = torch.rand(2, 5, 3, 4)
    expected = x.mean(dim=(2, 3))
    expected = expected / expected.norm(dim=1, keepdim=True)
    assert torch.allclose(SPoC(5)(x), expected, atol=1e-6)


def test_gem_closed_form():
    x = torch.rand(2, 4, 3, 3) + 0.1
    agg = GeM(4, p=2.5, learn_p=False)
    ref = torch.stack([torch.stack([(xc.flatten() ** 2.5).mean() ** (1 / 2.5) for xc in xb]) for xb in x])
    ref = ref / ref.norm(dim=1, keepdim=True)
    assert torch.allclose(agg(x), ref, atol=1e-6)
    # p = 1 is average pooling; large p approaches max pooling.
    assert torch.allclose(GeM(4, p=1.0)(x), SPoC(4)(x), atol=1e-6)
    big = GeM(4, p=60.0)(x)
    mx = x.amax(dim=(2, 3))
    assert torch.allclose(big, mx / mx.norm(dim=1, keepdim=True), atol=2e-2)
    # Negative activations are clamped at eps before the power.
    assert torch.isfinite(GeM(4)(-x)).all()


def test_convap_explicit():
    torch.manual_seed(1)
    agg = ConvAP(6, out_channels=3, s1=2, s2=2)
    x = torch.randn(2, 6, 4, 6)
    w, b = agg.channel_pool.weight[:, :, 0, 0], agg.channel_pool.bias
    conv = torch.einsum("oc,bchw->bohw", w, x) + b[None, :, None, None]
    # adaptive pooling of 4x6 into 2x2 = mean over 2x3 blocks
    pooled = conv.reshape(2, 3, 2, 2, 2, 3).mean(dim=(3, 5))
    ref = pooled.flatten(1)
    ref = ref / ref.norm(dim=1, keepdim=True)
    assert torch.allclose(agg(x), ref, atol=1e-5)
    assert agg.out_dim == 12


def test_netvlad_loop_reference():
    torch.manual_seed(2)
    agg = NetVLAD(5, num_clusters=3)
    with torch.no_grad():
        agg.assign.bias.normal_()
    x = torch.randn(2, 5, 3, 4)
    out = agg(x)
    xs = F.normalize(x, dim=1).flatten(2)  # (B, D, N)
    rows = []
    for b in range(2):
        logits = torch.stack(
            [agg.assign.weight[r, :, 0, 0] @ xs[b] + agg.assign.bias[r] for r in range(3)]
        )  # (K, N)
        a = torch.softmax(logits, dim=0)
        v = []
        for r in range(3):
            res = sum(a[r, i] * (xs[b][:, i] - agg.centroids[r]) for i in range(xs.shape[2]))
            v.append(res / res.norm())
        v = torch.cat(v)
        rows.append(v / v.norm())
    assert torch.allclose(out, torch.stack(rows), atol=1e-5)


def test_netvlad_init_keeps_parameters():
    torch.manual_seed(3)
    agg = NetVLAD(8, num_clusters=4)
    params_before = [id(p) for p in agg.parameters()]
    opt = torch.optim.SGD(agg.parameters(), lr=0.1)
    old_centroids = agg.centroids.detach().clone()
    # Two 2x3 maps = 12 locations, fewer than the 50 000 sampled by default.
    feats = torch.randn(2, 8, 2, 3)
    agg.init_clusters(feats)
    assert [id(p) for p in agg.parameters()] == params_before
    assert any(p is agg.centroids for p in opt.param_groups[0]["params"])
    assert not torch.allclose(agg.centroids, old_centroids)
    # Assignment weights are alpha * unit centroids.
    w = agg.assign.weight[:, :, 0, 0]
    ratio = w / F.normalize(agg.centroids, dim=1)
    assert torch.allclose(ratio, ratio[0, 0].expand_as(ratio), rtol=1e-4)
    assert ratio[0, 0] > 0
    # An optimizer step still reaches the (same) parameters.
    agg(feats).sum().backward()
    before = agg.centroids.detach().clone()
    opt.step()
    assert not torch.equal(before, agg.centroids)
    with pytest.raises(ValueError, match="at least num_clusters"):
        NetVLAD(8, num_clusters=64).init_clusters(feats)


def test_mixvpr_zeroed_mixers_are_projections():
    torch.manual_seed(4)
    agg = MixVPR(6, in_h=2, in_w=3, out_channels=4, out_rows=2, mix_depth=2)
    with torch.no_grad():
        for block in agg.mix:
            block.mix[-1].weight.zero_()
            block.mix[-1].bias.zero_()
    x = torch.randn(2, 6, 2, 3)
    z = x.flatten(2).transpose(1, 2) @ agg.channel_proj.weight.T + agg.channel_proj.bias  # (B, N, 4)
    z = z.transpose(1, 2) @ agg.row_proj.weight.T + agg.row_proj.bias  # (B, 4, 2)
    ref = z.flatten(1)
    ref = ref / ref.norm(dim=1, keepdim=True)
    assert torch.allclose(agg(x), ref, atol=1e-5)


def test_mixvpr_size_from_first_input_then_strict():
    agg = MixVPR(4, out_channels=4, out_rows=2)
    assert agg(torch.randn(1, 4, 3, 3)).shape == (1, 8)
    with pytest.raises(ValueError, match="built for 3x3"):
        agg(torch.randn(1, 4, 4, 4))


def test_wrong_channels_clear_error():
    with pytest.raises(ValueError, match=r"\(B, 8, H, W\)"):
        SPoC(8)(torch.randn(1, 4, 2, 2))


def test_out_dim_mismatch_errors():
    with pytest.raises(ValueError, match="multiple of s1"):
        create_aggregator("convap", 8, out_dim=10)
    with pytest.raises(ValueError, match="multiple of out_rows"):
        create_aggregator("mixvpr", 8, out_dim=10)
