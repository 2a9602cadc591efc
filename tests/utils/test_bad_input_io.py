"""Bad input to the safe writes (bev2pr.utils.io): output folders that are not bev2pr's, and interruptions.

Bad input, the contract (tests/conftest.py): every class of it gets one clear error and leaves the user's
files as they were. Each case goes through the real CLI or the public API and asserts on the message and on
what is left on disk. Every new command adds its cases to the test_bad_input_*.py of its area.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from bev2pr.app.cli import main as cli_main
from bev2pr.synth import generate_world
from bev2pr.utils.io import OUTPUT_MARKER, PARTIAL_MARKER, clean_leftovers
from helpers import SMALL, VERSION, listing, run_cli, unprivileged

# --- output folders ------------------------------------------------------------------------------------

@pytest.fixture
def foreign(tmp_path) -> Path:
    """A folder of the user's own files."""
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("keep me")
    (d / "sub").mkdir()
    return d


@pytest.mark.parametrize("command", ["synth", "index"])
@pytest.mark.parametrize("overwrite", [False, True])
def test_foreign_folder_is_never_replaced(command, overwrite, foreign, tiny_root, capsys):
    args = ["synth", "--out", str(foreign), "--scenes", "1", "--frames", "2", "--no-progress"] if command == "synth" \
        else ["index", "--dataroot", str(tiny_root), "--out", str(foreign)]
    msg = run_cli(args + (["--overwrite"] if overwrite else []), capsys)
    assert f"is not an output of `bev2pr {command}`" in msg and "notes.txt" in msg
    assert listing(foreign) == ["notes.txt", "sub"] and (foreign / "notes.txt").read_text() == "keep me"
    assert listing(foreign.parent) == ["mine"]


def test_current_directory_and_ancestors_are_refused(tmp_path, monkeypatch, capsys):
    work = tmp_path / "project" / "src"
    work.mkdir(parents=True)
    (work / "code.py").write_text("x = 1")
    monkeypatch.chdir(work)
    for out in (".", "..", str(tmp_path)):
        msg = run_cli(["synth", "--out", out, "--overwrite", "--scenes", "1", "--no-progress"], capsys)
        assert "current directory or one of its parents" in msg
    assert (work / "code.py").read_text() == "x = 1"


def test_file_symlink_and_other_commands_output_are_refused(tmp_path, tiny_root, capsys):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert "is a file" in run_cli(["synth", "--out", str(a_file), "--no-progress"], capsys)
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "link"
    link.symlink_to(real)
    assert "symbolic link" in run_cli(["synth", "--out", str(link), "--no-progress"], capsys)
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    assert "symbolic link" in run_cli(["synth", "--out", str(dangling), "--no-progress"], capsys)
    assert link.is_symlink() and dangling.is_symlink() and listing(real) == []
    # A dataroot is the output of synth, not of index: index never writes over it.
    msg = run_cli(["index", "--dataroot", str(tiny_root), "--out", str(tiny_root), "--overwrite"], capsys)
    assert "is an output of `bev2pr synth`, not of `bev2pr index`" in msg
    assert (tiny_root / VERSION / "scene.json").is_file()


def test_overwrite_replaces_only_what_it_wrote(tmp_path, capsys):
    out = generate_world(tmp_path / "w", SMALL, progress=False, workers=1)
    assert "pass --overwrite" in run_cli(["synth", "--out", str(out), "--scenes", "1", "--no-progress"], capsys)
    (out / "my_cache").mkdir()
    msg = run_cli(["synth", "--out", str(out), "--overwrite", "--scenes", "1", "--no-progress"], capsys)
    assert "also holds my_cache/, which bev2pr did not write" in msg
    assert (out / "my_cache").is_dir()


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_output_folders_follow_the_umask(umask, tmp_path, tiny_root):
    old = os.umask(umask)
    try:
        world = generate_world(tmp_path / "w", SMALL, progress=False, workers=1)
        index_dir = tmp_path / "idx"
        assert cli_main(["index", "--dataroot", str(tiny_root), "--out", str(index_dir)]) == 0
    finally:
        os.umask(old)
    for folder in (world, world / VERSION, world / "samples" / "CAM_FRONT", index_dir):
        assert folder.stat().st_mode & 0o777 == 0o777 & ~umask, folder
    for f in (world / VERSION / "scene.json", index_dir / "samples.csv", world / OUTPUT_MARKER):
        assert f.stat().st_mode & 0o777 == 0o666 & ~umask, f


def test_read_only_parent(tmp_path):
    """Run as an ordinary user would (:func:`helpers.unprivileged`)."""
    prefix = unprivileged([])
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        out = subprocess.run([*prefix, sys.executable, "-m", "bev2pr", "synth", "--out", str(ro / "w"),
                              "--scenes", "1", "--frames", "2", "--no-progress"], capture_output=True, text=True,
                             timeout=120)
    finally:
        ro.chmod(0o755)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert f"its folder {ro} does not let bev2pr create entries (Permission denied)" in out.stderr
    assert listing(ro) == []


def test_preview_file_is_not_overwritten(tmp_path, capsys):
    png = tmp_path / "mine.png"
    png.write_bytes(b"my picture")
    assert "pass --overwrite" in run_cli(["synth", "--preview", str(png)], capsys)
    assert png.read_bytes() == b"my picture"
    assert "must name a .png" in run_cli(["synth", "--preview", str(tmp_path / "x.jpg")], capsys)
    dangling = tmp_path / "link.png"
    dangling.symlink_to(tmp_path / "nowhere.png")
    assert "is a symbolic link" in run_cli(["synth", "--preview", str(dangling), "--overwrite"], capsys)
    assert dangling.is_symlink()


