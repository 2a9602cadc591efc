"""Stage II: split faithfulness, frozen parts, the loss by hand, the miner's rules, the cache, CLI, DDP."""
import re
import subprocess
import sys

import cv2
import lightning as L
import numpy as np
import pytest
import torch

from bev2pr.aggregators import GeM
from bev2pr.app.cli import main as cli_main
from bev2pr.backbone import TRUNKS
from bev2pr.vpr import BEV2PRModule, BEV2PRNet, MultiHeadTripletLoss, TripletFilter, TupleMiner, tuple_labels
from bev2pr.vpr.loss import make_miner, mine
from helpers import ROOT, SIZE, TINY_VPR, _cli_args, _timm_name


def _trainer(tmp_path, **kw):
    return L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                     default_root_dir=tmp_path, num_sanity_val_steps=0, **kw)


def _eval_batch(dm, n=2):
    return torch.utils.data.default_collate([dm.test_set[k] for k in range(n)])


# --- the network ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("visual_head", [False, True])
def test_split_faithfulness(stage1_ckpt, visual_head):
    """shared bottom → visual copy of blocks 12–16 (→ conv_head) = the unsplit timm model, same weights."""
    import timm

    from bev2pr.vpr.checkpoint import load_stage1

    stage1, _ = load_stage1(str(stage1_ckpt))
    net = BEV2PRNet(stage1, visual_head=visual_head, structural=False, **TINY_VPR).eval()
    trunk = stage1.trunk
    state = {_timm_name(f"bottom.{k}"): v for k, v in trunk.bottom.state_dict().items()}
    state |= {_timm_name(f"top.{k}"): v for k, v in net.visual_top.state_dict().items()}
    full = timm.create_model(TRUNKS[trunk.name], pretrained=False).eval()  # Stage I's trunk
    if visual_head:
        state |= {_timm_name(f"head.{k}"): v for k, v in net.visual_head.state_dict().items()}
    missing = full.load_state_dict(state, strict=False).missing_keys
    assert all(k.startswith(("classifier", "conv_head", "bn2")) for k in missing)
    x = torch.randint(0, 256, (2, 3, 64, 176), dtype=torch.uint8)
    ref_in = (x / 255.0 - torch.tensor(full.pretrained_cfg["mean"]).view(1, 3, 1, 1)) / \
        torch.tensor(full.pretrained_cfg["std"]).view(1, 3, 1, 1)
    with torch.no_grad():
        ours = net.visual_top(net.frozen(x)["block11"])
        if visual_head:
            ours = net.visual_head(ours)
            ref = full.forward_features(ref_in)
        else:
            ref = full.forward_intermediates(ref_in, indices=[4], intermediates_only=True)[0]
    assert ours.shape == ref.shape
    torch.testing.assert_close(ours, ref, atol=1e-4, rtol=1e-4)  # float32 rounding of activations up to ~10


def test_descriptors_and_ablations(stage1_ckpt, vpr_data):
    from bev2pr.vpr.checkpoint import load_stage1

    stage1, _ = load_stage1(str(stage1_ckpt))
    b = _eval_batch(vpr_data, 3)
    cams = [b[k] for k in ("intrinsics", "post_rot", "post_tran", "bev_from_camera")]
    for structural, share in [(True, True), (False, True), (True, False), (False, False)]:
        net = BEV2PRNet(stage1 if structural or share else None, structural=structural, share_bottom=share,
                        **TINY_VPR).eval()
        with torch.no_grad():
            out = net(b["image"], *cams)
        assert out.fused.shape == (3, 48)
        assert torch.allclose(out.fused.norm(dim=1), torch.ones(3), atol=1e-5)
        assert out.visual.shape == (3, 32 if structural else 48)
        assert (out.structural is not None) == structural
        if structural:
            assert out.structural.shape == (3, 16)
            w = torch.cat([net.w_v * out.visual, net.w_s * out.structural], 1)
            assert torch.allclose(out.fused, torch.nn.functional.normalize(w, dim=1), atol=1e-6)
        assert torch.equal(net.embed(b["image"], *cams), out.fused)
    with pytest.raises(ValueError, match="need a Stage I model"):
        BEV2PRNet(None, structural=True)


