"""``bev2pr.load(...).describe`` and ``bev2pr eval``: describe matches ``bev2pr vpr predict``; recall by radius matches
a numpy brute force on generated layouts; lat/lon goes to UTM as pyproj puts it; on folders made from the tiny town,
``bev2pr eval`` gives ``RecallAtK``'s VPR-NuScenes numbers where the two protocols coincide."""
import importlib.util
import json
import os
import re
from pathlib import Path

import numpy as np
import pyproj
import pytest
import torch
from PIL import Image

import bev2pr
from bev2pr.app.cli import main as cli_main
from bev2pr.app.poses import read_poses, to_metres
from bev2pr.eval import RecallAtK, RetrievalGroundTruth
from bev2pr.eval.radius import RadiusProtocol, evaluate_by_radius
from helpers import ROOT, _cli_args, run_cli


def _town_folders():
    spec = importlib.util.spec_from_file_location("town_folders", ROOT / "examples" / "town_folders.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def fitted(tiny_root, vpr_data, stage1_ckpt, tmp_path_factory):
    """A one-step `bev2pr vpr fit` (structural) and the `bev2pr vpr predict` of its test split."""
    work = tmp_path_factory.mktemp("eval")
    here = os.getcwd()
    os.chdir(work)
    try:
        args = _cli_args(tiny_root, vpr_data, stage1_ckpt, True)
        cli_main(["vpr", "fit", *args, "--trainer.max_epochs=1", "--trainer.limit_train_batches=2",
                  "--trainer.limit_val_batches=0"])
        ckpt = work / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt"
        cli_main(["vpr", "predict", *args, "--trainer.logger=false", f"--ckpt_path={ckpt}",
                  f"--prediction_writer.output_dir={work / 'pred'}"])
    finally:
        os.chdir(here)
    return ckpt, work / "pred"


def _camera_of(samples, r):
    from pyquaternion import Quaternion

    return {"width": int(samples.width[r]), "height": int(samples.height[r]),
            "camera_intrinsic": samples.intrinsics[r].tolist(),
            "rotation": Quaternion(matrix=samples.rotation[r], atol=1e-6).elements.tolist(),
            "translation": samples.translation[r].tolist()}


def test_describe_matches_vpr_predict(fitted, vpr_data):
    ckpt, pred = fitted
    stored = np.load(pred / "descriptors.npy")
    tokens = (pred / "tokens.csv").read_text().split()[1:]
    row_of = {t: i for i, t in enumerate(vpr_data.index.tokens)}
    rows = [row_of[t] for t in tokens]
    s = vpr_data.samples
    model = bev2pr.load(ckpt, device="cpu", batch_size=3)
    assert model.structural and model.descriptor_dim == stored.shape[1] and model.transform.size == (176, 64)
    images = [Image.open(s.image_path(r)) for r in rows]  # PIL, at the town's own size
    got = model.describe(images, cameras=[_camera_of(s, r) for r in rows])
    assert got.shape == stored.shape and got.dtype == np.float32
    assert np.allclose(got, stored, atol=1e-5)
    # One image as a file path, one camera for it; an (N, H, W, 3) array; a wrong number of cameras.
    assert np.allclose(model.describe(str(s.image_path(rows[0])), _camera_of(s, rows[0])), stored[:1], atol=1e-5)
    batch = np.stack([np.asarray(im.convert("RGB")) for im in images[:2]])
    assert np.allclose(model.describe(batch, [_camera_of(s, r) for r in rows[:2]]), stored[:2], atol=1e-5)
    with pytest.raises(bev2pr.app.images.ImageInputError, match=r"2 cameras for 3 images"):
        model.describe(images[:3], cameras=[_camera_of(s, r) for r in rows[:2]])


def test_image_cache_changes_no_descriptor(fitted, tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch):
    """`vpr predict` through the image cache, cold then warm, and through a float32 feature cache built from it, gives
    the descriptors of `vpr predict` without caches, and so of `describe` on the same files."""
    ckpt, pred = fitted
    stored = np.load(pred / "descriptors.npy")
    monkeypatch.chdir(tmp_path)
    base = _cli_args(tiny_root, vpr_data, stage1_ckpt, True)
    images_only = [*base, f"--data.cache_dir={tmp_path / 'images'}"]  # later flags win: images cached, read
    feature = [*images_only, f"--model.feature_cache_dir={tmp_path / 'features'}", "--data.load_images=false",
               "--model.feature_cache_dtype=float32"]
    for name, args in (("cold", images_only), ("warm", images_only), ("features", feature)):
        cli_main(["vpr", "predict", *args, "--trainer.logger=false", f"--ckpt_path={ckpt}",
                  f"--prediction_writer.output_dir={tmp_path / name}"])
        np.testing.assert_allclose(np.load(tmp_path / name / "descriptors.npy"), stored, atol=1e-5, err_msg=name)
    assert list((tmp_path / "images").rglob("*.png"))


def test_image_cache_trains_what_the_files_train(tiny_root, vpr_data, stage1_ckpt, tmp_path, monkeypatch):
    """Two batches of `vpr fit` from the image cache and from the image files end on the same weights."""
    weights = {}
    for name, extra in (("files", []), ("cache", [f"--data.cache_dir={tmp_path / 'images'}"])):
        (tmp_path / name).mkdir()
        monkeypatch.chdir(tmp_path / name)
        cli_main(["vpr", "fit", *_cli_args(tiny_root, vpr_data, stage1_ckpt, True), *extra, "--trainer.max_epochs=1",
                  "--trainer.limit_train_batches=2", "--trainer.limit_val_batches=0"])
        last = tmp_path / name / "runs" / "vpr_convap_bev" / "version_0" / "checkpoints" / "last.ckpt"
        weights[name] = torch.load(last, weights_only=True)["state_dict"]
    assert list((tmp_path / "images").rglob("*.png"))
    for k, v in weights["files"].items():
        assert torch.allclose(v.float(), weights["cache"][k].float(), atol=1e-6), k


def _brute_force(db_d, q_d, db_xy, q_xy, radius, k, db_h=None, q_h=None, max_deg=None, db_seq=None, q_seq=None):
    """First-positive rank (0: none in the first max(k); -1: no positive) of every query, by full distance matrices."""
    dist = np.sqrt(((q_d[:, None].astype(np.float64) - db_d[None]) ** 2).sum(-1))
    geo = np.sqrt(((q_xy[:, None] - db_xy[None]) ** 2).sum(-1))
    pos = geo <= radius
    if max_deg is not None:
        diff = np.abs((q_h[:, None] - db_h[None] + 180) % 360 - 180)
        pos &= diff <= max_deg
    allowed = np.ones_like(pos) if db_seq is None else (np.asarray(q_seq)[:, None] != np.asarray(db_seq)[None])
    pos &= allowed
    out = np.full(len(q_d), -1)
    for i in range(len(q_d)):
        if not pos[i].any():
            continue
        order = [j for j in np.argsort(dist[i], kind="stable") if allowed[i, j]][:max(k)]
        hit = [n + 1 for n, j in enumerate(order) if pos[i, j]]
        out[i] = hit[0] if hit else 0
    return out


@pytest.mark.parametrize("variant", ["plain", "heading", "sequence"])
def test_recall_by_radius_is_the_brute_force(variant):
    rng = np.random.default_rng({"plain": 0, "heading": 1, "sequence": 2}[variant])
    # A route of 300 database images in 6 sequences; 120 queries near it, 20 of them far from any.
    t = np.linspace(0, 600, 300)
    db_xy = np.stack([t, 40 * np.sin(t / 60)], 1) + rng.normal(0, 1, (300, 2))
    db_h = rng.uniform(-180, 180, 300)
    q_xy = np.concatenate([db_xy[rng.integers(0, 300, 100)] + rng.normal(0, 12, (100, 2)),
                           rng.uniform(2000, 3000, (20, 2))])
    q_h = rng.uniform(-180, 180, 120)
    db_d = rng.standard_normal((300, 16)).astype(np.float32) + db_xy.repeat(8, 1) / 50
    q_d = rng.standard_normal((120, 16)).astype(np.float32) + q_xy.repeat(8, 1) / 50
    proto = RadiusProtocol(25.0, 60.0 if variant == "heading" else None, (1, 5, 10, 25))
    seq = dict(db_sequence=(np.arange(300) // 50).astype(str), q_sequence=rng.integers(0, 6, 120).astype(str)) \
        if variant == "sequence" else {}
    subset = np.where(np.arange(120) % 3 == 0, "night", "day")
    res = evaluate_by_radius(db_d, q_d, db_xy, q_xy, proto, db_h, q_h, **seq, q_subset=subset)
    want = _brute_force(db_d, q_d, db_xy, q_xy, 25.0, proto.k, db_h, q_h, proto.max_heading_deg,
                        seq.get("db_sequence"), seq.get("q_sequence"))
    assert np.array_equal(res.first_hit, want)
    counted = want >= 0
    assert res.left_out == int((~counted).sum()) >= 20 and res.queries == int(counted.sum())
    for k in proto.k:
        assert res.recall[k] == pytest.approx(100 * np.mean((want[counted] >= 1) & (want[counted] <= k)))
        m = counted & (subset == "night")
        assert res.subsets["night"]["recall"][k] == pytest.approx(100 * np.mean((want[m] >= 1) & (want[m] <= k)))
    assert res.subsets["night"]["left_out"] + res.subsets["day"]["left_out"] == res.left_out


def test_latitude_longitude_go_to_one_utm_zone_as_pyproj_puts_them(tmp_path):
    # Zürich (zone 32) with one image just over the zone's edge (zone 31 by itself), and Sydney (zone 56, south).
    for name, lat, lon, zone in (("zurich", 47.3769, 8.5417, 32), ("sydney", -33.8688, 151.2093, 56)):
        rng = np.random.default_rng(0)
        folder = tmp_path / name
        folder.mkdir()
        lats = lat + rng.normal(0, 0.01, 6)
        lons = lon + rng.normal(0, 0.01, 6)
        if name == "zurich":
            lons[0] = 5.99  # zone 31
        lines = ["image,lat,lon,heading_deg"]
        for i in range(6):
            Image.new("RGB", (8, 8)).save(folder / f"{i}.png")
            lines.append(f"{i}.png,{lats[i]!r},{lons[i]!r},")
        (folder / "poses.csv").write_text("\n".join(lines) + "\n")
        table = read_poses(folder)
        (xy,), frame = to_metres([table])
        assert frame["frame"] == "UTM" and frame["zone"] == zone
        # The northern false northing for every image (one frame across the equator): EPSG 326xx.
        to_utm = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{32600 + zone}", always_xy=True)
        e, n = to_utm.transform(lons, lats)
        assert np.allclose(xy, np.stack([e, n], 1), atol=0.01), name
    # Two images 20 m apart along a meridian are 20 m apart in UTM, to the scale factor (0.9996 … 1.0004).
    near = tmp_path / "near"
    near.mkdir()
    for i in range(2):
        Image.new("RGB", (8, 8)).save(near / f"{i}.png")
    dlat = 20 / 111_200  # ≈ 20 m of latitude at 47°
    (near / "poses.csv").write_text(f"image,lat,lon\n0.png,47.0,8.5\n1.png,{47.0 + dlat!r},8.5\n")
    (xy,), _ = to_metres([read_poses(near)])
    geod = pyproj.Geod(ellps="WGS84")
    _, _, metres = geod.inv(8.5, 47.0, 8.5, 47.0 + dlat)
    assert np.linalg.norm(xy[1] - xy[0]) == pytest.approx(metres, rel=5e-4)


@pytest.fixture(scope="module")
def folders(vpr_data, tiny_root, tmp_path_factory):
    """The tiny town as folders: database = day, queries = night (its train split has both where they overlap);
    and the test split, every condition in both."""
    make = _town_folders()
    out = tmp_path_factory.mktemp("folders")
    for name, split, db, q in (("day_night", "train", ["day", "day_rain"], ["night", "night_rain"]),
                               ("all", "test", ["all"], ["all"])):
        make.main(["--dataroot", str(tiny_root), "--index-dir", str(vpr_data.index_dir), "--split", split,
                   "--database-conditions", *db, "--query-conditions", *q, "--out", str(out / name)])
    return out


def _split_recall(vpr_data, pred, rows_filter=None) -> dict:
    """VPR-NuScenes recall (RecallAtK on the index) of the predicted test descriptors."""
    desc = np.load(pred / "descriptors.npy")
    tokens = (pred / "tokens.csv").read_text().split()[1:]
    row_of = {t: i for i, t in enumerate(vpr_data.index.tokens)}
    ids = np.array([row_of[t] for t in tokens])
    metric = RecallAtK(RetrievalGroundTruth.from_index(vpr_data.index), k=(1, 5, 10, 25))
    metric.update(torch.from_numpy(desc), torch.from_numpy(ids))
    return {k: float(v) for k, v in metric.compute().items()}


def test_eval_on_town_folders(fitted, folders, vpr_data, tmp_path, capsys):
    ckpt, pred = fitted
    # Where the protocols coincide (every test image is a query and a database image; positives within 10 m and
    # 30°; the query's own scene excluded), bev2pr eval gives RecallAtK's VPR-NuScenes recall.
    out = tmp_path / "all.json"
    assert cli_main(["eval", "--ckpt", str(ckpt), "--database", str(folders / "all" / "database"), "--queries",
                     str(folders / "all" / "queries"), "--radius", "10", "--max-heading-deg", "30",
                     "--exclude-same-sequence", "scene", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    ref = _split_recall(vpr_data, pred)
    for k in (1, 5, 10, 25):
        assert res["recall"][f"recall@{k}"] == pytest.approx(ref[f"recall@{k}"])
    assert res["queries"]["counted"] == ref["queries"]
    assert f"| all | {res['recall']['recall@1']:.1f} |" in printed
    assert res["checkpoint"]["file_sha256"] == __import__("hashlib").sha256(ckpt.read_bytes()).hexdigest()
    # Day database, night queries, recall by condition: the brute force over bev2pr.load's descriptors.
    out = tmp_path / "dn.json"
    pic = tmp_path / "dn.png"
    dn = folders / "day_night"
    assert cli_main(["eval", "--ckpt", str(ckpt), "--database", str(dn / "database"), "--queries",
                     str(dn / "queries"), "--exclude-same-sequence", "scene", "--subsets", "condition", "--out",
                     str(out), "--picture", str(pic), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    model = bev2pr.load(ckpt, device="cpu")
    tables = [read_poses(dn / part) for part in ("database", "queries")]
    desc = [model.describe([t.folder / p for p in t.image], [t.folder / c for c in t.columns["camera"]])
            for t in tables]
    want = _brute_force(desc[0], desc[1], tables[0].position, tables[1].position, 25.0, (1, 5, 10, 25),
                        db_seq=tables[0].columns["scene"], q_seq=tables[1].columns["scene"])
    counted = want >= 0
    assert res["queries"]["counted"] == counted.sum() and res["queries"]["left_out"] == (~counted).sum()
    for k in (1, 5, 10, 25):
        assert res["recall"][f"recall@{k}"] == pytest.approx(100 * np.mean((want[counted] >= 1) &
                                                                           (want[counted] <= k)))
    assert set(res["subsets"]["values"]) == {"night", "night_rain"} and res["protocol"]["radius_m"] == 25.0
    assert [q["first_positive_rank"] or (0 if q["counted"] else -1) for q in res["per_query"]] == want.tolist()
    assert "| night |" in printed and f"wrote {out}" in printed and pic.read_bytes()[:4] == b"\x89PNG"
    # The results file is not replaced without --overwrite.
    with pytest.raises(SystemExit, match=r"--out .*dn.json exists; pass --overwrite"):
        cli_main(["eval", "--ckpt", str(ckpt), "--database", str(dn / "database"), "--queries", str(dn / "queries"),
                  "--out", str(out)])


@pytest.fixture(scope="module")
def visual_ckpt(stage1_ckpt, tmp_path_factory):
    """A tiny visual-only Stage II checkpoint (no training): it needs no camera."""
    from helpers import write_tiny_stage2

    path = tmp_path_factory.mktemp("visual") / "visual.ckpt"
    write_tiny_stage2(path, stage1_ckpt, structural=False)
    return path


def _as_downloader(src, dst, zone="17@T"):
    """Link the images of a poses.csv folder into ``dst`` under VPR-datasets-downloader names: x, y as UTM east,
    north (exact), heading as a compass heading (clockwise from north), the scene as the note."""
    table = read_poses(src)
    dst.mkdir(parents=True)
    for i, image in enumerate(table.image):
        x, y = table.position[i]
        compass = (90.0 - table.heading_deg[i]) % 360.0
        cols = {k: v[i] for k, v in table.columns.items()}
        name = f"@{x!r}@{y!r}@{zone}@@@{cols['token']}@@{compass!r}@@@@@{cols['scene']}@{Path(image).suffix}"
        os.link(src / image, dst / name)
    return table


def test_eval_reads_vpr_datasets_downloader_folders(visual_ckpt, folders, tmp_path, capsys):
    """The same images as poses.csv folders and as a VPR-datasets-downloader dataset (names only, no camera: a
    visual-only model): the same recall, query by query, with the heading limit and the sequence exclusion."""
    root = tmp_path / "town"
    for part in ("database", "queries"):
        _as_downloader(folders / "all" / part, root / "images" / "test" / part)
    common = ["--ckpt", str(visual_ckpt), "--radius", "10", "--max-heading-deg", "30", "-k", "1", "5", "10", "20",
              "--no-progress"]
    assert cli_main(["eval", *common, "--database", str(folders / "all" / "database"), "--queries",
                     str(folders / "all" / "queries"), "--exclude-same-sequence", "scene",
                     "--out", str(tmp_path / "csv.json")]) == 0
    capsys.readouterr()
    assert cli_main(["eval", *common, "--dataset", str(root), "--split", "test", "--exclude-same-sequence", "note",
                     "--out", str(tmp_path / "names.json")]) == 0
    printed = capsys.readouterr().out
    csv, names = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("csv", "names"))
    assert names["recall"] == csv["recall"] and set(names["recall"]) == {f"recall@{k}" for k in (1, 5, 10, 20)}
    assert names["queries"]["counted"] == csv["queries"]["counted"] > 0
    by_token = {q["image"].split(".")[0]: q["first_positive_rank"] for q in csv["per_query"]}
    assert {q["image"].split("@")[7]: q["first_positive_rank"] for q in names["per_query"]} == by_token
    assert [names[p]["format"] for p in ("database", "queries")] == ["vpr-datasets-downloader"] * 2
    assert [csv[p]["format"] for p in ("database", "queries")] == ["poses.csv"] * 2
    assert names["protocol"]["frame"]["name"] == "UTM zone 17T" and names["protocol"]["frame"]["zone"] == 17
    assert "positives within 10 m (UTM zone 17T) and 30°" in printed
    assert "| queries | R@1 | R@5 | R@10 | R@20 | counted |" in printed
    assert re.search(r"described \d+ images in [\d.]+ s: [\d.]+ images/s on cpu", printed)
    assert names["describing"]["images_per_second"] > 0


def _named(folder, names, size=(96, 54)):
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        Image.new("RGB", size, (10 * i, 20, 30)).save(folder / name)
    return folder


GOOD = [f"@{584300 + 2 * i}.00@4477400.00@17@T@@@p{i}@@090@@@@@@.jpg" for i in range(3)]
NAMED_CASES = {
    "an empty easting": (["@@4477400.00@17@T@@@p9@@@@@@@@.jpg"], [], r"q/@@4477400.00@17@T@@@p9@@@@@@@@.jpg: UTM_east "
                                                                     r"is empty; a VPR-datasets-downloader name needs"),
    "a non-numeric easting": (["@east@4477400.00@17@T@@@p9@@@@@@@@.jpg"], [],
                              r"q/@east@4477400.00@17@T@@@p9@@@@@@@@.jpg: UTM_east is 'east', expected a number"),
    "two zones in one folder": (["@500000.00@4477400.00@18@T@@@p9@@090@@@@@@.jpg"], [],
                                r"--queries .*q mixes UTM zones: .*q/@500000.00@.* is in zone 18 \(northern "
                                r"hemisphere\) but .*q/@584300.00@.* in zone 17"),
    "a heading limit without headings": (["@584301.00@4477400.00@17@T@@@p9@@@@@@@@.jpg"], ["--max-heading-deg", "30"],
                                         r"--max-heading-deg needs every image's heading, but the heading field of "
                                         r".*q/@584301.00@4477400.00@17@T@@@p9@@@@@@@@.jpg is empty"),
    "an image without a name": (["stray.jpg"], [], r"q/stray.jpg: the name holds no position, and --queries .*q has "
                                                   r"no poses.csv"),
}


@pytest.mark.parametrize("case", list(NAMED_CASES))
def test_eval_refuses_bad_downloader_names(case, visual_ckpt, tmp_path, capsys):
    extra, flags, message = NAMED_CASES[case]
    _named(tmp_path / "db", GOOD)
    _named(tmp_path / "q", GOOD[:1] + extra)
    msg = run_cli(["eval", "--ckpt", str(visual_ckpt), "--database", str(tmp_path / "db"), "--queries",
                   str(tmp_path / "q"), "--out", str(tmp_path / "r.json"), "--no-progress", *flags], capsys)
    assert msg.startswith("bev2pr eval: ") and "\n" not in msg.strip(), msg
    assert re.search(message, msg), msg
    assert not (tmp_path / "r.json").exists()


def test_eval_dataset_layout_and_cameras(visual_ckpt, fitted, tmp_path, capsys):
    root = tmp_path / "set"
    _named(root / "images" / "test" / "database", GOOD)
    _named(root / "images" / "test" / "queries", GOOD[1:])
    _named(root / "images" / "val" / "database", GOOD)
    base = ["eval", "--ckpt", str(visual_ckpt), "--out", str(tmp_path / "r.json"), "--no-progress"]
    for flags, message in (
            (["--dataset", str(root), "--database", str(root)], r"give --dataset ROOT or --database DIR --queries "
                                                                r"DIR, not both"),
            (["--dataset", str(root), "--split", "train"], r"--dataset .*set has no .*set/images/train \(the layout "
                                                           r"is ROOT/images/<split>/database and ROOT/images/<split>/"
                                                           r"queries\); its splits: test, val"),
            (["--dataset", str(root), "--split", "val"], r"--dataset .*set has no .*set/images/val/queries; the "
                                                         r"layout is ROOT/images/<split>/database and"),
            (["--database", str(root)], r"give --queries DIR \(or --dataset ROOT"),
            (["--split", "test", "--database", str(root), "--queries", str(root)], r"--split names a split of "
                                                                                   r"--dataset ROOT")):
        msg = run_cli([*base, *flags], capsys)
        assert re.search(message, msg), msg
    # Names of another zone than the other folder's; a poses.csv folder beside a folder of names.
    _named(tmp_path / "other", [n.replace("@17@T@", "@17@G@") for n in GOOD])
    msg = run_cli([*base, "--database", str(root / "images" / "test" / "database"), "--queries",
                   str(tmp_path / "other")], capsys)
    assert re.search(r"database/@584300.00@.* is in UTM zone 17 \(northern hemisphere\) but .*other/@584300.00@.* "
                     r"in zone 17 \(southern hemisphere\): the database and the queries must lie in one zone", msg)
    csv = _named(tmp_path / "csv", ["0.png"])
    (csv / "poses.csv").write_text("image,x,y\n0.png,584300,4477400\n")
    msg = run_cli([*base, "--database", str(root / "images" / "test" / "database"), "--queries", str(csv)], capsys)
    assert "give both folders in one format" in msg
    # A visual-only model needs no camera; a BEV model on names without calibration is refused, naming --camera.
    assert cli_main([*base, "--dataset", str(root)]) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["queries"]["counted"] == 2 and res["recall"]["recall@1"] >= 0 and res["database"]["images"] == 3
    ckpt, _ = fitted
    msg = run_cli(["eval", "--ckpt", str(ckpt), "--dataset", str(root), "--out", str(tmp_path / "b.json"),
                   "--no-progress"], capsys)
    assert re.search(r"has the structural \(BEV\) stream, which needs each image's camera, and --database .*database "
                     r"has none: give --camera camera.json \(for both folders\), or put a camera.json in the folder; a "
                     r"camera.json holds the camera's intrinsics and its pose above the ground: \{\"width\": W, "
                     r"\"height\": H, \"camera_intrinsic\"", msg), msg
    assert "poses.csv" not in msg


def test_place_build_reads_downloader_names(visual_ckpt, tmp_path):
    from bev2pr.place import PlaceDatabase

    folder = _named(tmp_path / "names", GOOD[:2] + ["@584310.50@4477401.25@17@T@@@p7@@180@@@@@@.jpg"])
    assert cli_main(["place", "build", "--ckpt", str(visual_ckpt), "--images", str(folder), "--out",
                     str(tmp_path / "db"), "--no-progress"]) == 0
    db = PlaceDatabase.load(tmp_path / "db")
    assert db.tokens == sorted(GOOD[:2] + ["@584310.50@4477401.25@17@T@@@p7@@180@@@@@@.jpg"])
    # x, y = UTM east, north; compass 90 (east) → 0°, 180 (south) → −90° counter-clockwise from east.
    assert np.allclose(db.poses, [[584300, 4477400, 0], [584302, 4477400, 0], [584310.5, 4477401.25, -90]])
    assert db.manifest["sources"][0]["format"] == "vpr-datasets-downloader"
