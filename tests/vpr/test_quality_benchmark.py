"""benchmarks/vpr_quality.py over several Stage I models: its aggregation by formula, and a run on the tiny town."""
import importlib.util
import json
import re
import sys
import warnings

import numpy as np
import pytest
import torch

from helpers import ROOT, SIZE, TINY_MODEL


@pytest.fixture(scope="module")
def quality():
    sys.path.insert(0, str(ROOT / "benchmarks"))  # as `python benchmarks/vpr_quality.py` puts it
    try:
        spec = importlib.util.spec_from_file_location("vpr_quality", ROOT / "benchmarks" / "vpr_quality.py")
        module = importlib.util.module_from_spec(spec)
        with warnings.catch_warnings():  # the suite imported huggingface_hub already, with HF_HUB_OFFLINE set
            warnings.filterwarnings("ignore", "huggingface_hub was imported before", RuntimeWarning)
            spec.loader.exec_module(module)
        yield module
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def test_spread_between_and_within_stage1_models_by_formula(quality):
    whole = [[40.0, 44.0, 42.0], [50.0, 52.0, 57.0]]  # Stage I j, Stage II seed i
    runs = [[{"recall@1": v, "hard/recall@1": v / 2} for v in per] for per in whole]
    out = quality.summarise(runs)["recall@1"]
    flat = np.array(whole).ravel()
    assert out["mean"] == pytest.approx(flat.mean()) and out["std"] == pytest.approx(flat.std())
    assert out["between"] == pytest.approx(np.std([42.0, 53.0]))  # of the per-Stage-I means
    assert out["within"] == pytest.approx((np.std(whole[0]) + np.std(whole[1])) / 2)
    assert quality.summarise(runs)["hard/recall@1"]["mean"] == pytest.approx(flat.mean() / 2)
    plus = [[{"recall@1": v + d} for v, d in zip(per, (1, 2, 3))] for per in whole]
    assert quality.pair_deltas(runs, plus, "recall@1") == [1, 2, 3, 1, 2, 3]


@pytest.mark.slow
def test_two_stage1_models_on_the_tiny_town(quality, tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch, capsys):
    from bev2pr.bev import BEVPretrainModule
    from bev2pr.data import RasterConfig

    torch.manual_seed(1)  # a second, other Stage I
    other = BEVPretrainModule(RasterConfig().grid(vpr_data.index.config.ahead_m), **TINY_MODEL, pictures=0,
                              trunk="efficientnet_lite0")
    second = tmp_path / "second.ckpt"
    torch.save({**torch.load(stage1_ckpt, weights_only=True), "state_dict": other.state_dict()}, second)
    out = tmp_path / "quality.json"
    monkeypatch.setattr(sys, "argv", [
        "vpr_quality.py", "--stage1", str(stage1_ckpt), str(second), "--dataroot", str(tiny_root),
        "--index", str(vpr_data.index_dir), "--cache", str(tmp_path / "cache"), "--size", f"{SIZE[0]}x{SIZE[1]}",
        "--val-fraction", "0", "--epochs", "1", "--seeds", "3", "--batch", "2", "--aggregator-kwargs",
        '{"s1": 1, "s2": 2}', "--json", str(out)])
    quality.main()
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert [len(per) for per in res["results"]["t4-4"]] == [1, 1] and len(res["stage1_references"]) == 2
    whole = [[r["recall@1"] for r in per] for per in res["results"]["t4-4"]]  # (the tiny town has no difficulties)
    between = float(np.std([np.mean(w) for w in whole]))
    line = re.findall(r"std between Stage I / within one \(whole R@1\): ([\d.]+) / ([\d.]+);", printed)
    assert len(line) == 2 and float(line[1][0]) == pytest.approx(between, abs=0.05) and float(line[1][1]) == 0.0
    deltas = [b["recall@1"] - a["recall@1"] for wo, wi in zip(res["results"]["t4-2"], res["results"]["t4-4"])
              for a, b in zip(wo, wi)]
    assert f"whole R@1: mean {np.mean(deltas):+.1f} ± {np.std(deltas):.1f}; per run {deltas[0]:+.1f} {deltas[1]:+.1f}" \
        in printed
    pooled = [next(iter(r.values()))["recall@1"] for r in res["stage1_references"]]  # issue 42's target a
    gain = np.mean([r["recall@1"] - pooled[j] for j, per in enumerate(res["results"]["t4-4"]) for r in per])
    assert (f"target a, ④ − its Stage I's untrained pooling ≥ +3 whole / +3 hard on the mean, ≥ 0 in every run: "
            f"{gain:+.1f} / ") in printed and "Stage I 1:" in printed
