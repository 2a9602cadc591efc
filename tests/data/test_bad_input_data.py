"""Bad input to the data room (bev2pr.data): caches, the nuScenes tables and map expansion, the index files,
the DataModules' arguments, and scene descriptions that name no condition.

Bad input, the contract (tests/conftest.py): every class of it gets one clear error and leaves the user's
files as they were. Each case goes through the real CLI or the public API and asserts on the message and on
what is left on disk. Every new command adds its cases to the test_bad_input_*.py of its area.
"""
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from bev2pr.app.cli import main as cli_main
from bev2pr.data import BEVGroundTruth, DatasetError, IndexConfig, RasterConfig, ResizeCrop, VPRIndex, read_front_camera
from bev2pr.data import datasets as datasets_mod
from bev2pr.data import ground_truth as rasterize_mod
from bev2pr.data.datasets import FrontCameraImages
from bev2pr.data.reading import ConditionWarning
from bev2pr.protocol import condition_from_description, names_condition
from helpers import VERSION, listing, re_search, run_cli

# --- caches --------------------------------------------------------------------------------------------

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
    assert path.read_bytes().endswith(b"IEND\xaeB`\x82")  # and the entry rewritten whole


def test_a_jpeg_cache_of_version_1_is_never_read(world_copy, tmp_path):
    """Cache version 1 held JPEGs (changed pixels) in ``…_v1/<token>-<source>.jpg``: the cache rebuilds beside it."""
    import cv2

    samples = read_front_camera(world_copy, VERSION)
    images = FrontCameraImages(samples, ResizeCrop((176, 64)), tmp_path / "cache")
    path = images.cache_path(0)
    old = path.parent.with_name(path.parent.name.replace(f"_v{datasets_mod.IMAGE_CACHE_VERSION}", "_v1"))
    old.mkdir(parents=True)
    cv2.imwrite(str(old / path.with_suffix(".jpg").name), np.zeros((64, 176, 3), np.uint8))
    fresh = images.transform(cv2.imread(str(samples.image_path(0)))[..., ::-1])[0]
    assert np.array_equal(images.load(0)[0], fresh) and path.suffix == ".png" and path.is_file()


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


# --- input readers -------------------------------------------------------------------------------------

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


# --- the DataModules -----------------------------------------------------------------------------------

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


def test_predict_split_checked(tiny_root):
    from bev2pr.data import VPRDataModule

    with pytest.raises(ValueError, match=r"predict_split must be one of train, val, test, bev_only, all, got 'dev'"):
        VPRDataModule(str(tiny_root), predict_split="dev")


# --- conditions ----------------------------------------------------------------------------------------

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
