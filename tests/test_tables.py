"""``make table3`` / ``table4`` / ``table5`` (issue 43): every row of the paper's Tables 3, 4 and 5 on the synthetic
recipe. Each test takes the ``bev2pr`` commands ``make -n`` prints for its table, with the runs in a temporary folder
(``TABLES``, ``DEMO``), and runs them on the tiny town for a training step: only the data's paths, the Stage I
model's size, the batch and the number of steps are changed. So no row's config can rot untrained."""
import shutil

import numpy as np
import pytest
import torch
import yaml

from bev2pr.app.cli import main as cli_main
from bev2pr.app.report import load_run, load_runs, summary_table
from helpers import ROOT, TINY_MODEL, bev2pr_commands, make_n

STAGE1_SEED = 31


@pytest.fixture(scope="module")
def folders(tmp_path_factory, stage1_ckpt):
    """``DEMO`` with make demo's Stage I (the tiny one) where the tables read it, an empty ``TABLES``, and the
    checkout's configs where make's relative paths find them."""
    base = tmp_path_factory.mktemp("tables")
    (base / "configs").symlink_to(ROOT / "configs")
    ckpt = base / "demo" / "bev_synthetic" / f"version_{STAGE1_SEED}" / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    shutil.copy(stage1_ckpt, ckpt)
    return base


def _table_commands(table: int, base) -> list[list[str]]:
    """The commands of ``make -n table<N>`` that write into ``TABLES`` (make demo's own steps left out), one Stage
    II seed."""
    cmds = bev2pr_commands(make_n(f"table{table}", f"TABLES={base / 'tables'}", f"DEMO={base / 'demo'}",
                                  "TABLE_SEEDS=41"))
    return [c for c in cmds if c[0] == "report" or any(str(base / "tables") in a for a in c if "save_dir" in a)]


def _tiny(cmd: list[str], tiny_root, vpr_data, base) -> list[str]:
    """``cmd`` on the tiny town: its data and caches, a step, no validation (the tiny Stage I carved none)."""
    data = [f"--data.dataroot={tiny_root}", f"--data.index_dir={vpr_data.index_dir}",
            f"--data.cache_dir={base / 'cache'}", "--data.val_fraction=0", "--data.num_workers=0",
            "--data.batch_size=2"]
    if cmd[0] == "bev":
        depth = TINY_MODEL["depth"]
        data += [f"--model.context_channels={TINY_MODEL['context_channels']}",
                 f"--model.encoder_channels={list(TINY_MODEL['encoder_channels'])}",
                 f"--model.depth={{start: {depth.start}, stop: {depth.stop}, step: {depth.step}}}"]
    else:
        data += ["--data.n_negatives=3", f"--model.feature_cache_dir={base / 'features'}"]
    if cmd[1] == "fit":
        data += ["--trainer.max_epochs=1", "--trainer.limit_train_batches=1", "--trainer.limit_val_batches=0",
                 "--trainer.num_sanity_val_steps=0", "--trainer.enable_model_summary=false", "--model.pictures=0"]
    else:  # no validation wrote best.ckpt: predict from last.ckpt
        cmd = [a.replace("/best.ckpt", "/last.ckpt") for a in cmd]
    return [*cmd, *data, "--trainer.enable_progress_bar=false"]


def _run_table(table: int, tiny_root, vpr_data, base, monkeypatch, predict=(), extra=(), skip=()) -> list[list[str]]:
    """Every fit of the table but those of the rows in ``skip``, and the predicts of the rows in ``predict``: a
    predict costs as much as a fit here, and only the report needs them. ``extra``: more options for each command."""
    monkeypatch.chdir(base)
    cmds = _table_commands(table, base)
    for cmd in cmds:
        name = next((a.split("=", 1)[1] for a in cmd if a.startswith("--trainer.logger.init_args.name=")), "")
        if name not in skip and (cmd[1] == "fit" or (cmd[1] == "predict" and name in predict)):
            cli_main([*_tiny(cmd, tiny_root, vpr_data, base), *extra])
    return cmds


def _rows(cmds: list[list[str]]) -> list[str]:
    return [a.split("=", 1)[1] for c in cmds if c[:2] == ["vpr", "fit"] for a in c
            if a.startswith("--trainer.logger.init_args.name=")]


def _fitted(base, row: str) -> dict:
    run = base / "tables" / row / "version_41"
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 1, row
    return yaml.safe_load((run / "config.yaml").read_text())["model"]


