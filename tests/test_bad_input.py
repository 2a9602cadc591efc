"""Bad input, the contract: every class of it gets one clear error and leaves the user's files as they were.

Each case goes through the real CLI or the public API and asserts on the message and on what is left on
disk. Every new command adds its cases here.
"""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import bev2pr.aggregators as aggs
from bev2pr.cli import main as cli_main
from bev2pr.data import BEVGroundTruth, DatasetError, IndexConfig, RasterConfig, ResizeCrop, VPRIndex, read_front_camera
from bev2pr.data import datasets as datasets_mod
from bev2pr.data import ground_truth as rasterize_mod
from bev2pr.data.datasets import FrontCameraImages
from bev2pr.data.reading import ConditionWarning
from bev2pr.eval import RecallAtK, RetrievalGroundTruth
from bev2pr.protocol import condition_from_description, names_condition
from bev2pr.synth import WorldConfig, generate_world
from bev2pr.utils.io import OUTPUT_MARKER, PARTIAL_MARKER, clean_leftovers

SMALL = WorldConfig(scenes=1, seed=1, image_size=(96, 54), frames_per_scene=2, grid=(2, 2))
VERSION = "v1.0-trainval"


def run_cli(args, capsys) -> str:
    """Run ``bev2pr ARGS`` expecting failure; return its one-line message (stderr or SystemExit text)."""
    with pytest.raises(SystemExit) as err:
        cli_main(args)
    code = err.value.code
    msg = code if isinstance(code, str) else capsys.readouterr().err
    assert "Traceback" not in msg
    return msg


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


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
    """Run as an ordinary user would (root drops the capabilities that bypass permission bits)."""
    prefix = []
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("root without setpriv writes into read-only folders")
        caps = "-dac_override,-dac_read_search,-fowner"
        prefix = ["setpriv", f"--inh-caps={caps}", f"--bounding-set={caps}"]
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        out = subprocess.run([*prefix, sys.executable, "-m", "bev2pr.cli", "synth", "--out", str(ro / "w"),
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


def test_out_below_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    msg = run_cli(["synth", "--out", str(tmp_path / "afile" / "w"), "--no-progress"], capsys)
    assert f"{tmp_path / 'afile'} is a file, so no folder can be made below it" in msg


def test_many_scenes_get_valid_dates(tmp_path):
    """More than a month of logs: dates roll over instead of failing."""
    cfg = WorldConfig(scenes=130, seed=1, image_size=(64, 36), frames_per_scene=2, grid=(2, 2))
    root = generate_world(tmp_path / "w", cfg, progress=False, workers=2)
    logs = json.loads((root / VERSION / "log.json").read_text())
    assert len(logs) > 31 and len({r["date_captured"] for r in logs}) == len(logs)


# --- interruptions ---------------------------------------------------------------------------------------

SYNTH_ARGS = ["--scenes", "4", "--frames", "20", "--image-size", "320x180", "--workers", "2", "--no-progress"]


def _default_sigint() -> None:
    # A suite started in the background (`make test &`) hands its children SIGINT ignored, which Python keeps;
    # the tests send SIGINT as a terminal would, to a command started in the foreground.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_synth(out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "bev2pr.cli", "synth", "--out", str(out), *SYNTH_ARGS, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, preexec_fn=_default_sigint)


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


# --- caches ----------------------------------------------------------------------------------------------

@pytest.fixture
def world_copy(tiny_root, tmp_path) -> Path:
    """A copy of the tiny world that a test may edit."""
    root = tmp_path / "world"
    shutil.copytree(tiny_root, root, symlinks=True)
    return root


def _gt_call_counter(monkeypatch) -> dict:
    calls = {"n": 0}
    real = rasterize_mod.rasterize_bev

    def counting(*args, **kwargs):
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(rasterize_mod, "rasterize_bev", counting)
    return calls


def _gt(root: Path, cache: Path, config: RasterConfig | None = None):
    config = config or RasterConfig()
    samples = read_front_camera(root, VERSION)
    gt = BEVGroundTruth(root, samples.cache_root(cache), config.grid(), config.line_width_m)
    return gt(samples.token[0], samples.location[0], samples.rotation[0], samples.translation[0])


def test_ground_truth_cache_misses_on_every_input(world_copy, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    calls = _gt_call_counter(monkeypatch)
    first = _gt(world_copy, cache)
    _gt(world_copy, cache)
    assert calls["n"] == 1  # warm: served from the cache

    def changed(step: str):
        n = calls["n"]
        _gt(world_copy, cache)
        assert calls["n"] == n + 1, f"{step}: stale cache served"
        _gt(world_copy, cache)
        assert calls["n"] == n + 1, f"{step}: the new entry is not reused"

    # 1. the map expansion: move every divider node 1 m (a new map version, say)
    path = world_copy / "maps" / "expansion" / "boston-seaport.json"
    m = json.loads(path.read_text())
    for node in m["node"]:
        node["x"] += 1.0
    path.write_text(json.dumps(m))
    changed("map expansion")
    assert not np.array_equal(_gt(world_copy, cache), first)
    # 2. the tables (poses): nudge one ego pose
    ego = world_copy / VERSION / "ego_pose.json"
    recs = json.loads(ego.read_text())
    recs[0]["translation"][0] += 0.5
    ego.write_text(json.dumps(recs))
    changed("tables")
    # 3. the raster settings
    n = calls["n"]
    _gt(world_copy, cache, RasterConfig(line_width_m=0.75))
    assert calls["n"] == n + 1, "line width: stale cache served"
    # 4. the rasteriser's code version
    monkeypatch.setattr(rasterize_mod, "RASTER_VERSION", rasterize_mod.RASTER_VERSION + 1)
    changed("rasteriser version")


def test_image_cache_misses_on_every_input(world_copy, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    samples = read_front_camera(world_copy, VERSION)
    reads = {"n": 0}
    real = datasets_mod.cv2.imread

    def counting(path, *a):
        if not str(path).startswith(str(cache)):
            reads["n"] += 1  # a source image decoded: a cache miss
        return real(path, *a)

    monkeypatch.setattr(datasets_mod.cv2, "imread", counting)

    def load(transform=None):
        return FrontCameraImages(samples, transform or ResizeCrop((176, 64)), cache).load(0)[0]

    load()
    load()
    assert reads["n"] == 1

    def miss(step: str, **kw):
        n = reads["n"]
        out = load(**kw)
        assert reads["n"] == n + 1, f"{step}: stale cache served"
        return out

    miss("transform size", transform=ResizeCrop((160, 64)))
    miss("crop", transform=ResizeCrop((176, 64), crop_bottom=2))
    # the source image itself (same tables, new pixels)
    src = samples.image_path(0)
    import cv2

    cv2.imwrite(str(src), np.zeros((samples.height[0], samples.width[0], 3), np.uint8))
    assert miss("source image").max() < 10
    monkeypatch.setattr(datasets_mod, "IMAGE_CACHE_VERSION", datasets_mod.IMAGE_CACHE_VERSION + 1)
    miss("cache version")
    # the tables: another hash, another cache root
    ego = world_copy / VERSION / "ego_pose.json"
    recs = json.loads(ego.read_text())
    recs[0]["translation"][1] += 0.5
    ego.write_text(json.dumps(recs))
    samples = read_front_camera(world_copy, VERSION)
    miss("tables")


def test_map_edited_after_setup_never_poisons_the_cache(world_copy, tmp_path):
    """Rasters are filed under the hash of the map bytes they were drawn from."""
    samples = read_front_camera(world_copy, VERSION)
    loc, args = samples.location[0], (samples.token[0], samples.location[0], samples.rotation[0],
                                      samples.translation[0])
    cache = samples.cache_root(tmp_path / "cache")
    original = BEVGroundTruth(world_copy)(*args)
    path = world_copy / "maps" / "expansion" / f"{loc}.json"
    text = path.read_text()
    gt = BEVGroundTruth(world_copy, cache)
    gt.prepare([loc])  # hashed as it was
    m = json.loads(text)
    for node in m["node"]:
        node["x"] += 3.0
    path.write_text(json.dumps(m))  # edited after set-up, before the first raster
    edited = gt(*args)
    assert not np.array_equal(edited, original)
    path.write_text(text)  # and back
    again = BEVGroundTruth(world_copy, cache)
    again.prepare([loc])
    assert np.array_equal(again(*args), original)


def test_truncated_cache_entry_is_not_served(world_copy, tmp_path):
    samples = read_front_camera(world_copy, VERSION)
    images = FrontCameraImages(samples, ResizeCrop((176, 64)), tmp_path / "cache")
    good = images.load(0)[0]
    path = images.cache_path(0)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])  # disk trouble, a killed copy
    again = images.load(0)[0]
    assert np.array_equal(again, good)  # decoded from the source, not half grey
    assert path.read_bytes().endswith(b"\xff\xd9")  # and the entry rewritten whole


def test_unwritable_cache_warns_once(world_copy, tmp_path):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    samples = read_front_camera(world_copy, VERSION)
    images = FrontCameraImages(samples, ResizeCrop((176, 64)), blocker / "cache")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i in range(4):
            images.load(i)
    msgs = [str(w.message) for w in caught if "could not write the cache file" in str(w.message)]
    assert len(msgs) == 1 and "continuing without caching" in msgs[0]


# --- input readers ---------------------------------------------------------------------------------------

@pytest.fixture
def tables(tiny_root, tmp_path) -> Path:
    """A dataroot with the tiny world's tables and maps (no images): cheap to copy and corrupt."""
    root = tmp_path / "root"
    shutil.copytree(tiny_root / VERSION, root / VERSION)
    shutil.copytree(tiny_root / "maps", root / "maps")
    return root


def edit(root: Path, table: str, fn) -> dict | None:
    """Apply ``fn(records)`` to a table file; returns what ``fn`` returns."""
    path = root / VERSION / f"{table}.json"
    recs = json.loads(path.read_text())
    out = fn(recs)
    path.write_text(json.dumps(recs))
    return out


def _first_front_sd(recs):
    return next(r for r in recs if "CAM_FRONT" in r["filename"])


def _set(key, value):
    def fn(recs):
        rec = _first_front_sd(recs) if "filename" in recs[0] else recs[0]
        rec[key] = value
        return rec["token"]
    return fn


def _drop(key):
    def fn(recs):
        rec = _first_front_sd(recs) if "filename" in recs[0] else recs[0]
        del rec[key]
        return rec["token"]
    return fn


TABLE_CASES = [
    # (table, edit, regex of the message); "{token}" is the edited record's token.
    ("sample_data", _drop("filename"), r"sample_data\.json: record {token} lacks the field 'filename'"),
    ("sample_data", _set("ego_pose_token", "f" * 32),
     r"sample_data\.json: record {token}: field 'ego_pose_token' names ego_pose 'f{{32}}', which ego_pose\.json lacks"),
    ("sample_data", _set("calibrated_sensor_token", "e" * 32),
     r"sample_data\.json: record {token}: field 'calibrated_sensor_token' names calibrated_sensor 'e{{32}}'"),
    ("sample_data", _set("width", "800"), r"sample_data\.json: record {token}: field 'width' is '800', expected a "
                                          r"positive integer"),
    ("scene", _set("log_token", "d" * 32), r"scene\.json: record {token}: field 'log_token' names log 'd{{32}}'"),
    ("scene", _drop("name"), r"scene\.json: record {token} lacks the field 'name'"),
    ("sample", _set("next", "c" * 32), r"sample\.json: record {token}: field 'next' names sample 'c{{32}}'"),
    ("ego_pose", _set("rotation", [0, 0, 0, 0]), r"ego_pose\.json: record {token}: field 'rotation' is \[0, 0, 0, 0\], "
                                                 r"expected a non-zero quaternion"),
    ("ego_pose", _set("translation", [1.0, "x", 0.0]), r"ego_pose\.json: record {token}: field 'translation' .* "
                                                       r"expected a list of 3 numbers"),
    ("calibrated_sensor", _set("camera_intrinsic", [[0, 0, 0], [0, 1, 0], [0, 0, 1]]),
     r"calibrated_sensor\.json: record {token}: field 'camera_intrinsic' .* pinhole matrix .* with fx, fy > 0"),
    ("log", _drop("location"), r"log\.json: record {token} lacks the field 'location'"),
    ("scene", _drop("description"), r"scene\.json: record {token} lacks the field 'description' \(a string\)"),
    ("sample_data", _set("filename", "/etc/hostname"), r"sample_data\.json: record {token}: field 'filename' is "
                                                       r"'/etc/hostname', expected a path relative to the dataroot"),
    ("sample_data", _set("filename", "../../x.jpg"), r"field 'filename' is '\.\./\.\./x\.jpg', expected a path"),
]


@pytest.mark.parametrize("table,fn,pattern", TABLE_CASES, ids=[f"{c[0]}-{c[2][-40:]}" for c in TABLE_CASES])
def test_broken_records_name_file_record_and_field(table, fn, pattern, tables, tmp_path, capsys):
    token = edit(tables, table, fn)
    out = tmp_path / "idx"
    msg = run_cli(["index", "--dataroot", str(tables), "--out", str(out), "--skip-image-check"], capsys)
    assert re_search(pattern.format(token=token), msg), msg
    assert not out.exists() and listing(tmp_path) == ["root"]


def re_search(pattern: str, text: str) -> bool:
    import re

    return re.search(pattern, text) is not None


def test_truncated_and_malformed_tables(tables):
    path = tables / VERSION / "sample_data.json"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])  # an interrupted download
    with pytest.raises(DatasetError, match=r"sample_data\.json is not valid JSON \(.* at line \d+ column \d+\); "
                                           r"was it cut short"):
        read_front_camera(tables, VERSION)
    path.write_text(json.dumps({"token": "x"}))
    with pytest.raises(DatasetError, match=r"sample_data\.json must hold a JSON list of records, found a JSON dict"):
        read_front_camera(tables, VERSION)
    path.write_text(json.dumps(["a"]))
    with pytest.raises(DatasetError, match=r"sample_data\.json: record 0 must be a JSON object, found str"):
        read_front_camera(tables, VERSION)
    path.write_text(text)
    edit(tables, "map", lambda recs: recs[0].update(log_tokens=[]))
    with pytest.raises(DatasetError, match=r"log\.json: log \w+ is named by no record of map\.json"):
        read_front_camera(tables, VERSION)


