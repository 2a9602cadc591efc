"""The layout structural stream (MapLayout) and the fusion weight chosen on validation (FusionWeightSearch)."""
import cv2
import lightning as L
import numpy as np
import pytest
import torch

from bev2pr.app.cli import main as cli_main
from bev2pr.errors import Bev2prError
from bev2pr.eval import FusionWeightSearch, RecallAtK, RetrievalGroundTruth
from bev2pr.vpr import BEV2PRModule, BEV2PRNet
from bev2pr.vpr.layout import MapLayout
from helpers import _cli_args

LAYOUT = dict(descriptor_dim=48, structural_dim=12, bev_tap="map", structural_layout={"grid": 2, "hidden": 4},
              aggregator="convap", aggregator_kwargs={"s1": 1, "s2": 2})


def opencv_layout(maps: np.ndarray, grid: int) -> np.ndarray:
    """``(C, H, W)`` → area-resized to ``grid``², OpenCV's 3×3 Gaussian (σ 0.8), flattened, L2: the benchmark's
    untrained pooling of Stage I's maps."""
    cells = np.stack([cv2.GaussianBlur(cv2.resize(c, (grid, grid), interpolation=cv2.INTER_AREA), (3, 3), 0.8)
                      for c in maps.astype(np.float32)]).ravel()
    return cells / np.linalg.norm(cells)


@pytest.mark.parametrize("grid", [10, 5])
def test_map_layout_starts_as_opencvs_pooling_of_the_map(grid):
    torch.manual_seed(0)
    maps = torch.rand(2, 3, 50, 50)
    plain, learned = MapLayout(3, grid, hidden=0), MapLayout(3, grid, hidden=8).train()
    ref = np.stack([opencv_layout(m, grid) for m in maps.numpy()])
    assert np.allclose(plain(maps).numpy(), ref, atol=1e-5)
    assert np.allclose(learned(maps).detach().numpy(), ref, atol=1e-5)  # the residual starts at zero
    learned(maps).sum().backward()
    assert learned.residual[-1].weight.grad.abs().sum() > 0  # and learns from the first step


def test_map_layout_refuses_bad_options(stage1_ckpt):
    from bev2pr.vpr.checkpoint import load_stage1

    stage1, _ = load_stage1(str(stage1_ckpt))
    with pytest.raises(Bev2prError, match="needs bev_tap: map, got 'bottleneck'"):
        BEV2PRNet(stage1, **{**LAYOUT, "bev_tap": "bottleneck"})
    with pytest.raises(Bev2prError, match=r"gives a 12-d structural descriptor \(3 classes × 2 × 2 cells\): set "
                                          r"structural_dim: 12 \(got 16\)"):
        BEV2PRNet(stage1, **{**LAYOUT, "structural_dim": 16})
    with pytest.raises(Bev2prError, match="structural_layout takes grid, hidden, layers, sigma"):
        BEV2PRNet(stage1, **{**LAYOUT, "structural_layout": {"cells": 2}})
    with pytest.raises(Bev2prError, match="grid must be a positive integer"):
        MapLayout(3, 0)


def test_layout_stream_is_opencvs_pooling_of_stage1s_map_before_training(stage1_ckpt, vpr_data):
    from bev2pr.vpr.checkpoint import load_stage1

    stage1, _ = load_stage1(str(stage1_ckpt))
    b = torch.utils.data.default_collate([vpr_data.test_set[k] for k in range(2)])
    cams = [b[k] for k in ("intrinsics", "post_rot", "post_tran", "bev_from_camera")]
    net = BEV2PRNet(stage1, **LAYOUT).eval()
    with torch.no_grad():
        prob = stage1(b["image"], *cams).sigmoid()  # Stage I's own predicted map, 200 × 200
        out = net(b["image"], *cams)
    ref = np.stack([opencv_layout(p, 2) for p in prob.numpy()])
    assert np.allclose(out.structural.numpy(), ref, atol=1e-4)
    assert out.fused.shape == (2, 48) and out.visual.shape == (2, 36)


def _ground_truth(n_scenes=6, per_scene=4):
    """A VPR ground truth: sample i of every scene is the same place (positives across scenes)."""
    scene = np.repeat(np.arange(n_scenes), per_scene)
    place = np.tile(np.arange(per_scene), n_scenes)
    pos = np.array([(i, j) for i in range(len(scene)) for j in range(len(scene))
                    if place[i] == place[j] and scene[i] != scene[j]])
    condition = np.where(scene % 2 == 0, "day", "night")
    return RetrievalGroundTruth(scene=scene, split=np.zeros_like(scene), difficulty=np.full(len(scene), "none"),
                                positives=pos, condition=condition)