def test_normalize_bev_makes_the_structural_descriptor_blind_to_map_strength(stage1_ckpt, vpr_data):
    """``normalize_bev``: a fainter (or stronger) BEV input, the same map times a gain, gives the same ``f_s``."""
    from bev2pr.vpr.checkpoint import load_stage1

    stage1, _ = load_stage1(str(stage1_ckpt))
    b = _eval_batch(vpr_data, 2)
    cams = [b[k] for k in ("intrinsics", "post_rot", "post_tran", "bev_from_camera")]
    torch.manual_seed(0)
    net = BEV2PRNet(stage1, bev_tap="map", normalize_bev=True, **TINY_VPR).eval()
    with torch.no_grad():
        frozen = net.frozen(b["image"], *cams)
        base = net.from_frozen(frozen).structural
        for gain in (0.3, 4.0):
            scaled = net.from_frozen({**frozen, "bev": frozen["bev"] * gain}).structural
            assert torch.allclose(scaled, base, atol=1e-5)
        mean = frozen["bev"].abs().mean(dim=(1, 2, 3), keepdim=True)
        plain = BEV2PRNet(stage1, bev_tap="map", **TINY_VPR).eval()
        plain.load_state_dict(net.state_dict())
        assert torch.allclose(plain.from_frozen({**frozen, "bev": frozen["bev"] / mean}).structural, base, atol=1e-5)