def test_tables_of_the_wrong_shape(tables):
    edit(tables, "scene", lambda recs: recs[0].update(description=None))
    with pytest.raises(DatasetError, match=r"scene\.json: record \w+: field 'description' is None, expected a string"):
        read_front_camera(tables, VERSION)
    (tables / VERSION / "scene.json").write_text(json.dumps({"a": 1}))
    with pytest.raises(DatasetError, match=r"scene\.json must hold a JSON list of records, found a JSON dict"):
        read_front_camera(tables, VERSION)
    (tables / VERSION / "map.json").write_text(json.dumps({"a": 1}))
    with pytest.raises(DatasetError, match=r"map\.json must hold a JSON list of records"):
        read_front_camera(tables, VERSION)
    (tables / VERSION / "map.json").unlink()
    (tables / VERSION / "map.json").mkdir()
    with pytest.raises(DatasetError, match=r"lacks the table\(s\) map\.json"):
        read_front_camera(tables, VERSION)


def test_dataroot_that_is_a_file(tmp_path):
    f = tmp_path / "run.sh"
    f.write_text("#!/bin/sh")
    with pytest.raises(DatasetError, match="is a file; expected a folder"):
        read_front_camera(f, VERSION)


def test_looping_sample_chain_is_an_error(tables):
    def loop(recs):
        recs[1]["next"] = recs[0]["token"]
    edit(tables, "sample", loop)
    with pytest.raises(DatasetError, match=r"the 'next' chain of scene scene-\d+ comes back"):
        read_front_camera(tables, VERSION)