def test_an_image_suffix_cv2_cannot_write_is_one_error(tmp_path):
    """cv2.imencode raises for an unknown suffix (it does not return False): one Bev2prError, nothing written."""
    import numpy as np

    from bev2pr.errors import Bev2prError
    from bev2pr.utils.io import write_image_atomic

    for name in ("pic.txt", "pic"):
        with pytest.raises(Bev2prError, match=rf"cannot write .*{name}: cv2 cannot encode an image of shape "
                                              rf"\(4, 4, 3\) as (.txt|a file without a suffix); give a .png"):
            write_image_atomic(tmp_path / name, np.zeros((4, 4, 3), np.uint8), strict=True)
    assert listing(tmp_path) == []


def test_out_below_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    msg = run_cli(["synth", "--out", str(tmp_path / "afile" / "w"), "--no-progress"], capsys)
    assert f"{tmp_path / 'afile'} is a file, so no folder can be made below it" in msg


# --- interruptions -------------------------------------------------------------------------------------

SYNTH_ARGS = ["--scenes", "4", "--frames", "20", "--image-size", "320x180", "--workers", "2", "--no-progress"]


def _default_signals() -> None:
    # A suite started in the background (`make test &`) hands its children SIGINT ignored, and one under nohup
    # SIGHUP ignored; the command rightly keeps an ignored signal ignored. The tests send them as a terminal
    # would, to a command started in the foreground.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def _start_synth(out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "bev2pr", "synth", "--out", str(out), *SYNTH_ARGS, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, preexec_fn=_default_signals)


def _wait_for_images(parent: Path, name: str, proc: subprocess.Popen, timeout: float = 120.0) -> Path:
    """The partial folder of a running synth, once it holds a rendered image."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for p in parent.glob(f".{name}.partial-*"):
            if any((p / "samples" / "CAM_FRONT").glob("*.jpg")):
                return p
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError("synth produced no image in time")


@pytest.mark.parametrize("sig,to_group,rc", [(signal.SIGTERM, False, 143), (signal.SIGTERM, True, 143),
                                             (signal.SIGINT, False, 130), (signal.SIGINT, True, 130),
                                             (signal.SIGHUP, False, 129)])
def test_signals_leave_nothing_behind(sig, to_group, rc, tmp_path):
    proc = _start_synth(tmp_path / "w")
    _wait_for_images(tmp_path, "w", proc)
    (os.killpg if to_group else os.kill)(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == rc, err
    assert "Traceback" not in err
    said = "interrupted" if sig == signal.SIGINT else f"stopped by {signal.Signals(sig).name}"
    assert f"bev2pr synth: {said}; nothing half-written was left behind" in err
    assert listing(tmp_path) == []


def test_sigterm_during_overwrite_keeps_the_old_world(tmp_path):
    out = generate_world(tmp_path / "w", SMALL, progress=False, workers=1)
    before = (out / VERSION / "sample_data.json").read_text()
    proc = _start_synth(out, "--overwrite")
    _wait_for_images(tmp_path, "w", proc)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == 143
    assert listing(tmp_path) == ["w"] and (out / VERSION / "sample_data.json").read_text() == before


def test_leftovers_of_a_killed_run_are_removed_by_the_next(tmp_path):
    proc = _start_synth(tmp_path / "w")
    partial = _wait_for_images(tmp_path, "w", proc)
    os.killpg(proc.pid, signal.SIGKILL)  # no cleanup can run
    proc.communicate(timeout=60)
    time.sleep(0.2)
    assert partial.is_dir()
    with pytest.warns(RuntimeWarning, match="left by an interrupted run") as caught:
        generate_world(tmp_path / "w", SMALL, progress=False, workers=1)
    assert listing(tmp_path) == ["w"]
    assert caught[0].filename == __file__  # attributed to the caller, not to a line inside bev2pr


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_swap_interrupted_between_renames_is_restored(tmp_path):
    out = generate_world(tmp_path / "w", SMALL, progress=False, workers=1)
    pid = _dead_pid()
    trash = tmp_path / f".w.old-{pid}-abcd1234"
    trash.mkdir()
    (trash / PARTIAL_MARKER).write_text(json.dumps({"command": "synth", "pid": pid, "host": socket.gethostname()}))
    os.replace(out, trash / "old")  # the state after the first of the two renames
    with pytest.warns(RuntimeWarning) as caught:
        clean_leftovers(out)
    assert [str(w.message).split(" ")[0] for w in caught] == ["restored", "removed"]
    assert listing(tmp_path) == ["w"] and (out / VERSION / "scene.json").is_file()


def test_leftovers_of_others_are_not_touched(tmp_path):
    alive = tmp_path / f".w.partial-{os.getpid()}-abcd1234"  # a live process: maybe a concurrent run
    alive.mkdir()
    (alive / PARTIAL_MARKER).write_text(json.dumps({"command": "synth", "pid": os.getpid(),
                                                    "host": socket.gethostname()}))
    unmarked = tmp_path / f".w.partial-{_dead_pid()}-abcd1234"  # not ours: no marker
    unmarked.mkdir()
    other_name = tmp_path / ".w2.partial-1-abcd1234"
    other_name.mkdir()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert clean_leftovers(tmp_path / "w") == []
    assert alive.is_dir() and unmarked.is_dir() and other_name.is_dir()
