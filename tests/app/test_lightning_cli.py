"""LightningCLI conventions hold for ``bev2pr bev|vpr``: ``-c`` is ``--config``, command-line options win over a
checkpoint's hyper-parameters (except those its weights fix), schedulers work, ``fast_dev_run`` runs."""
import json
import math

import pytest
import torch
import yaml

from bev2pr.app.cli import main as cli_main
from bev2pr.app.lightning_cli import config_files
from bev2pr.utils.schedule import LRSchedule
from helpers import ROOT, SIZE, _cli_args


def test_config_files_reads_both_spellings():
    argv = ["fit", "-c", "a.yaml", "--config", "b.yaml", "-c=c.yaml", "--config=d.yaml", "--model.k=[1]"]
    assert config_files(argv) == ["a.yaml", "b.yaml", "c.yaml", "d.yaml"]


def test_short_config_option_picks_the_data_class_and_names_the_run(tiny_root, vpr_data, stage1_ckpt, tmp_path,
                                                                     monkeypatch, capsys):
    # configs/kitti/eval.yaml names its DataModule by class_path: -c must switch on the subclass mode as --config.
    with pytest.raises(SystemExit) as stop:
        cli_main(["vpr", "test", "-c", str(ROOT / "configs/kitti/eval.yaml"), "--print_config"])
    assert stop.value.code in (0, None)
    assert "KITTIOdometryDataModule" in capsys.readouterr().out
    # The run folder is named after a config that names no logger, whichever spelling gave it.
    config = yaml.safe_load((ROOT / "configs/synthetic/vpr_convap_bev.yaml").read_text())
    del config["trainer"]["logger"]
    (tmp_path / "my_experiment.yaml").write_text(yaml.safe_dump(config))
    monkeypatch.chdir(tmp_path)
    args = _cli_args(tiny_root, vpr_data, stage1_ckpt)
    assert args[0] == "--config"
    cli_main(["vpr", "fit", "-c", "my_experiment.yaml", *args[2:], "--trainer.max_epochs=1",
              "--trainer.limit_val_batches=0", "--trainer.limit_train_batches=1"])
    run = tmp_path / "runs" / "my_experiment" / "version_0"
    assert (run / "config.yaml").is_file()
    # The run records the threads its seconds a step were measured on (issue 54).
    machine = json.loads((run / "machine.json").read_text())
    assert machine["torch_threads"] == torch.get_num_threads() and machine["torch"] == torch.__version__
    assert machine["cpus"] >= 1 and machine["torch_interop_threads"] == torch.get_num_interop_threads()


@pytest.fixture(scope="module")
def fitted(tiny_root, vpr_data, stage1_ckpt, tmp_path_factory):
    """A tiny Stage II run (one epoch, validated) and its last.ckpt, trained with ``k = [1, 5, 10]``."""
    folder = tmp_path_factory.mktemp("fitted")
    import os

    cwd = os.getcwd()
    os.chdir(folder)
    try:
        cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt), "--trainer.max_epochs=1",
                  "--model.k=[1, 5, 10]"])
    finally:
        os.chdir(cwd)
    return folder / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt"