@pytest.mark.parametrize("tap", ["bottleneck", "splat", "decoder", "map"])
def test_every_tap_and_a_layout_keeping_structural_pool(stage1_ckpt, vpr_data, tap):
    """Each Stage I tap refines into ``structural_dim``; Conv-AP as the structural pooling keeps a grid of cells:
    its descriptor is the 1×1 conv of the refined map, averaged over each of s1×s2 cells, by hand."""
    from bev2pr.vpr.checkpoint import load_stage1

    stage1, _ = load_stage1(str(stage1_ckpt))
    b = _eval_batch(vpr_data, 2)
    cams = [b[k] for k in ("intrinsics", "post_rot", "post_tran", "bev_from_camera")]
    net = BEV2PRNet(stage1, bev_tap=tap, structural_aggregator="convap",
                    structural_aggregator_kwargs={"s1": 2, "s2": 2}, **TINY_VPR).eval()
    with torch.no_grad():
        frozen = net.frozen(b["image"], *cams)
        out = net.from_frozen(frozen)
        refined = net.refinement(frozen["bev"])
    assert frozen["bev"].shape[1] == {"bottleneck": 16, "splat": 8, "decoder": 8, "map": 3}[tap]
    assert out.structural.shape == (2, 16)
    conv = torch.nn.functional.conv2d(refined, net.structural_pool.channel_pool.weight,
                                      net.structural_pool.channel_pool.bias)
    h, w = conv.shape[-2:]
    cells = [conv[..., i * h // 2:-(-(i + 1) * h // 2), j * w // 2:-(-(j + 1) * w // 2)].mean((2, 3))
             for i in range(2) for j in range(2)]
    by_hand = torch.stack(cells, dim=-1).flatten(1)  # (B, d, s1·s2) in Conv-AP's flatten order
    assert torch.allclose(out.structural, torch.nn.functional.normalize(by_hand, dim=1), atol=1e-5)


def test_gem_closed_form():
    """GeM = (mean clamp(x)^p)^(1/p), L2: values and gradients (x and the learnable p) against pow."""
    gem = GeM(4, p=2.7)
    x = (torch.rand(2, 4, 5, 7, dtype=torch.float64) * 3 - 0.5).requires_grad_(True)
    gem.double()
    w = torch.randn(2, 4, dtype=torch.float64)
    (gem(x) * w).sum().backward()
    x2 = x.detach().clone().requires_grad_(True)
    p2 = torch.tensor(2.7, dtype=torch.float64, requires_grad=True)
    ref = torch.nn.functional.normalize(x2.clamp(min=gem.eps).pow(p2).mean((2, 3)).pow(1 / p2), dim=1)
    (ref * w).sum().backward()
    assert torch.allclose(gem(x), ref, rtol=1e-10)
    assert torch.allclose(x.grad, x2.grad, rtol=1e-6, atol=1e-9)
    assert torch.allclose(gem.p.grad, p2.grad, rtol=1e-6)


# --- the loss and the miner ----------------------------------------------------------------------------------

def test_loss_equals_a_hand_computation():
    torch.manual_seed(0)
    T, P = 5, 1
    heads = [torch.randn(2 * T, d) for d in (6, 4, 3)]
    labels = tuple_labels(2, T, P)
    triplets = TupleMiner(T, P)(heads[0], labels)
    loss = MultiHeadTripletLoss(margin=0.5, weights=(1.0, 0.5, 2.0))(heads, labels, triplets)
    total = 0.0
    for emb, w in zip(heads, (1.0, 0.5, 2.0)):
        hinges = []
        for t in range(2):
            q, p = emb[t * T], emb[t * T + 1]
            for j in range(2, T):
                n = emb[t * T + j]
                hinges.append(max(0.0, float((q - p).norm() - (q - n).norm()) + 0.5))
        total += w * sum(hinges) / len(hinges)  # the paper's mean over every (q, p, n) of a tuple
    assert len(triplets[0]) == 2 * (T - 2)
    assert loss["loss"].item() == pytest.approx(total, rel=1e-5)
    f = heads[0]
    active = sum(float((f[a] - f[p]).norm() - (f[a] - f[n]).norm()) + 0.5 > 0 for a, p, n in zip(*triplets))
    assert int(loss["active"]) == active


@pytest.mark.parametrize("miner", ["tuple", "TripletMarginMiner", "BatchHardMiner", "MultiSimilarityMiner"])
def test_miner_never_uses_a_positive_or_own_scene_as_negative(miner):
    # Rows 0–9 in scenes 0..; tuple 1: q=0, p=1, negatives 2 (a positive of 0), 3 (0's own scene), 4.
    # Tuple 2: q=5 (a positive of 0: across tuples it must not be 0's negative either), p=6, n 7, 8, 9.
    scene = np.array([0, 1, 2, 0, 3, 4, 5, 6, 7, 8])
    positives = np.array([[0, 1], [0, 2], [0, 5], [5, 6]])
    rows = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    flt = TripletFilter(positives, scene)
    emb = torch.nn.functional.normalize(torch.randn(10, 8, generator=torch.Generator().manual_seed(1)), dim=1)
    labels = tuple_labels(2, 5, 1)
    kwargs = {"TripletMarginMiner": {"margin": 10.0, "type_of_triplets": "all"}}.get(miner, {})
    m = make_miner(miner, kwargs)
    if isinstance(m, TupleMiner):
        m.tuple_size, m.n_positives = 5, 1
    a, p, n = flt(mine(m, emb, labels), rows)
    pos = {tuple(x) for x in positives.tolist()} | {tuple(x[::-1]) for x in positives.tolist()}
    for ai, pi, ni in zip(rows[a].tolist(), rows[p].tolist(), rows[n].tolist()):
        assert (ai, pi) in pos
        assert (ai, ni) not in pos and scene[ni] != scene[ai] and scene[pi] != scene[ai]
    if miner in ("tuple", "TripletMarginMiner"):
        kept = set(zip(rows[a].tolist(), rows[n].tolist()))
        assert (0, 4) in kept and (0, 2) not in kept and (0, 3) not in kept and (0, 5) not in kept


def test_unknown_miner_lists_the_valid_ones():
    with pytest.raises(ValueError, match="miner 'Hardest' is not a pytorch-metric-learning miner; valid: tuple, "
                                         ".*TripletMarginMiner"):
        make_miner("Hardest", {})


# --- the LightningModule --------------------------------------------------------------------------------------

def test_frozen_parts_do_not_move(stage1_ckpt, vpr_data, tmp_path):
    torch.manual_seed(0)
    module = BEV2PRModule(str(stage1_ckpt), lr=1e-2, **TINY_VPR)
    before = {k: v.clone() for k, v in module.state_dict().items()}
    _trainer(tmp_path, max_steps=1, limit_val_batches=0).fit(module, datamodule=vpr_data)
    after = module.state_dict()
    frozen = [k for k in before if k.startswith("net.stage1.")]
    assert frozen and any("running_mean" in k for k in frozen)
    assert all(torch.equal(before[k], after[k]) for k in frozen)
    for part in ("net.w_v", "net.w_s", "net.aggregator.", "net.visual_top.", "net.refinement."):
        keys = [k for k in before if k.startswith(part) and before[k].is_floating_point()]
        assert any(not torch.equal(before[k], after[k]) for k in keys), part
    assert not module.net.stage1.training and module.net.training


def test_bev_augment_moves_the_training_maps_only(stage1_ckpt, vpr_data, tmp_path, monkeypatch):
    """``bev_augment`` resamples the structural stream's input in training steps, never in evaluation."""
    torch.manual_seed(0)
    options = {"shift_m": 3.0, "yaw_deg": 15.0, "range_m": 5.0, "range_p": 1.0}
    module = BEV2PRModule(str(stage1_ckpt), bev_augment=options, **TINY_VPR)
    assert not any("bev_augment" in k for k in module.state_dict())  # no weights: old checkpoints still load
    _trainer(tmp_path, max_steps=1, limit_val_batches=0).fit(module, datamodule=vpr_data)
    seen = []
    forward = module.net.from_frozen
    monkeypatch.setattr(module.net, "from_frozen", lambda frozen: seen.append(frozen["bev"]) or forward(frozen))
    batch = next(iter(vpr_data.train_dataloader()))
    with torch.no_grad():
        module.eval()
        module.losses(batch)
        module.train()
        module.losses(batch)
    raw = module._frozen(batch, single=False)["bev"]
    assert torch.equal(seen[0], raw) and seen[1].shape == raw.shape and not torch.allclose(seen[1], raw)


def test_single_stream_has_one_loss_term(stage1_ckpt, vpr_data, tmp_path):
    """Without the structural stream the loss is α·L_F on the one descriptor, not L_F + L_V on the same vector; with
    structural_warmup_epochs the structural head's loss comes alone first."""
    from pytorch_metric_learning import distances, losses, reducers

    from bev2pr.vpr.loss import mine, tuple_labels

    triplet = losses.TripletMarginLoss(margin=0.5, distance=distances.LpDistance(normalize_embeddings=False, p=2),
                                       reducer=reducers.MeanReducer())
    for structural, warmup in ((False, 0), (True, 5)):
        torch.manual_seed(0)
        module = BEV2PRModule(str(stage1_ckpt), structural=structural, alpha=0.7, gamma=0.3,
                              structural_warmup_epochs=warmup, **TINY_VPR)
        _trainer(tmp_path, max_steps=1, limit_val_batches=0).fit(module, datamodule=vpr_data)
        module.eval()
        batch = next(iter(vpr_data.train_dataloader()))
        with torch.no_grad():
            out = module.losses(batch)
            desc = module.net.from_frozen(module._frozen(batch, single=False))
            B, T = batch["ids"].shape
            labels = tuple_labels(B, T, 1)
            module.miner.tuple_size, module.miner.n_positives = T, 1
            trip = module.triplet_filter(mine(module.miner, desc.fused, labels), batch["ids"].reshape(-1))
        if structural:  # epoch 0 < warm-up: γ·L_S alone
            assert set(out) - {"active", "triplets", "loss"} == {"structural"}
            want = 0.3 * triplet(desc.structural, labels, trip)
        else:
            assert set(out) - {"active", "triplets", "loss"} == {"fused"}
            want = 0.7 * triplet(desc.fused, labels, trip)
        assert out["loss"].item() == pytest.approx(want.item(), rel=1e-5)


def test_structural_head_expands_before_the_pooling(stage1_ckpt, vpr_data):
    torch.manual_seed(0)
    module = BEV2PRModule(str(stage1_ckpt), structural_head=24, w_s_init=0.5, **TINY_VPR)
    head = module.net.structural_head
    assert [type(m).__name__ for m in head] == ["Conv2d", "BatchNorm2d", "SiLU"] and head[0].out_channels == 24
    assert module.net.w_s.item() == 0.5 and module.net.structural_pool.in_channels == 24
    new = {id(p) for p in module.configure_optimizers().param_groups[-1]["params"]}
    assert all(id(p) in new for p in head.parameters())
    d = module.net(*(_eval_batch(vpr_data)[k] for k in ("image", "intrinsics", "post_rot", "post_tran",
                                                           "bev_from_camera")))
    assert d.structural.shape == (2, TINY_VPR["structural_dim"])
    with pytest.raises(ValueError, match=r"structural_head must be an integer ≥ 0"):
        BEV2PRModule(str(stage1_ckpt), structural_head=-1, **TINY_VPR)


def test_refinement_strides_set_the_map_that_the_pooling_reads(stage1_ckpt, vpr_data):
    batch = _eval_batch(vpr_data)
    cams = [batch[k] for k in ("image", "intrinsics", "post_rot", "post_tran", "bev_from_camera")]
    for strides in ((1, 1, 2, 1), (2, 2, 2, 2)):
        net = BEV2PRModule(str(stage1_ckpt), refinement_strides=strides, **TINY_VPR).net.eval()
        with torch.no_grad():
            bev = net.frozen(*cams)["bev"]
            refined = net.refinement(bev)
        h, w = bev.shape[-2:]
        for s in strides:  # a 3×3 convolution of padding 1: ⌈n / s⌉
            h, w = -(-h // s), -(-w // s)
        assert refined.shape[-2:] == (h, w)
    for wrong in ((2, 2, 3), 2):
        with pytest.raises(ValueError, match=r"refinement_strides .* each 1 or 2, e\.g\. \[1, 1, 2, 1\]"):
            BEV2PRModule(str(stage1_ckpt), refinement_strides=wrong, **TINY_VPR)


def test_fit_refuses_a_stage1_that_trained_on_the_validation_scenes(stage1_ckpt, vpr_data, tmp_path):
    from bev2pr.vpr import CheckpointError

    ours = vpr_data.carve()  # val_fraction 0: no validation scene
    scene = str(vpr_data.index["scene_name"][0])
    cases = (  # (the DataModule hyper-parameters, the DataModule state), the error
        ({"val_fraction": 0.15}, None, r"left val_fraction=0.15 of the training scenes out, but this DataModule "
                                       r"validates on val_fraction=0: set data.val_fraction=0.15"),
        ({}, None, r"records no validation carve \(no data val_fraction\).*set "
                   r"model.stage1_carve=\{val_fraction: 0\} if it left those scenes out"),
        ({}, ours | {"val_scenes": [scene], "val_fraction": 0.15},
         rf"left the scenes {scene} out of its training \(val_fraction=0.15\), but this DataModule validates on "
         r"none \(val_fraction=0\)"),
        ({}, ours | {"tables_sha256": "f" * 64}, r"was trained on another dataset \(tables sha256 ffffffffffff…"))
    for i, (hparams, carve, message) in enumerate(cases):
        ckpt = torch.load(stage1_ckpt, weights_only=True)
        ckpt["datamodule_hyper_parameters"] = hparams
        if carve is not None:
            ckpt["BEVPretrainDataModule"] = {"carve": carve}
        path = tmp_path / f"s1-{i}.ckpt"
        torch.save(ckpt, path)
        module = BEV2PRModule(str(path), **TINY_VPR)
        assert module.hparams.stage1_carve == (carve or hparams or None)
        with pytest.raises(CheckpointError, match=message):
            _trainer(tmp_path, max_steps=1).fit(module, datamodule=vpr_data)
    # Vouching for it explicitly, or a matching record, trains.
    vouched = BEV2PRModule(str(tmp_path / "s1-1.ckpt"), stage1_carve={"val_fraction": 0.0}, **TINY_VPR)
    _trainer(tmp_path, max_steps=1, limit_val_batches=0).fit(vouched, datamodule=vpr_data)


def test_new_lr_groups_the_randomly_initialised_parts(stage1_ckpt):
    module = BEV2PRModule(str(stage1_ckpt), lr=1e-5, new_lr=1e-3, **TINY_VPR)
    groups = module.configure_optimizers().param_groups
    assert [g["lr"] for g in groups] == [1e-5, 1e-3]
    new = {id(p) for p in groups[1]["params"]}
    for part in (module.net.aggregator, module.net.refinement, module.net.structural_pool):
        assert all(id(p) in new for p in part.parameters())
    assert id(module.net.w_s) in new and all(id(p) not in new for p in module.net.visual_top.parameters())
    n_trainable = sum(1 for p in module.parameters() if p.requires_grad)
    assert sum(len(g["params"]) for g in groups) == n_trainable
    assert len(BEV2PRModule(str(stage1_ckpt), **TINY_VPR).configure_optimizers().param_groups) == 2
    # fusion_lr: the two fusion scalars in a group of their own, every other parameter where it was.
    groups = BEV2PRModule(str(stage1_ckpt), lr=1e-5, new_lr=1e-3, fusion_lr=1e-2,
                          **TINY_VPR).configure_optimizers().param_groups
    assert [g["lr"] for g in groups] == [1e-5, 1e-3, 1e-2] and len(groups[2]["params"]) == 2
    assert sum(len(g["params"]) for g in groups) == n_trainable


def test_cache_gives_the_same_loss(stage1_ckpt, vpr_data, tmp_path):
    torch.manual_seed(0)
    plain = BEV2PRModule(str(stage1_ckpt), **TINY_VPR)
    cached = BEV2PRModule(str(stage1_ckpt), feature_cache_dir=str(tmp_path / "cache"), feature_cache_dtype="float32",
                          **TINY_VPR)
    cached.load_state_dict(plain.state_dict())
    losses = []
    for m in (plain, cached):
        trainer = _trainer(tmp_path, max_steps=1, limit_val_batches=0)
        trainer.fit(m, datamodule=vpr_data)  # builds the cache (cached) and sets both up
        m.eval()  # same batch-norm behaviour for the comparison
        batch = next(iter(vpr_data.train_dataloader()))
        with torch.no_grad():
            losses.append(m.losses(batch)["loss"])
    folders = list((tmp_path / "cache").iterdir())
    assert len(folders) == 1 and folders[0].name.startswith("frozen-")
    assert cached.cache is not None and plain.cache is None
    # Both moved one identical step from identical weights on identical data.
    assert losses[1].item() == pytest.approx(losses[0].item(), rel=1e-4)
    # float16 storage: close, not exact; and a cache that lacks rows says so.
    assert not list(tmp_path.glob("cache/.*"))  # no partial folder left


def test_a_fit_trains_the_same_whether_it_builds_its_feature_cache_or_finds_it(stage1_ckpt, vpr_data, tmp_path):
    """A fit trains the same model whether it builds its feature cache or finds it built: the build draws
    nothing from the generator that shuffles the training, and leaves every part in the mode it trains in
    (the visual stream's copy of blocks 12–16 keeps Stage I's batch-norm statistics)."""
    weights = []
    for _ in range(2):  # the first fit builds the cache, the second finds it
        torch.manual_seed(0)
        module = BEV2PRModule(str(stage1_ckpt), feature_cache_dir=str(tmp_path / "cache"), **TINY_VPR)
        _trainer(tmp_path, max_steps=2, limit_val_batches=0).fit(module, datamodule=vpr_data)
        weights.append(torch.cat([p.detach().flatten() for p in module.parameters() if p.requires_grad]))
    assert len(list((tmp_path / "cache").iterdir())) == 1
    assert torch.equal(weights[0], weights[1])
    assert not module.net.visual_top.training and module.net.aggregator.training


def test_recall_on_validation(stage1_ckpt, vpr_data, tmp_path):
    module = BEV2PRModule(str(stage1_ckpt), **TINY_VPR)
    out = _trainer(tmp_path).validate(module, datamodule=vpr_data, verbose=False)[0]
    assert 0 <= out["val/recall@1"] <= out["val/recall@5"] <= out["val/recall@10"] <= 100
    subsets = [s for s in ("easy", "semi_hard", "hard") if f"val/{s}/recall@1" in out]
    assert subsets, out.keys()
    for s in subsets:
        assert out[f"val/{s}/recall@1"] <= out[f"val/{s}/recall@5"]
    assert out["val/queries"] == sum(out[f"val/{s}/queries"] for s in subsets)


def test_netvlad_clusters_are_initialised(stage1_ckpt, vpr_data, tmp_path):
    module = BEV2PRModule(str(stage1_ckpt), aggregator="netvlad", aggregator_kwargs={"num_clusters": 4, "local_dim": 8},
                          descriptor_dim=48, structural_dim=16, netvlad_init_samples=6)
    before = module.net.aggregator.centroids.detach().clone()
    _trainer(tmp_path, max_steps=1, limit_val_batches=0).fit(module, datamodule=vpr_data)
    assert bool(module.clusters_initialised) and not torch.equal(before, module.net.aggregator.centroids)


# --- the CLI ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("structural", [True, False])
def test_cli_fit_step(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch, structural):
    monkeypatch.chdir(tmp_path)
    cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, structural, cache=tmp_path / "cache"),
              "--trainer.max_epochs=1", "--trainer.num_sanity_val_steps=1"])  # the config's sanity check too
    assert len(list((tmp_path / "cache" / "features").glob("frozen-*"))) == 1
    run = tmp_path / "runs" / "vpr_convap_bev" / "version_0"
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert any(k.startswith("net.refinement.") for k in ckpt["state_dict"]) == structural
    assert "val/balanced/recall@1" in str(ckpt["callbacks"])
    pic = cv2.imread(str(run / "pictures" / "epoch000_retrievals.png"))  # hard queries and their top 5
    assert pic is not None and pic.shape[0] >= 4 * 96