@pytest.mark.parametrize("change,pattern", [
    (lambda path: path.write_text(path.read_text()[:1000]), r"is not valid JSON .* cut short"),
    (lambda path: path.write_text(json.dumps({**json.loads(path.read_text()), "version": "1.0"})),
     r"has map version '1\.0'; nuscenes-devkit needs the map expansion v1\.3"),
    (lambda path: path.write_text(json.dumps({k: v for k, v in json.loads(path.read_text()).items()
                                              if k != "ped_crossing"})), r"lacks the layer\(s\) ped_crossing"),
    (lambda path: path.unlink(), r"map expansion .*boston-seaport\.json is missing"),
    (lambda path: path.write_text(json.dumps({**json.loads(path.read_text()), "node": []})),
     r"boston-seaport\.json holds a polygon record \w+ whose field 'exterior_node_tokens' names node '\w+', "
     r"which the file lacks"),
    (lambda path: path.write_text("[]"), r"must hold a JSON object of map layers, found list"),
    (lambda path: (path.unlink(), path.mkdir()), r"map expansion .*boston-seaport\.json is a folder"),
    (lambda path: path.write_text(json.dumps({**(m := json.loads(path.read_text())),
                                              "lane_divider": [{k: v for k, v in r.items() if k != "line_token"}
                                                               for r in m["lane_divider"]]})),
     r"holds a lane_divider record \w+ without the field 'line_token'"),
], ids=["truncated", "old-version", "missing-layer", "missing-file", "no-nodes", "a-list", "a-folder", "no-line"])
def test_broken_map_expansion(change, pattern, world_copy):
    from bev2pr.data import BEVPretrainDataModule

    change(world_copy / "maps" / "expansion" / "boston-seaport.json")
    dm = BEVPretrainDataModule(str(world_copy), transform=ResizeCrop((176, 64)), num_workers=0, pin_memory=False)
    with pytest.raises(DatasetError, match=pattern):
        dm.setup("fit")
        dm.train_set[0]