def test_fusion_weight_search_is_the_brute_force_best():
    gt = _ground_truth()
    g = torch.Generator().manual_seed(0)
    n = len(gt.scene)
    a = torch.nn.functional.normalize(torch.randn(n, 8, generator=g), dim=1)
    place = torch.as_tensor(np.tile(np.arange(4), 6))
    b = torch.nn.functional.normalize(torch.eye(4)[place] + 0.8 * torch.randn(n, 4, generator=g), dim=1)
    ids = torch.arange(n)
    weights = (0.0, 0.5, 1.0, 2.0, 8.0)
    search = FusionWeightSearch(gt, weights)
    search.update(a[:10], b[:10], ids[:10])
    search.update(a[10:], b[10:], ids[10:])
    found = search.compute()
    by_hand = {}
    for w in weights:
        fused = torch.cat([a, w * b], 1)
        fused = fused / fused.norm(dim=1, keepdim=True)
        metric = RecallAtK(gt)
        metric.update(fused, ids)
        by_hand[w] = float(metric.compute()["balanced/recall@1"])
    assert found["scores"] == pytest.approx(by_hand)
    best = max(by_hand.values())
    assert found["weight"] == min(w for w in weights if by_hand[w] == best)
    assert found["recall"]["balanced/recall@1"] == pytest.approx(best)
    assert by_hand[8.0] > by_hand[0.0]  # the second descriptor holds the places here
    with pytest.raises(Bev2prError, match="non-empty list of finite numbers ≥ 0"):
        FusionWeightSearch(gt, [-1.0])


def test_validated_fusion_sets_w_s_and_trains_neither_scalar(stage1_ckpt, vpr_data, tmp_path):
    module = BEV2PRModule(str(stage1_ckpt), **LAYOUT, fusion_weights=[0.0, 1.0, 3.0], pictures=0)
    assert not module.net.w_s.requires_grad and not module.net.w_v.requires_grad
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path, num_sanity_val_steps=0, max_epochs=1,
                        limit_train_batches=2)
    trainer.fit(module, datamodule=vpr_data)
    w = float(trainer.callback_metrics["val/fusion_weight"])
    assert w in (0.0, 1.0, 3.0) and module.net.w_s.item() == w and module.net.w_v.item() == 1.0
    # The logged validation recall is the chosen weight's fused descriptor, as test() then scores it.
    out = trainer.validate(module, datamodule=vpr_data, verbose=False)[0]
    module.val_fusion = None  # score the stored weight's fused descriptor, as a learned-fusion run does
    again = trainer.validate(module, datamodule=vpr_data, verbose=False)[0]
    assert out["val/recall@1"] == pytest.approx(again["val/recall@1"])


def test_cli_fit_with_the_layout_stream_and_validated_fusion(tiny_root, vpr_data, stage1_ckpt, tmp_path,
                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)
    cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, True), "--trainer.max_epochs=1",
              "--model.bev_tap=map", "--model.structural_dim=12", "--model.descriptor_dim=48",
              "--model.structural_layout={grid: 2, hidden: 4}", "--model.fusion_weights=[0.5, 2]"])
    ckpt = torch.load(tmp_path / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt",
                      weights_only=True)
    assert any(k.startswith("net.layout.residual.") for k in ckpt["state_dict"])
    assert float(ckpt["state_dict"]["net.w_s"]) in (0.5, 2.0)
    assert ckpt["hyper_parameters"]["structural_layout"] == {"grid": 2, "hidden": 4}


def test_fusion_gate_starts_as_the_papers_fusion_and_scales_the_visual_part(stage1_ckpt, vpr_data):
    """``fusion_gate``: at its start (zero weights) the fused descriptor is the paper's L2(concat(w_v·f_v, w_s·f_s));
    with weights set, the visual part is scaled by 2·sigmoid(a·f_v + b) of each image, computed here by numpy."""
    from bev2pr.vpr.checkpoint import load_stage1

    stage1, _ = load_stage1(str(stage1_ckpt))
    b = torch.utils.data.default_collate([vpr_data.test_set[k] for k in range(3)])
    cams = [b[k] for k in ("intrinsics", "post_rot", "post_tran", "bev_from_camera")]
    torch.manual_seed(0)
    net = BEV2PRNet(stage1, **LAYOUT, fusion_gate=True).eval()
    with torch.no_grad():
        net.w_s.fill_(1.5)
        out = net(b["image"], *cams)
        f_v, f_s = out.visual.numpy(), out.structural.numpy()
        paper = np.concatenate([f_v, 1.5 * f_s], axis=1)
        np.testing.assert_allclose(out.fused.numpy(), paper / np.linalg.norm(paper, axis=1, keepdims=True), atol=1e-6)
        a = torch.randn_like(net.fusion_gate.weight)
        net.fusion_gate.weight.copy_(a)
        net.fusion_gate.bias.fill_(-0.3)
        gated = net(b["image"], *cams).fused.numpy()
    g = 2.0 / (1.0 + np.exp(-(f_v @ a.numpy().T - 0.3)))  # (B, 1)
    want = np.concatenate([g * f_v, 1.5 * f_s], axis=1)
    np.testing.assert_allclose(gated, want / np.linalg.norm(want, axis=1, keepdims=True), atol=1e-5)
    assert not np.allclose(g, 1.0)
    with pytest.raises(Bev2prError, match="fusion_gate .* needs structural: true"):
        BEV2PRNet(stage1, **{**LAYOUT, "structural": False}, fusion_gate=True)