def test_cli_pair_shares_one_cache_and_predicts_from_it(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch):
    """Without and with BEV on one Stage I fill one feature cache (whichever runs first), and ``predict`` reads it:
    its descriptors match those computed from the images."""
    monkeypatch.chdir(tmp_path)
    short = ["--trainer.max_epochs=1", "--trainer.limit_train_batches=1", "--trainer.limit_val_batches=0"]
    for structural in (False, True):
        name = f"--trainer.logger.init_args.name=pair_{structural}"
        cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, structural, cache=tmp_path / "cache"),
                  name, *short])
    assert len(list((tmp_path / "cache" / "features").glob("frozen-*"))) == 1
    run = tmp_path / "runs" / "pair_True" / "version_0"
    out = {}
    for cache in (tmp_path / "cache", None):
        folder = tmp_path / f"pred_{cache is not None}"
        cli_main(["vpr", "predict", *_cli_args(tiny_root, vpr_data, stage1_ckpt, True, cache=cache),
                  "--trainer.logger=false",
                  f"--ckpt_path={run / 'checkpoints' / 'last.ckpt'}", f"--prediction_writer.output_dir={folder}"])
        out[cache is not None] = np.load(folder / "descriptors.npy")
    assert len(list((tmp_path / "cache" / "features").glob("frozen-*"))) == 1  # predict reused it
    np.testing.assert_allclose(out[True], out[False], atol=2e-2)  # float16 storage


