"""Faults a long ``vpr fit`` must survive: a SIGKILL mid-epoch, two fits on one feature cache, a full disk, a
truncated checkpoint."""
import errno
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from bev2pr.app.cli import main as cli_main
from helpers import _cli_args


def _bev2pr(args, cwd, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bev2pr", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


@pytest.mark.slow
def test_sigkill_mid_epoch_then_resume_ends_as_an_uninterrupted_run(tiny_root, vpr_data, stage1_ckpt, tmp_path):
    args = ["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, cache=tmp_path / "cache"),
            "--trainer.max_epochs=2", "--trainer.limit_train_batches=6"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    for folder in (whole, killed):
        folder.mkdir()
    proc = _bev2pr(args, whole)
    assert proc.wait(timeout=600) == 0, proc.stderr.read()[-3000:]
    last = killed / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt"
    # Slow each training step down so that the kill lands inside the second epoch, after last.ckpt of the first.
    env = {**os.environ, "BEV2PR_TEST_STEP_SLEEP": "0.5"}
    code = ("import os, sys, time, lightning as L\n"
            "step = L.LightningModule.on_train_batch_end\n"
            "def slow(self, *a):\n    time.sleep(float(os.environ['BEV2PR_TEST_STEP_SLEEP']))\n"
            "L.LightningModule.on_train_batch_end = slow\n"
            "from bev2pr.app.cli import main\nsys.exit(main(sys.argv[1:]))\n")
    proc = subprocess.Popen([sys.executable, "-c", code, *args], cwd=killed, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while not last.is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(1.2)  # two or three steps into epoch 1
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert torch.load(last, weights_only=True)["epoch"] == 0
    resumed = _bev2pr([*args, f"--ckpt_path={last}"], killed)
    assert resumed.wait(timeout=600) == 0, resumed.stderr.read()[-3000:]
    a = torch.load(whole / last.relative_to(killed), weights_only=True)
    b = torch.load(last, weights_only=True)
    assert a["epoch"] == b["epoch"] == 1
    for k in a["state_dict"]:
        assert torch.allclose(a["state_dict"][k].float(), b["state_dict"][k].float(), atol=1e-6), k
    score = [next(v["best_model_score"] for k, v in r["callbacks"].items() if "val/balanced/recall@1" in k)
             for r in (a, b)]
    assert float(score[0]) == pytest.approx(float(score[1]))
    assert not [p for p in (killed / "runs").rglob("*") if p.name.endswith((".part", ".tmp"))]


@pytest.mark.slow
def test_two_fits_on_one_feature_cache_build_it_once(tiny_root, vpr_data, stage1_ckpt, tmp_path):
    cache = tmp_path / "cache"
    args = ["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, cache=cache), "--trainer.max_epochs=1",
            "--trainer.limit_val_batches=0", "--trainer.enable_progress_bar=true"]
    procs = []
    for k in range(2):
        (tmp_path / f"run{k}").mkdir()
        procs.append(_bev2pr(args, tmp_path / f"run{k}"))
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    built = [o[1].count("caching frozen features") > 0 for o in outs]
    assert sorted(built) == [False, True], "exactly one of the two fits builds the cache"
    assert len(list((cache / "features").glob("frozen-*"))) == 1
    assert not [p for p in (cache / "features").iterdir() if "partial" in p.name]


def test_a_full_disk_during_the_cache_build_is_one_line_and_leaves_nothing(tiny_root, vpr_data, stage1_ckpt,
                                                                         tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    real = np.save

    def full(path, *a, **k):  # the cache's last array: the disk fills up at the end of a long build
        if str(path).endswith("filled.npy"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(np, "save", full)
    with pytest.raises(SystemExit) as stop:
        cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, cache=tmp_path / "cache"),
                  "--trainer.max_epochs=1", "--trainer.limit_val_batches=0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and err[-1].startswith("bev2pr vpr fit: No space left on device: ")
    features = tmp_path / "cache" / "features"
    left = [p.name for p in features.iterdir()] if features.exists() else []
    assert not left, f"a partial cache was left for a later run to trust: {left}"
    monkeypatch.setattr(np, "save", real)


def test_a_full_disk_during_a_checkpoint_save_leaves_no_checkpoint(tiny_root, vpr_data, stage1_ckpt, tmp_path,
                                                                   monkeypatch, capsys):
    import pathlib

    monkeypatch.chdir(tmp_path)
    real = pathlib.Path.write_bytes

    def full(self, data):  # half the checkpoint reaches the disk, then it is full
        if ".ckpt." in self.name and self.name.endswith(".part"):
            real(self, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, data)

    monkeypatch.setattr(pathlib.Path, "write_bytes", full)
    with pytest.raises(SystemExit) as stop:
        cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt), "--trainer.max_epochs=1"])
    monkeypatch.undo()
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and err[-1].startswith("bev2pr vpr fit: cannot write "), err[-1]
    assert err[-1].endswith(".ckpt: No space left on device")
    left = [p for p in tmp_path.rglob("*") if ".ckpt" in p.name]
    assert not left, f"a partial checkpoint was left for --ckpt_path to trust: {left}"


@pytest.mark.parametrize("option", ["ckpt_path", "stage1_checkpoint"])
def test_a_truncated_checkpoint_is_one_line_naming_the_file(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch,
                                                           capsys, option):
    monkeypatch.chdir(tmp_path)
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(stage1_ckpt.read_bytes()[:4096])
    args = _cli_args(tiny_root, vpr_data, stage1_ckpt)
    extra = [f"--ckpt_path={cut}"] if option == "ckpt_path" else [f"--model.stage1_checkpoint={cut}"]
    with pytest.raises(SystemExit) as stop:
        cli_main(["vpr", "test" if option == "ckpt_path" else "fit", *args, *extra, "--trainer.logger=false"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert f"{cut} is not a readable torch checkpoint" in line, line