def test_command_line_model_options_win_over_the_checkpoint(tiny_root, vpr_data, stage1_ckpt, fitted, tmp_path,
                                                             monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cli_main(["vpr", "test", *_cli_args(tiny_root, vpr_data, stage1_ckpt), "--trainer.logger=false",
              f"--ckpt_path={fitted}", "--model.k=[1, 5, 10, 25]", f"--model.feature_cache_dir={tmp_path / 'moved'}",
              "--data.load_images=false", f"--data.cache_dir={tmp_path / 'images'}"])
    out = capsys.readouterr().out
    assert "test/recall@25" in out and "test/recall@10" in out
    assert list((tmp_path / "moved").glob("frozen-*"))  # the cache went where the command line said


def test_a_structural_option_against_the_checkpoint_is_one_line(tiny_root, vpr_data, stage1_ckpt, fitted, tmp_path,
                                                               monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        cli_main(["vpr", "test", *_cli_args(tiny_root, vpr_data, stage1_ckpt), "--trainer.logger=false",
                  f"--ckpt_path={fitted}", "--model.descriptor_dim=64"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1] == (
        f"bev2pr vpr test: --model.descriptor_dim=64 differs from the checkpoint's descriptor_dim=48 ({fitted}): "
        "the weights fit that network; drop --model.descriptor_dim or give a checkpoint trained with it")


@pytest.mark.parametrize("name", ["constant", "cosine", "step", "linear"])
def test_schedule_factor_is_its_formula(name):
    s = LRSchedule(name, warmup_epochs=0.5, min_factor=0.1, step_epochs=2, gamma=0.5)
    per_epoch, total = 10, 60
    for step in range(total):
        if step < 5:
            want = (step + 1) / 5
        elif name == "constant":
            want = 1.0
        elif name == "step":
            want = 0.5 ** ((step - 5) // 20)
        else:
            t = (step - 5) / 55
            shape = (1 + math.cos(math.pi * t)) / 2 if name == "cosine" else 1 - t
            want = 0.1 + 0.9 * shape
        assert s.factor(step, per_epoch, total) == pytest.approx(want), step


def test_bad_schedule_names_the_choices():
    with pytest.raises(ValueError, match="lr_schedule.name must be one of constant, cosine, step, linear"):
        LRSchedule.from_options({"name": "onecycle"})
    with pytest.raises(ValueError, match=r"lr_schedule takes .*got \['warmup'\]"):
        LRSchedule.from_options({"name": "cosine", "warmup": 1})


def test_schedule_scales_both_parameter_groups_through_the_cli(tiny_root, vpr_data, stage1_ckpt, tmp_path,
                                                               monkeypatch, capsys):
    """``--model.lr_schedule`` runs (per optimiser step, ``lr`` and ``new_lr`` in their ratio, continued on
    resume); LightningCLI's own ``--optimizer`` / ``--lr_scheduler`` are not offered as dead options."""
    with pytest.raises(SystemExit):
        cli_main(["vpr", "fit", "--help"])
    help_text = capsys.readouterr().out
    assert "--lr_scheduler" not in help_text and "--optimizer" not in help_text and "lr_schedule" in help_text
    monkeypatch.chdir(tmp_path)
    args = [*_cli_args(tiny_root, vpr_data, stage1_ckpt), "--trainer.limit_val_batches=0",
            "--model.lr=1e-3", "--model.new_lr=1e-2",
            "--model.lr_schedule={name: cosine, warmup_epochs: 1, min_factor: 0.0}"]
    cli_main(["vpr", "fit", *args, "--trainer.max_epochs=2"])  # 2 steps an epoch (limit_train_batches=2)
    last = tmp_path / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt"
    ck = torch.load(last, weights_only=True)
    sched = ck["lr_schedulers"][0]
    assert sched["last_epoch"] == 4 and sched["lr_lambdas"][0]["steps_per_epoch"] == 2
    factor = LRSchedule("cosine", warmup_epochs=1).factor(4, 2, 4)
    lrs = [g["lr"] for g in ck["optimizer_states"][0]["param_groups"]]
    assert lrs == pytest.approx([1e-3 * factor, 1e-2 * factor])


def test_fast_dev_run_fits_both_stages(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bev = ["--config", str(ROOT / "configs/synthetic/bev_pretrain.yaml"), f"--data.dataroot={tiny_root}",
           f"--data.index_dir={vpr_data.index_dir}", f"--data.transform.size=[{SIZE[0]}, {SIZE[1]}]",
           "--data.num_workers=0", "--data.batch_size=2", "--data.cache_dir=null", "--model.context_channels=8",
           "--model.encoder_channels=[8, 8, 16]", "--model.pictures=2", "--trainer.fast_dev_run=true"]
    vpr = [*_cli_args(tiny_root, vpr_data, stage1_ckpt), "--trainer.fast_dev_run=true"]
    torch.use_deterministic_algorithms(False)
    try:
        for logger in ([], ["--trainer.logger=false"]):
            cli_main(["bev", "fit", *bev, *logger])
            assert torch.are_deterministic_algorithms_enabled()  # the configs' trainer.deterministic reaches torch
            torch.use_deterministic_algorithms(False)
            cli_main(["vpr", "fit", *vpr, *logger])
            assert torch.are_deterministic_algorithms_enabled()
    finally:
        torch.use_deterministic_algorithms(False)
    assert not (tmp_path / "runs").exists()  # fast_dev_run writes no run folder, checkpoint or picture


def test_validate_in_a_run_folder_keeps_the_fits_config(tiny_root, vpr_data, stage1_ckpt, fitted, monkeypatch):
    """``config.yaml`` records how the run was trained: a later ``vpr validate`` in the same folder saves its own
    config beside it (``config_validate.yaml``) and leaves the fit's, seed included, as it was."""
    import yaml

    run = fitted.parent.parent
    monkeypatch.chdir(run.parent.parent.parent)  # where the fit ran: runs/vpr_convap_bev/version_0 below it
    before = (run / "config.yaml").read_bytes(), (run / "machine.json").read_bytes()
    cli_main(["vpr", "validate", *_cli_args(tiny_root, vpr_data, stage1_ckpt), f"--ckpt_path={fitted}",
              "--trainer.logger.init_args.name=vpr_convap_bev", "--trainer.logger.init_args.version=0",
              "--seed_everything=123"])
    assert ((run / "config.yaml").read_bytes(), (run / "machine.json").read_bytes()) == before
    assert yaml.safe_load((run / "config_validate.yaml").read_text())["seed_everything"] == 123