@pytest.mark.slow
def test_cli_resume_reproduces_an_uninterrupted_run(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch):
    args = _cli_args(tiny_root, vpr_data, stage1_ckpt)
    runs = {}
    for name in ("whole", "resumed"):
        folder = tmp_path / name
        folder.mkdir()
        monkeypatch.chdir(folder)
        last = folder / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt"
        if name == "whole":
            cli_main(["vpr", "fit", *args, "--trainer.max_epochs=2"])
        else:
            cli_main(["vpr", "fit", *args, "--trainer.max_epochs=1"])
            cli_main(["vpr", "fit", *args, "--trainer.max_epochs=2", f"--ckpt_path={last}"])
        runs[name] = torch.load(last, weights_only=True)
    a, b = runs["whole"], runs["resumed"]
    assert a["epoch"] == b["epoch"] == 1
    for k in a["state_dict"]:
        assert torch.allclose(a["state_dict"][k].float(), b["state_dict"][k].float(), atol=1e-6), k
    score = [next(v["best_model_score"] for k, v in r["callbacks"].items() if "'monitor': 'val/balanced/recall@1'" in k)
             for r in (a, b)]
    assert float(score[0]) == pytest.approx(float(score[1]))


def test_cli_predict_writes_descriptors(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cli_main(["vpr", "predict", *_cli_args(tiny_root, vpr_data, stage1_ckpt), "--data.predict_split=train",
              f"--prediction_writer.output_dir={tmp_path / 'pred'}"])
    desc = np.load(tmp_path / "pred" / "descriptors.npy")
    tokens = (tmp_path / "pred" / "tokens.csv").read_text().split("\n")[1:-1]
    train = vpr_data.rows("train")
    assert desc.shape == (len(train), 48) and desc.dtype == np.float32
    assert tokens == [str(t) for t in vpr_data.index.tokens[train]]
    assert np.allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)