def _saved_index(tiny_root, tmp_path) -> Path:
    out = tmp_path / "idx"
    assert cli_main(["index", "--dataroot", str(tiny_root), "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("file,change,pattern", [
    ("meta.json", lambda t: t[: len(t) // 2], r"meta\.json is not valid JSON"),
    ("meta.json", lambda t: json.dumps({**json.loads(t), "config": {"dist_m": 10.0}}),
     r"meta\.json: 'config' must hold exactly .*; missing ahead_m"),
    ("meta.json", lambda t: json.dumps({**json.loads(t), "config": {**json.loads(t)["config"], "dist_m": -1}}),
     r"meta\.json: 'config' is invalid: dist_m must be a finite number > 0"),
    ("samples.csv", lambda t: t.replace(",train,", ",training,", 1), r"samples\.csv: line \d+, column split is "
                                                                      r"'training', expected one of train, test"),
    ("samples.csv", lambda t: "\n".join([t.splitlines()[0], t.splitlines()[1].replace(".", "x", 1)]
                                        + t.splitlines()[2:]), r"samples\.csv: line 2, column \w+ is .*expected"),
    ("samples.csv", lambda t: t.splitlines()[0] + "\n" + t.splitlines()[1].rsplit(",", 2)[0] + "\n",
     r"samples\.csv: line 2 has \d+ fields, the header \d+"),
    ("positives.csv", lambda t: t + "a,b,c\n", r"positives\.csv: line \d+ has 3 fields, expected 2"),
], ids=["meta-truncated", "meta-missing-key", "meta-invalid", "bad-split", "bad-number", "short-row", "long-row"])
def test_edited_index_files(file, change, pattern, tiny_root, tmp_path):
    out = _saved_index(tiny_root, tmp_path)
    path = out / file
    path.write_text(change(path.read_text()))
    with pytest.raises(DatasetError, match=pattern):
        VPRIndex.load(out)
    with pytest.raises(DatasetError, match="rebuild it with `bev2pr index"):
        VPRIndex.load(out)


def test_missing_index_folder(tmp_path):
    with pytest.raises(DatasetError, match=r"index folder .* does not exist; build it with `bev2pr index"):
        VPRIndex.load(tmp_path / "nowhere")


SYNTH_FLAGS = [
    (["--scenes", "0"], "argument --scenes: must lie in [1, 10000], got 0"),
    (["--scenes", "99999999999999999999"], "argument --scenes: must lie in [1, 10000], got 99999999999999999999"),
    (["--scenes", "10000", "--frames", "2000"], "10000 scenes × 2000 frames = 20,000,000 images is more than "
                                                "500,000"),
    (["--scenes", "many"], "argument --scenes: must be an integer, got 'many'"),
    (["--seed", "-1"], "argument --seed: must be ≥ 0, got -1"),
    (["--frames", "1"], "argument --frames: must lie in [2, 2000], got 1"),
    (["--workers", "0"], "argument --workers: must lie in [1, 256], got 0"),
    (["--workers", "100000"], "argument --workers: must lie in [1, 256], got 100000"),
    (["--image-size", "0x270"], "argument --image-size: must be WIDTHxHEIGHT with positive sides"),
    (["--image-size", "big"], "argument --image-size: must be WIDTHxHEIGHT in pixels"),
    (["--image-size", "20000x9000"], "image size 20000x9000 is out of range; use 64x36 up to 4096x4096"),
    (["--preview-width", "10"], "argument --preview-width: must lie in [64, 2048], got 10"),
    (["--location", "paris"], "unknown location 'paris'; nuScenes maps are: singapore-onenorth"),
    (["--version", "../v1.0-trainval"], "version '../v1.0-trainval' is not a table folder name"),
    (["--version", "maps"], "version 'maps' is not a table folder name"),
    (["--version", "/tmp/elsewhere"], "version '/tmp/elsewhere' is not a table folder name"),
    (["--version", ""], "version '' is not a table folder name"),
]
INDEX_FLAGS = [
    (["--dist", "-1"], "argument --dist: must be > 0, got -1"),
    (["--dist", "inf"], "argument --dist: must be a finite number, got 'inf'"),
    (["--dist", "nan"], "argument --dist: must be a finite number, got 'nan'"),
    (["--angle", "0"], "argument --angle: must lie in (0, 180], got 0"),
    (["--angle", "400"], "argument --angle: must lie in (0, 180], got 400"),
    (["--ahead", "-5"], "argument --ahead: must be ≥ 0, got -5"),
    (["--test-fraction", "1.5"], "argument --test-fraction: must lie in (0, 1), got 1.5"),
    (["--test-fraction", "1"], "argument --test-fraction: must lie in (0, 1), got 1"),
    (["--seed", "-1"], "argument --seed: must be ≥ 0, got -1"),
    (["--angle", "180.0001"], "argument --angle: must lie in (0, 180], got 180.0001"),
    (["--version", ""], "version '' is not a table folder name"),
    (["--version", "../tiny/v1.0-trainval"], "version '../tiny/v1.0-trainval' is not a table folder name"),
]


@pytest.mark.parametrize("flags,message", SYNTH_FLAGS, ids=[" ".join(f) for f, _ in SYNTH_FLAGS])
def test_synth_flags(flags, message, tmp_path, capsys):
    msg = run_cli(["synth", "--out", str(tmp_path / "w"), "--no-progress", *flags], capsys)
    assert message in msg
    assert listing(tmp_path) == []


@pytest.mark.parametrize("flags,message", INDEX_FLAGS, ids=[" ".join(f) for f, _ in INDEX_FLAGS])
def test_index_flags(flags, message, tiny_root, tmp_path, capsys):
    msg = run_cli(["index", "--dataroot", str(tiny_root), "--out", str(tmp_path / "idx"), *flags], capsys)
    assert message in msg
    assert listing(tmp_path) == []


@pytest.mark.parametrize("kwargs,message", [
    ({"batch_size": 0}, "batch_size must be an integer ≥ 1, got 0"),
    ({"num_workers": -1}, "num_workers must be an integer ≥ 0, got -1"),
    ({"transform": lambda: ResizeCrop((0, 0))}, r"image size must be \(width, height\) in positive pixels"),
    ({"transform": lambda: ResizeCrop((-16, 8))}, r"image size must be \(width, height\) in positive pixels"),
    ({"transform": lambda: ResizeCrop(crop_bottom=-3)}, "crop_bottom must be an integer ≥ 0"),
    ({"index": lambda: IndexConfig(dist_m=float("inf"))}, "dist_m must be a finite number > 0, got inf"),
    ({"n_negatives": 0}, "n_negatives must be an integer ≥ 1, got 0"),
    ({"negative_min_dist_m": float("nan")}, "negative_min_dist_m must be a finite number ≥ 0, got nan"),
    ({"transform": lambda: ResizeCrop(704)}, r"image size must be \(width, height\)"),
])
def test_datamodule_arguments(kwargs, message, tiny_root):
    from bev2pr.data import VPRDataModule

    with pytest.raises(ValueError, match=message):
        VPRDataModule(str(tiny_root), **{k: v() if callable(v) else v for k, v in kwargs.items()})


@pytest.mark.parametrize("kwargs,message", [
    ({"transform": ResizeCrop((176, 64), crop_bottom=1000)}, r"crop_bottom=1000 does not fit"),
    ({"negative_min_dist_m": 1e6}, r"negative_min_dist_m = 1e\+06 m exceeds the \d+ m that the train split spans"),
])
def test_datamodule_settings_fail_at_setup(kwargs, message, tiny_root, tmp_path):
    from bev2pr.data import VPRDataModule

    dm = VPRDataModule(str(tiny_root), num_workers=0, **{"val_fraction": 0.0, **kwargs})
    with pytest.raises(ValueError, match=message):
        dm.setup("fit")


def test_val_fraction_that_carves_nothing(tiny_root):
    """One connected training scene per light (day, night): no scene can move to validation."""
    import dataclasses

    from bev2pr.data.index import build_index, carve_validation
    from bev2pr.data.reading import read_front_camera

    index = build_index(read_front_camera(str(tiny_root), "v1.0-trainval"))
    split = np.asarray(index["split"]).astype("<U8").copy()
    night = np.char.startswith(np.asarray(index["condition"]).astype(str), "night")
    for light in (night, ~night):  # keep the first training scene of each light in train
        scenes = list(dict.fromkeys(index["scene_name"][(split == "train") & light]))
        split[np.isin(index["scene_name"], scenes[1:])] = "bev_only"
    one_each = dataclasses.replace(index, columns={**index.columns, "split": split})
    with pytest.raises(ValueError, match=r"val_fraction = 0.15 carves no validation scene: no light \(day, night\) "
                                         r"has two connected training scenes"):
        carve_validation(one_each, 0.15)


def test_index_dir_that_is_not_an_index(tiny_root, tmp_path, monkeypatch):
    from bev2pr.data import VPRDataModule, datamodules

    def no_build(*a, **k):
        raise AssertionError("refuse before building the index")

    monkeypatch.setattr(datamodules, "build_index", no_build)
    dm = VPRDataModule(str(tiny_root), index_dir=str(tiny_root), num_workers=0)
    with pytest.raises(FileExistsError, match="index_dir .* is an output of `bev2pr synth`, not of `bev2pr index`"):
        dm.setup("fit")


# --- the registry ----------------------------------------------------------------------------------------

BAD_PLUGINS = {
    "malformed": ("bad_value:Agg:extra!!", "x = 1\n", r"is not of the form 'module:Class'"),
    "exits": ("bad_exit:Agg", "import sys\nsys.exit('usage: tool [-h]')\n", r"called sys\.exit: usage: tool \[-h\]"),
    "raises": ("bad_raise:Agg", "raise RuntimeError('boom')\n", "RuntimeError: boom"),
    "missing": ("bad_missing:Nope", "x = 1\n", "AttributeError"),
    "notaclass": ("bad_func:agg", "def agg():\n    pass\n", "not a torch.nn.Module class"),
    "notamodule": ("bad_cls:Agg", "class Agg:\n    pass\n", "not a torch.nn.Module class"),
}


def test_registry_survives_any_plugin(fake_plugins):
    fake_plugins({k: v[0] for k, v in BAD_PLUGINS.items()},
                 {v[0].split(":")[0]: v[1] for v in BAD_PLUGINS.values()})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        aggs.load_plugins(reload=True)
    assert aggs.create_aggregator("spoc", in_channels=8)(torch.randn(2, 8, 3, 3)).shape == (2, 8)
    texts = [str(w.message) for w in caught]
    for name, (value, _, why) in BAD_PLUGINS.items():
        assert any(f"plugin {name!r}" in t and "package 'badplugins'" in t and re_search(why, t) for t in texts), name
        with pytest.raises(KeyError) as err:
            aggs.create_aggregator(name, in_channels=8)
        assert f"aggregator plugin {name!r} ({name} = {value!r}) from package 'badplugins'" in str(err.value)
        assert re_search(why, str(err.value)) and "available aggregators: convap" in str(err.value)
    assert set(aggs.plugin_errors()) == set(BAD_PLUGINS)
    # Complete and idempotent: loading again gives the same registry.
    first = aggs.list_aggregators()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        aggs.load_plugins(reload=True)
    assert aggs.list_aggregators() == first and "spoc" in first


def test_plugin_calling_sys_exit_on_first_use(fake_plugins, tmp_path):
    """The reported case, in a fresh interpreter: the first use of the registry meets a plugin that exits."""
    fake_plugins({"exits": "bad_exit:Agg"}, {"bad_exit": "import sys\nsys.exit('usage: tool [-h]')\n"})
    code = ("import bev2pr.aggregators as a\n"
            "m = a.create_aggregator('spoc', in_channels=8)\n"
            "print('built', type(m).__name__)\n"
            "try:\n    a.create_aggregator('exits', in_channels=8)\n"
            "except KeyError as e:\n    print('refused:', e)\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "built SPoC" in out.stdout and "usage: tool" not in out.stdout.split("refused:")[0]
    assert "refused: aggregator plugin 'exits' (exits = 'bad_exit:Agg') from package 'badplugins' failed to " \
           "import: called sys.exit: usage: tool [-h]" in out.stdout
    assert "failed to import" in out.stderr  # the warning


def test_interrupted_plugin_import_leaves_the_registry_whole(fake_plugins):
    """A KeyboardInterrupt while importing a plugin goes through, but the registry loads the others first and
    remembers that one as failed: later calls work instead of raising the interrupt again and again."""
    fake_plugins({"good": "ok_plugin:Agg", "zz_interrupt": "bad_kbd:Agg", "zzz_after": "ok_plugin:Agg"},
                 {"ok_plugin": "from torch import nn\nclass Agg(nn.Module):\n    out_dim = 1\n",
                  "bad_kbd": "raise KeyboardInterrupt\n"})
    with warnings.catch_warnings(), pytest.raises(KeyboardInterrupt):
        warnings.simplefilter("ignore")
        aggs.load_plugins(reload=True)
    names = aggs.list_aggregators()  # no second interrupt
    assert {"good", "zzz_after", "spoc"} <= set(names) and "zz_interrupt" not in names
    with pytest.raises(KeyError, match="was interrupted while importing"):
        aggs.create_aggregator("zz_interrupt", in_channels=8)


def test_aggregator_options_checked():
    with pytest.raises(TypeError, match=r"aggregator 'gem' \(bev2pr\.aggregators\.gem\.GeM\) does not accept "
                                        r"in_channels=8, out_dim=None, foo=1: .*; its options: in_channels"):
        aggs.create_aggregator("gem", in_channels=8, foo=1)
    with pytest.raises(TypeError, match="aggregator name must be a string"):
        aggs.create_aggregator(None, in_channels=8)
    with pytest.raises(ValueError, match="in_channels must be a positive int"):
        aggs.create_aggregator("gem", in_channels=True)
    with pytest.raises(ValueError, match="out_dim must be a positive int or None"):
        aggs.create_aggregator("gem", in_channels=8, out_dim=2.5)
    with pytest.raises(ValueError, match=r"GeM needs a finite p > 0"):
        aggs.create_aggregator("gem", in_channels=8, p=float("nan"))
    with pytest.raises(ValueError, match=r"EigenPlaces needs a finite p > 0"):
        aggs.create_aggregator("eigenplaces", in_channels=8, p=0.0)
    with pytest.raises(ValueError, match="NetVLAD num_clusters must be a positive integer, got 0"):
        aggs.create_aggregator("netvlad", in_channels=8, num_clusters=0)


def test_unknown_aggregator_message_is_unquoted():
    with pytest.raises(aggs.AggregatorNotFoundError) as err:
        aggs.create_aggregator("netvlat", in_channels=8)
    assert str(err.value).startswith("unknown aggregator 'netvlat'; available aggregators:")


# --- the metric ------------------------------------------------------------------------------------------

@pytest.fixture
def metric():
    gt = RetrievalGroundTruth(scene=np.array([0, 1, 2, 3]), split=np.zeros(4, np.int64),
                              difficulty=np.array(["easy"] * 4), positives=np.array([[0, 1], [1, 0]]))
    return RecallAtK(gt)


@pytest.mark.parametrize("bad,count", [(float("nan"), 1), (float("inf"), 1), (-float("inf"), 1)])
def test_non_finite_descriptors_refused(metric, bad, count):
    desc = torch.randn(4, 8)
    desc[2, 3] = bad
    with pytest.raises(ValueError, match=rf"descriptors hold {count} NaN or infinite values in 1 of 4 rows "
                                         r"\(sample ids \[2\]\)"):
        metric.update(desc, torch.arange(4))


@pytest.mark.parametrize("desc,ids,error,message", [
    (torch.randn(4, 8), torch.arange(4).float(), TypeError, "ids must be an integer tensor"),
    (torch.randn(4, 8), torch.ones(4, dtype=torch.bool), TypeError, "ids must be an integer tensor"),
    (torch.ones(4, 8, dtype=torch.long), torch.arange(4), TypeError, "descriptors must be floating point"),
    (np.zeros((4, 8)), torch.arange(4), TypeError, "update expects tensors"),
    (torch.randn(4, 8), torch.arange(3), ValueError, r"descriptors \(B, D\) and ids \(B,\)"),
    (torch.randn(4, 8), torch.tensor([0, 1, 2, 9]), ValueError, r"sample ids must lie in \[0, 4\)"),
])
def test_metric_input_types(metric, desc, ids, error, message):
    with pytest.raises(error, match=message):
        metric.update(desc, ids)


def test_descriptor_length_and_k(metric):
    metric.update(torch.randn(2, 8), torch.arange(2))
    with pytest.raises(ValueError, match="descriptors must keep one positive length D across updates; got D = 4 after "
                                         "D = 8"):
        metric.update(torch.randn(2, 4), torch.arange(2, 4))
    metric.reset()
    metric.update(torch.randn(2, 4), torch.arange(2))  # a reset starts afresh
    with pytest.raises(ValueError, match="got D = 0"):
        RecallAtK(metric.gt).update(torch.zeros(2, 0), torch.arange(2))
    for k in [(2.7,), (0,), (), (True,)]:
        with pytest.raises(ValueError, match="k must be positive integers"):
            RecallAtK(metric.gt, k=k)


def test_huge_k_is_recall_at_all(metric):
    desc = torch.tensor([[0.0], [0.1], [5.0], [9.0]])
    metric.update(desc, torch.arange(4))
    out = RecallAtK(metric.gt, k=(1, 10 ** 9))
    out.update(desc, torch.arange(4))
    res = out.compute()
    assert res["recall@1000000000"] == 100.0 and res["recall@1"] == 100.0


def test_metric_needs_ground_truth():
    with pytest.raises(TypeError, match="RecallAtK needs a RetrievalGroundTruth or a VPRIndex, got NoneType"):
        RecallAtK(None)


def test_ground_truth_checked():
    with pytest.raises(ValueError, match=r"positives name sample ids outside \[0, 2\)"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(2), difficulty=np.array(["easy"] * 2),
                             positives=np.array([[0, 5]]))
    with pytest.raises(ValueError, match="RetrievalGroundTruth.condition holds 'dusk'; valid: day, night"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(2), difficulty=np.array(["easy"] * 2),
                             positives=np.zeros((0, 2), np.int64), condition=np.array(["day", "dusk"]))
    with pytest.raises(ValueError, match=r"positives pair samples of one scene \(e\.g\. 0 and 0\)"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(2), difficulty=np.array(["easy"] * 2),
                             positives=np.array([[0, 0]]))
    with pytest.raises(ValueError, match="positives pair samples of one scene"):
        RetrievalGroundTruth(scene=np.array([0, 0, 1]), split=np.zeros(3), difficulty=np.array(["easy"] * 3),
                             positives=np.array([[0, 1]]))
    with pytest.raises(ValueError, match="split has 3 entries but scene has 2"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(3), difficulty=np.array(["easy"] * 2),
                             positives=np.zeros((0, 2), np.int64))


# --- conditions ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("description,condition,named", [
    ("Night, rain, intersection", "night_rain", True),
    ("Rainy street, peds", "day_rain", True),
    ("raining hard at NIGHTTIME", "night_rain", True),
    ("Daylight, parked cars", "day", True),
    ("Wait at intersection, peds", "day", False),
    ("Nightclub entrance, brainstorm", "day", False),  # words, not substrings
    ("Knight rider, rainbow", "day", False),
    ("Nighttime drive", "night", True),
    ("Sunny, no rain today", "day", True),
    ("night, not raining", "night", True),
    ("", "day", False),
])
def test_condition_mapping(description, condition, named):
    assert condition_from_description(description) == condition
    assert names_condition(description) is named


def test_descriptions_without_condition_are_reported(tables, tmp_path, capsys):
    def blank(recs):
        for r in recs:
            r["description"] = "Parked cars, peds"
    edit(tables, "scene", blank)
    with pytest.warns(ConditionWarning, match=r"8 of 8 scenes in .* name no condition .* read as Day .*scene-0001"):
        read_front_camera(tables, VERSION)
    msg = run_cli(["index", "--dataroot", str(tables), "--out", str(tmp_path / "idx"), "--skip-image-check",
                   "--strict-conditions"], capsys)
    assert "8 of 8 scenes" in msg and "name no condition" in msg
    assert not (tmp_path / "idx").exists()


# --- Stage II ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def stage1_file(tmp_path_factory) -> Path:
    from bev2pr.bev import BEVPretrainModule, DepthBins
    from bev2pr.geometry import BEVGrid

    module = BEVPretrainModule(BEVGrid(), context_channels=8, encoder_channels=(8, 8, 16), depth=DepthBins(4, 45, 4),
                               pictures=0)
    path = tmp_path_factory.mktemp("s1") / "stage1.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"val_fraction": 0.0}}, path)
    return path


def test_stage1_checkpoint_errors(tmp_path):
    from bev2pr.vpr import BEV2PRModule, CheckpointError

    with pytest.raises(CheckpointError, match=r"none.ckpt does not exist; train one with `bev2pr bev fit`"):
        BEV2PRModule(str(tmp_path / "none.ckpt"))
    torch.save({"state_dict": {"net.aggregator.w": torch.zeros(1)}}, tmp_path / "s2.ckpt")
    with pytest.raises(CheckpointError, match=r"s2.ckpt is a Stage II \(bev2pr vpr\) checkpoint; stage1_checkpoint "
                                              r"needs a checkpoint of `bev2pr bev fit`"):
        BEV2PRModule(str(tmp_path / "s2.ckpt"))
    torch.save(torch.zeros(3), tmp_path / "tensor.ckpt")
    with pytest.raises(CheckpointError, match=r"tensor.ckpt is not a Lightning checkpoint \(no state_dict\)"):
        BEV2PRModule(str(tmp_path / "tensor.ckpt"))
    (tmp_path / "text.ckpt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"text.ckpt is not a readable torch checkpoint"):
        BEV2PRModule(str(tmp_path / "text.ckpt"))
    with pytest.raises(CheckpointError, match="needs stage1_checkpoint .*; for a single-stream baseline set both"):
        BEV2PRModule(None)


@pytest.mark.parametrize("kwargs,message", [
    ({"miner": "Hardest"}, r"miner 'Hardest' is not a pytorch-metric-learning miner; valid: tuple, .*BatchHardMiner"),
    ({"bev_tap": "neck"}, r"bev_tap must be one of splat, bottleneck, decoder, map, got 'neck'"),
    ({"structural_aggregator": "vlad"}, r"structural_aggregator: unknown aggregator 'vlad'.*convap"),
    ({"structural_aggregator": "convap", "structural_aggregator_kwargs": {"s1": 3, "s2": 3}},
     r"structural_aggregator: ConvAP: out_dim=128 is not a multiple of s1\*s2=9"),
    ({"structural_dim": 640}, r"structural_dim must lie in \(0, descriptor_dim=640\), got 640"),
    ({"feature_cache_dtype": "int8"}, r"feature_cache_dtype must be float16 or float32, got 'int8'"),
    ({"reducer": "sum"}, r"reducer must be 'mean' or 'nonzero', got 'sum'"),
    ({"aggregator": "vlad"}, r"vlad"),
])
def test_stage2_options_checked(stage1_file, kwargs, message):
    from bev2pr.vpr import BEV2PRModule

    with pytest.raises((ValueError, KeyError), match=message):
        BEV2PRModule(str(stage1_file), **kwargs)


def test_predict_split_checked(tiny_root):
    from bev2pr.data import VPRDataModule

    with pytest.raises(ValueError, match=r"predict_split must be one of train, val, test, bev_only, all, got 'dev'"):
        VPRDataModule(str(tiny_root), predict_split="dev")