@pytest.mark.slow
def test_table3_trains_every_aggregator_without_and_with_bev(tiny_root, vpr_data, folders, monkeypatch):
    """Table 3: the six aggregators, each without BEV (on the frozen Stage I bottom) and with BEV, from their
    configs/vpr/ rows under the synthetic layer; MixVPR built for the 4 × 11 map; NetVLAD's 8 × 64 projected to
    the visual stream's 340 dims."""
    cmds = _run_table(3, tiny_root, vpr_data, folders, monkeypatch, predict=("table3_netvlad_bev", "table3_mixvpr"))
    rows = _rows(cmds)
    aggregators = ("spoc", "netvlad", "gem", "convap", "eigenplaces", "mixvpr")
    assert sorted(rows) == sorted(f"table3_{a}{s}" for a in aggregators for s in ("", "_bev"))
    for row in rows:
        fit = next(c for c in cmds if c[:2] == ["vpr", "fit"] and f"--trainer.logger.init_args.name={row}" in c)
        configs = [fit[i + 1] for i, a in enumerate(fit) if a == "--config"]
        assert configs[:2] == [f"configs/vpr/{row}.yaml", "configs/synthetic/table.yaml"]
        model = _fitted(folders, row)
        assert model["share_bottom"] is True and model["train_visual_bottom"] is False  # the Stage I bottom
        assert model["structural"] is row.endswith("_bev") and model["lr"] == 1e-4 and model["bev_tap"] == "map"
        assert (model["aggregator_kwargs"] == {"in_h": 4, "in_w": 11, "out_rows": 4}) is ("mixvpr" in row)
    assert len([c for c in cmds if c[:2] == ["vpr", "predict"]]) == len(rows)
    for row in ("table3_netvlad_bev", "table3_mixvpr"):
        desc = np.load(folders / "tables" / row / "version_41" / "predictions" / "descriptors.npy")
        assert desc.shape[1] == 640 and np.isfinite(desc).all(), row


@pytest.mark.slow
def test_table4_trains_the_four_bottoms_and_reports_them_as_rows(tiny_root, vpr_data, folders, monkeypatch):
    """Table 4: ① and ③ with their own trunk from ImageNet (Stage I's Lite0, the lite0 extra's file), ② and ④
    Table 3's Conv-AP runs; the report keeps the four apart and pairs ③ with ①, ④ with ②."""
    rows = ("table4_1", "table3_convap", "table4_3", "table3_convap_bev")
    cmds = _run_table(4, tiny_root, vpr_data, folders, monkeypatch, predict=rows)
    assert _rows(cmds) == list(rows)
    for row, shared in (("table4_1", False), ("table4_3", False)):
        model = _fitted(folders, row)
        assert model["share_bottom"] is shared and model["visual_weights"] == "imagenet"
        assert model["train_visual_bottom"] is True
        hp = torch.load(folders / "tables" / row / "version_41" / "checkpoints" / "last.ckpt",
                        weights_only=True)["hyper_parameters"]
        assert (hp["visual_trunk"] or hp["stage1_hparams"]["trunk"]) == "efficientnet_lite0"
    report = next(c for c in cmds if c[0] == "report")
    runs = load_runs([a for a in report[1:report.index("--stage1")]])
    assert [r.row for r in runs] == ["Conv-AP w/o BEV, own trunk", "Conv-AP w/o BEV", "Conv-AP w/ BEV, two trunks",
                                     "Conv-AP w/ BEV"]
    table = summary_table(runs)
    assert "Δ Conv-AP, own trunks (w/ − w/o BEV)" in table and "| Δ Conv-AP (w/ − w/o BEV) |" in table