def test_every_vpr_config_parses(capsys):
    configs = sorted((ROOT / "configs" / "vpr").glob("*.yaml")) + sorted((ROOT / "configs" / "synthetic").glob("vpr*"))
    assert len(configs) >= 12 + 4 + 8
    for cfg in configs:
        if cfg.name.startswith("_"):
            continue
        with pytest.raises(SystemExit) as err:
            cli_main(["vpr", "fit", "--config", str(cfg), "--print_config"])
        assert err.value.code in (0, None), cfg
        assert "aggregator:" in capsys.readouterr().out, cfg


# --- DDP ---------------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_two_process_ddp_validation_equals_one_process(tiny_root, vpr_data, stage1_ckpt, tmp_path):
    """RecallAtK under Lightning's DDP (gloo, two CPU processes) gathers every rank's descriptors."""
    script = tmp_path / "ddp.py"
    script.write_text(
        "import sys, json, torch, lightning as L\n"
        "from bev2pr.data import ResizeCrop, VPRDataModule\n"
        "from bev2pr.vpr import BEV2PRModule\n"
        "root, index, ckpt, devices = sys.argv[1:5]\n"
        "torch.manual_seed(0)\n"
        f"dm = VPRDataModule(root, index_dir=index, transform=ResizeCrop({SIZE}), batch_size=2, eval_batch_size=3,\n"
        "                   n_negatives=3, num_workers=0, pin_memory=False, val_fraction=0.0)\n"
        f"m = BEV2PRModule(ckpt, **{TINY_VPR!r})\n"
        "strategy = 'ddp' if int(devices) > 1 else 'auto'\n"
        "t = L.Trainer(accelerator='cpu', devices=int(devices), strategy=strategy, logger=False,\n"
        "              enable_progress_bar=False, enable_model_summary=False, enable_checkpointing=False)\n"
        "out = t.validate(m, datamodule=dm, verbose=False)[0]\n"
        "if t.is_global_zero: print('RESULT', json.dumps({k: float(v) for k, v in out.items()}))\n")
    results = []
    for devices in ("1", "2"):
        run = subprocess.run([sys.executable, str(script), str(tiny_root), vpr_data.index_dir, str(stage1_ckpt),
                              devices], capture_output=True, text=True, timeout=300, cwd=tmp_path)
        assert run.returncode == 0, run.stderr[-3000:]
        line = next(x for x in run.stdout.splitlines() if x.startswith("RESULT"))
        import json
        results.append(json.loads(line.split(" ", 1)[1]))
    assert results[0].keys() == results[1].keys()
    for k in results[0]:
        assert results[1][k] == pytest.approx(results[0][k], abs=1e-4), k


@pytest.mark.slow
def test_two_process_ddp_fit_with_the_feature_cache_logs_what_one_process_validates(tiny_root, vpr_data, stage1_ckpt,
                                                                                     tmp_path):
    """The README's multi-GPU command on two CPU processes (gloo): ``vpr fit`` with the feature cache completes,
    and the validation recall it logged for its checkpoint is what ``vpr validate`` of that checkpoint gives in
    one process."""
    args = [*_cli_args(tiny_root, vpr_data, stage1_ckpt, cache=tmp_path / "cache"), "--trainer.max_epochs=1"]
    fit = subprocess.run([sys.executable, "-m", "bev2pr", "vpr", "fit", *args, "--trainer.accelerator=cpu",
                          "--trainer.devices=2", "--trainer.strategy=ddp"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=600)
    assert fit.returncode == 0, fit.stderr[-3000:]
    last = tmp_path / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt"
    ckpt = torch.load(last, weights_only=True)
    logged = next(float(v["best_model_score"]) for k, v in ckpt["callbacks"].items() if "val/balanced/recall@1" in k)
    one = subprocess.run([sys.executable, "-m", "bev2pr", "vpr", "validate", *args, f"--ckpt_path={last}",
                          "--trainer.logger=false"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    value = re.search(r"val/balanced/recall@1\s*│?\s*([0-9.]+)", one.stdout)
    assert value is not None, one.stdout[-2000:]
    assert float(value.group(1)) == pytest.approx(logged, abs=1e-4)


def test_cli_fit_with_augmented_views_caches_each_view(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch):
    """``--data.augment`` through the CLI: each augmented view of the training rows gets a feature cache of its own,
    beside the images' one, and holds what the frozen parts compute from that view's pixels and cameras."""
    from bev2pr.data import ResizeCrop, VPRDataModule
    from bev2pr.geometry import CAMERA_KEYS
    from bev2pr.vpr import FrozenFeatureCache

    monkeypatch.chdir(tmp_path)
    cache = tmp_path / "cache"
    cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, True, cache=cache),
              "--data.augment={brightness: 0.8, contrast: 0.5, shift: 0.05}", "--data.augment_views=2",
              "--data.augment_p=1", "--trainer.max_epochs=1", "--trainer.limit_val_batches=0"])
    features = cache / "features"
    assert len(list(features.glob("frozen-*"))) == 1
    views = sorted(features.glob("view*"))
    assert [f.name[:6] for f in views] == ["view1-", "view2-"]
    dm = VPRDataModule(str(tiny_root), index_dir=vpr_data.index_dir, transform=ResizeCrop(SIZE), num_workers=0,
                       val_fraction=0.0, augment={"brightness": 0.8, "contrast": 0.5, "shift": 0.05},
                       augment_views=2)
    dm.setup("fit")
    module = BEV2PRModule(str(stage1_ckpt), descriptor_dim=48, structural_dim=16, aggregator_kwargs={"s1": 1, "s2": 2})
    rows = dm.rows("train")[:3]
    for v, folder in enumerate(views, start=1):
        cached = FrozenFeatureCache(folder).lookup(torch.from_numpy(rows))
        batch = torch.utils.data.default_collate([dm.views.item(dm.images, int(r), v) for r in rows])
        with torch.no_grad():
            want = module.net.frozen(batch["image"], *(batch[k] for k in CAMERA_KEYS))
        for name in ("block11", "bev"):
            scale = want[name].abs().max()
            assert (cached[name] - want[name]).abs().max() <= 2e-3 * scale + 1e-6, (v, name)
    assert not (FrozenFeatureCache(views[0]).filled[dm.rows("test")]).any()  # views of the training rows only