@pytest.mark.slow
def test_table5_trains_stage1_on_each_class_subset(tiny_root, vpr_data, folders, monkeypatch):
    """Table 5: a Stage I model per class subset (`--model.classes`), each Stage II row on its own with 100
    structural dimensions per class; ① is Table 4's ①, ⑧ Table 3's Conv-AP with BEV."""
    # Half the configs' image size: each of the six Stage I models fills a feature cache of its own. Rows ① and ⑧
    # are Table 4's and Table 3's runs, trained by their tests.
    cmds = _run_table(5, tiny_root, vpr_data, folders, monkeypatch, predict=("table5_2",),
                      extra=["--data.transform.size=[176, 64]"], skip=("table4_1", "table3_convap_bev"))
    stage1 = {a.split("=", 1)[1]: c for c in cmds if c[:2] == ["bev", "fit"] for a in c
              if a.startswith("--trainer.logger.init_args.name=")}
    subsets = {"div": ["lane_divider"], "pc": ["ped_crossing"], "bound": ["lane_boundary"],
               "div_pc": ["lane_divider", "ped_crossing"], "div_bound": ["lane_divider", "lane_boundary"],
               "pc_bound": ["ped_crossing", "lane_boundary"]}
    assert sorted(stage1) == sorted(f"bev_synthetic_{k}" for k in subsets)
    for k, classes in subsets.items():
        run = folders / "tables" / f"bev_synthetic_{k}" / f"version_{STAGE1_SEED}"
        assert yaml.safe_load((run / "config.yaml").read_text())["model"]["classes"] == classes
    rows = [r for r in _rows(cmds) if r.startswith("table5_")]
    assert rows == [f"table5_{i}" for i in range(2, 8)]  # ① and ⑧ are the other tables' runs
    for i, k in zip(range(2, 8), subsets):
        model = _fitted(folders, f"table5_{i}")
        assert model["structural_dim"] == 100 * len(subsets[k])
        assert model["stage1_checkpoint"].endswith(f"bev_synthetic_{k}/version_{STAGE1_SEED}/checkpoints/last.ckpt")
    report = next(c for c in cmds if c[0] == "report")
    runs = report[1:report.index("--stage1")]
    assert runs[0].endswith("table4_1/version_41") and runs[-1].endswith("table3_convap_bev/version_41")
    assert [r.rsplit("/", 2)[1] for r in runs[1:-1]] == rows
    stage1 = report[report.index("--stage1") + 1:report.index("--out")]  # each pooling a reference
    assert [p.rsplit("/", 2)[1] for p in stage1] == ["bev_synthetic"] + [f"bev_synthetic_{k}" for k in subsets]
    assert load_run(runs[1]).row == "Conv-AP w/ BEV, lane divider"  # the report names the row by its Stage I


def test_make_n_prints_every_table(tmp_path):
    """`make -n table3 table4 table5` prints their commands: 12 + 2 + 6 rows of Stage II (Table 4 and 5 share the
    rest) for 3 seeds, 1 for Table 5, and 6 Stage I models."""
    cmds = bev2pr_commands(make_n("table3", "table4", "table5", f"TABLES={tmp_path}/t", f"DEMO={tmp_path}/d"))
    fits = [c for c in cmds if c[:2] == ["vpr", "fit"]]
    assert len(fits) == 12 * 3 + 2 * 3 + 6
    assert len([c for c in cmds if c[:2] == ["bev", "fit"]]) == 1 + 6  # make demo's Stage I, the class subsets
    assert len([c for c in cmds if c[0] == "report"]) == 3
    assert all((ROOT / c[c.index("--config") + 1]).is_file() for c in fits)


def _resolved(capsys, configs: list[str]) -> dict:
    with pytest.raises(SystemExit):
        cli_main(["vpr", "fit", *(a for c in configs for a in ("--config", str(ROOT / "configs" / c))),
                  "--print_config"])
    cfg = yaml.safe_load(capsys.readouterr().out)
    cfg["trainer"].pop("logger")
    if not cfg["model"]["structural"]:  # the structural stream's options do nothing without it
        for k in ("structural_dim", "structural_layout"):
            cfg["model"].pop(k)
    return {k: cfg[k] for k in ("seed_everything", "trainer", "model", "data")}


@pytest.mark.parametrize("row, layers, synthetic", [
    ("vpr/table4_2.yaml", [], "vpr_convap"), ("vpr/table4_4.yaml", [], "vpr_convap_bev"),
    ("vpr/table3_convap.yaml", ["synthetic/table_stage1_bottom.yaml"], "vpr_convap"),
    ("vpr/table3_convap_bev.yaml", [], "vpr_convap_bev")])
def test_the_layer_gives_make_demos_recipe(capsys, row, layers, synthetic):
    """configs/synthetic/table.yaml over the paper's Conv-AP rows resolves to make demo's own configs, option for
    option: the tables train on the recipe the README's headline measured."""
    assert _resolved(capsys, [row, "synthetic/table.yaml", *layers]) == \
        _resolved(capsys, [f"synthetic/{synthetic}.yaml"])
