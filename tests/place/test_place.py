"""The place database: round trips against a numpy brute force, every index type, the manifest, refusals, atomic
saves; ``bev2pr place build|add`` and ``bev2pr query`` on the tiny world with a tiny Stage II checkpoint."""
import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from bev2pr.app.cli import main as cli_main
from bev2pr.place import PlaceDatabase, PlaceDatabaseError, parse_index_type
from bev2pr.utils.io import OUTPUT_MARKER, OutputExistsError
from helpers import TINY_VPR

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def clustered(n: int, queries: int = 0, dim: int = 32, clusters: int = 40, seed: int = 0, spread: float = 0.35):
    """``n`` descriptors and ``queries`` queries around the same ``clusters`` random centres."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((clusters, dim))
    x = (centres[rng.integers(0, clusters, n + queries)] + spread * rng.standard_normal((n + queries, dim)))
    return x[:n].astype(np.float32), x[n:].astype(np.float32)


def brute_force(x: np.ndarray, q: np.ndarray, k: int):
    """Euclidean distances and rows of the ``k`` nearest, in float64 numpy."""
    d = np.sqrt(((q[:, None, :].astype(np.float64) - x[None].astype(np.float64)) ** 2).sum(-1))
    ids = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, ids, 1), ids


def overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Mean fraction of each row of ``b`` found in the same row of ``a`` (recall@k against brute force)."""
    return float(np.mean([len(set(x) & set(y)) / len(y) for x, y in zip(a, b)]))


def tokens(n: int, start: int = 0, prefix: str = "p") -> list[str]:
    return [f"{prefix}{i:05d}" for i in range(start, start + n)]


def test_round_trip_matches_brute_force(tmp_path):
    x, q = clustered(1500, 20)
    rng = np.random.default_rng(2)
    poses = rng.uniform(-100, 100, (1500, 3))
    db = PlaceDatabase.create(tmp_path / "db", 32)
    db.add(x[:1000], tokens(1000), poses[:1000], scene=[f"s{i % 7}" for i in range(1000)])
    db.add(x[1000:1200], tokens(200, 1000), poses[1000:1200, :2])  # no heading: NaN
    before = db.search(q, 10)
    d, ids = brute_force(x[:1200], q, 10)
    assert np.array_equal(before.ids, ids)
    assert np.allclose(before.distances, d, rtol=1e-4, atol=1e-4)
    db.save()
    again = PlaceDatabase.load(tmp_path / "db")
    assert isinstance(again.descriptors, np.memmap) and isinstance(again.places, np.memmap)
    after = again.search(q, 10)
    assert np.array_equal(after.ids, before.ids) and np.allclose(after.distances, before.distances)
    p = again.place(1001)
    assert p["token"] == "p01001" and p["heading_deg"] is None and p["x"] == pytest.approx(poses[1001, 0])
    assert again.place(3)["scene"] == "s3" and again.place(3)["heading_deg"] == pytest.approx(poses[3, 2])
    again.add(x[1200:], tokens(300, 1200))
    again.save()
    third = PlaceDatabase.load(tmp_path / "db")
    assert len(third) == 1500 and third.tokens == tokens(1500)
    d, ids = brute_force(x, q, 10)
    assert np.array_equal(third.search(q, 10).ids, ids)
    assert np.allclose(third.poses[:1000], poses[:1000])
    far = third.search(q[:2], 2000)  # more than it holds: padded
    assert (far.ids[:, 1500:] == -1).all() and np.isinf(far.distances[:, 1500:]).all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db"]  # no temporary left beside it


@pytest.mark.filterwarnings("ignore:training the ivf16,pq8 index:RuntimeWarning")  # PQ advises 9984: tested below
@pytest.mark.parametrize("kind", ["ivf16,flat", "ivf16,pq8", "hnsw16"])
def test_every_index_type_against_brute_force(tmp_path, kind):
    x, q = clustered(4000, 50)
    _, exact = brute_force(x, q, 10)
    options = {"ivf16,flat": {"nprobe": 4}, "ivf16,pq8": {"nprobe": 4, "rerank": 100}, "hnsw16": {"ef_search": 64}}
    db = PlaceDatabase.create(tmp_path / "db", 32, kind, **options[kind])
    db.add(x, tokens(4000))
    res = db.search(q, 10)
    assert overlap(res.ids, exact) >= 0.9, kind
    # The distances returned are exact ones (PQ re-ranked against the stored descriptors; flat codes otherwise).
    true = np.sqrt(((x[res.ids].astype(np.float64) - q[:, None].astype(np.float64)) ** 2).sum(-1))
    assert np.allclose(res.distances, true, rtol=1e-4, atol=1e-4)
    assert (np.diff(res.distances, axis=1) >= 0).all()
    if kind.startswith("ivf"):  # every list visited = exhaustive
        assert overlap(db.search(q, 10, nprobe=16, **({"rerank": 4000} if "pq" in kind else {})).ids, exact) == 1.0
    db.save()
    loaded = PlaceDatabase.load(tmp_path / "db")  # index memory-mapped
    assert np.array_equal(loaded.search(q, 10).ids, res.ids)
    loaded.add(q, tokens(50, prefix="q"))  # a memory-mapped index is read back before it grows
    # HNSW is approximate and its multithreaded add is not deterministic: a deep search finds each added copy.
    deep = {"ef_search": 1024} if kind.startswith("hnsw") else {}
    hit = loaded.search(q, 1, **deep)
    assert np.array_equal(hit.ids[:, 0], 4000 + np.arange(50)) and np.allclose(hit.distances[:, 0], 0, atol=1e-3)
    loaded.save()
    assert len(PlaceDatabase.load(tmp_path / "db")) == 4050
    in_memory = PlaceDatabase.load(tmp_path / "db", mmap=False)
    assert in_memory.search(q[:3], 1, **deep).ids[:, 0].tolist() == [4000, 4001, 4002]


def test_manifest_and_marker(tmp_path):
    x, _ = clustered(600)
    model = {"sha256": "ab" * 32, "checkpoint": "/x/last.ckpt"}
    db = PlaceDatabase.create(tmp_path / "db", 32, "ivf8,pq4", model=model)
    db.add(x, tokens(600), model_sha256="ab" * 32, source={"kind": "test"})
    with pytest.warns(RuntimeWarning, match=r"training the ivf8,pq4 index on 600 descriptors; faiss advises at least "
                                            r"9984 .* nlist ≤ 15"):
        db.save()
    m = json.loads((tmp_path / "db" / "manifest.json").read_text())
    assert m["format"] == 1 and m["dim"] == 32 and m["count"] == 600 and m["metric"] == "l2"
    assert m["index"]["type"] == "ivf8,pq4" and m["index"]["trained_on"] == 600 and m["index"]["file"] == "index.faiss"
    assert m["search"] == {"nprobe": 1, "ef_search": None, "rerank": 400}
    assert m["model"] == model and m["sources"] == [{"kind": "test"}]
    marker = json.loads((tmp_path / "db" / OUTPUT_MARKER).read_text())
    assert marker["command"] == "place"
    assert marker["entries"] == ["descriptors.npy", "index.faiss", "manifest.json", "places.npy"]
    assert parse_index_type("IVF1024, PQ64", 640).m == 64 and str(parse_index_type("hnsw32")) == "hnsw32"


def test_refusals(tmp_path):
    x, _ = clustered(300)
    db = PlaceDatabase.create(tmp_path / "db", 32, model={"sha256": "aa" * 32})
    db.add(x[:100], tokens(100), model_sha256="aa" * 32)
    with pytest.raises(PlaceDatabaseError, match=r"descriptors are 16-d but the database holds 32-d"):
        db.add(x[:5, :16], tokens(5, 500), model_sha256="aa" * 32)
    with pytest.raises(PlaceDatabaseError, match=r"model bbbbbbbbbbbb cannot join .* model aaaaaaaaaaaa"):
        db.add(x[100:105], tokens(5, 100), model_sha256="bb" * 32)
    with pytest.raises(PlaceDatabaseError, match=r"5 of the 5 places to add are in the database already .*p00000"):
        db.add(x[:5], tokens(5), model_sha256="aa" * 32)
    assert db.add(x[:5], tokens(5), model_sha256="aa" * 32, skip_existing=True).tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(PlaceDatabaseError, match=r"token 'z' appears 2 times"):
        db.add(x[:2], ["z", "z"], model_sha256="aa" * 32)
    bad = x[100:103].copy()
    bad[1, 3] = np.nan
    with pytest.raises(PlaceDatabaseError, match=r"1 of 3 descriptors hold NaN"):
        db.add(bad, tokens(3, 100), model_sha256="aa" * 32)
    with pytest.raises(PlaceDatabaseError, match=r"queries are 31-d"):
        db.search(x[:1, :31])
    with pytest.raises(PlaceDatabaseError, match=r"nprobe applies to ivf.*this database's index is flat"):
        db.search(x[:1], nprobe=4)
    with pytest.raises(PlaceDatabaseError, match=r"rerank does not apply to index type ivf4,flat"):
        PlaceDatabase.create(tmp_path / "other", 32, "ivf4,flat", rerank=10)
    with pytest.raises(PlaceDatabaseError, match=r"unknown index type 'ivfpq'; valid index types: flat, ivf<nlist>"):
        PlaceDatabase.create(tmp_path / "other", 32, "ivfpq")
    with pytest.raises(PlaceDatabaseError, match=r"pq<m> needs m ≥ 1 dividing the descriptor size 32 \(e.g. 8, 16"):
        PlaceDatabase.create(tmp_path / "other", 32, "ivf4,pq5")
    small = PlaceDatabase.create(tmp_path / "small", 32, "ivf64,flat")
    small.add(x[:30], tokens(30))
    with pytest.raises(PlaceDatabaseError, match=r"ivf64,flat needs at least 64 descriptors to train.* holds 30"):
        small.save()
    assert not (tmp_path / "small").exists()
    db.save()
    with pytest.raises(OutputExistsError, match=r"already holds an output of `bev2pr place`; pass --overwrite"):
        PlaceDatabase.create(tmp_path / "db", 32)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError, match=r"not an output of `bev2pr place`"):
        PlaceDatabase.create(tmp_path / "mine", 32)
    with pytest.raises(PlaceDatabaseError, match=r"mine is not a place database \(no manifest.json"):
        PlaceDatabase.load(tmp_path / "mine")
    m = json.loads((tmp_path / "db" / "manifest.json").read_text())
    (tmp_path / "db" / "manifest.json").write_text(json.dumps({**m, "count": 7}))
    with pytest.raises(PlaceDatabaseError, match=r"inconsistent: manifest.json says 7 × 32-d, descriptors.npy holds"):
        PlaceDatabase.load(tmp_path / "db")


def test_failed_save_leaves_the_old_database(tmp_path, monkeypatch):
    import bev2pr.place.database as database

    x, _ = clustered(800)
    db = PlaceDatabase.create(tmp_path / "db", 32, "ivf8,flat")
    db.add(x[:500], tokens(500))
    db.save()
    db = PlaceDatabase.load(tmp_path / "db")
    db.add(x[500:], tokens(300, 500))

    def broken(index, path):
        open(path, "wb").write(b"half")  # a file half-written, then the failure
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(database.faiss, "write_index", broken)
    with pytest.raises(OSError, match="No space left"):
        db.save()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db"]  # no partial folder left
    old = PlaceDatabase.load(tmp_path / "db")
    assert len(old) == 500 and old.search(x[:1], 1).ids[0, 0] == 0
    monkeypatch.undo()
    db.save()
    assert len(PlaceDatabase.load(tmp_path / "db")) == 800


def test_the_database_imports_no_model_and_no_dataset():
    code = ("import sys\nimport bev2pr.place.database\n"
            "print(sorted(m for m in ('torch', 'lightning', 'bev2pr.vpr', 'bev2pr.data', 'nuscenes', 'cv2') "
            "if m in sys.modules))\n"
            "import contextlib, io\nfrom bev2pr.app.cli import main\n"
            "for argv in (['place', '--help'], ['place', 'build', '--help'], ['query', '--help']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "        main(argv)\n"
            "print(sorted(m for m in ('torch', 'lightning', 'cv2', 'scipy', 'matplotlib', 'timm', 'faiss') "
            "if m in sys.modules and m != 'faiss'))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "[]"], out.stdout


# --- with a model: bev2pr place build|add and bev2pr query ---------------------------------------------------

def _stage2(stage1, dm, path, seed):
    from bev2pr.vpr import BEV2PRModule

    torch.manual_seed(seed)
    module = BEV2PRModule(str(stage1), **TINY_VPR, pictures=0)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": dict(dm.hparams)}, path)
    return path


@pytest.fixture(scope="module")
def stage2_ckpt(stage1_ckpt, vpr_data, tmp_path_factory):
    """A (randomly initialised) tiny Stage II checkpoint with its DataModule's settings, as `bev2pr vpr fit` saves."""
    return _stage2(stage1_ckpt, vpr_data, tmp_path_factory.mktemp("stage2") / "last.ckpt", seed=0)


@pytest.fixture(scope="module")
def test_db(stage2_ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("place") / "db"
    assert cli_main(["place", "build", "--ckpt", str(stage2_ckpt), "--out", str(out), "--no-progress"]) == 0
    return out


def _independent_descriptors(stage2_ckpt, dm, rows):
    """Descriptors of index rows through the DataModule's test images and the module's forward, batch by batch."""
    from bev2pr.vpr import BEV2PRModule

    ckpt = torch.load(stage2_ckpt, weights_only=True)
    module = BEV2PRModule(**{**ckpt["hyper_parameters"], "pictures": 0})
    module.load_state_dict(ckpt["state_dict"])
    module.eval()
    items = [dm.images.item(int(r)) for r in rows]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
    with torch.no_grad():
        return module.net(batch["image"], *(batch[k] for k in ("intrinsics", "post_rot", "post_tran",
                                                                "bev_from_camera"))).fused.numpy()


def test_build_holds_the_test_split(test_db, stage2_ckpt, vpr_data):
    db = PlaceDatabase.load(test_db)
    rows = vpr_data.index.rows("test")
    assert db.tokens == vpr_data.index.tokens[rows].tolist()
    assert np.allclose(db.poses[:, 0], vpr_data.index["x"][rows]) and np.allclose(db.poses[:, 2],
                                                                                   vpr_data.index["heading_deg"][rows])
    assert np.allclose(db.descriptors, _independent_descriptors(stage2_ckpt, vpr_data, rows), atol=1e-5)
    m = db.manifest
    assert m["model"]["checkpoint"] == str(stage2_ckpt) and m["model"]["transform"]["size"] == [176, 64]
    assert m["sources"][0]["kind"] == "index" and m["sources"][0]["split"] == "test"
    assert m["index"]["type"] == "flat" and m["dim"] == 48


def test_query_json_and_picture(test_db, vpr_data, tmp_path, capsys):
    db = PlaceDatabase.load(test_db)
    index, test = vpr_data.index, vpr_data.index.rows("test")
    image = vpr_data.samples.image_path(int(test[2]))  # an image of the database's dataroot
    train_token = index.tokens[index.rows("train")[0]]  # a sample token outside the database
    pic = tmp_path / "q.png"
    assert cli_main(["query", "--db", str(test_db), str(image), train_token, "-k", "4", "--json",
                     "--picture", str(pic)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["k"] == 4 and out["index"] == "flat" and len(out["queries"]) == 2
    first, second = out["queries"]
    assert first["token"] == index.tokens[test[2]] and first["pose"]["x"] == pytest.approx(index["x"][test[2]])
    assert first["matches"][0]["token"] == first["token"] and first["matches"][0]["distance"] < 1e-3
    assert first["matches"][0]["same_place"] is True
    train_row = index.rows("train")[0]
    q = np.stack([db.descriptors[2], _independent_descriptors_of(db, vpr_data, train_row)])
    d, ids = brute_force(np.asarray(db.descriptors), q, 4)
    for res, want, dist in zip(out["queries"], ids, d):
        assert [m["id"] for m in res["matches"]] == want.tolist()
        assert np.allclose([m["distance"] for m in res["matches"]], dist, atol=1e-4)
        assert [m["rank"] for m in res["matches"]] == [1, 2, 3, 4]
    assert second["scene"] == index["scene_name"][train_row]
    for m in second["matches"]:  # the index's positive rule, recomputed
        turn = abs((m["heading_deg"] - second["pose"]["heading_deg"] + 180) % 360 - 180)
        near = np.hypot(m["x"] - second["pose"]["x"], m["y"] - second["pose"]["y"]) < 10 and turn < 30
        assert m["same_place"] == bool(near and m["location"] == second["location"])
    assert pic.read_bytes()[:8] == PNG_MAGIC
    img = cv2.imread(str(pic))
    assert img.shape[0] == 2 * (96 + 8) + 6  # two rows of 96-pixel tiles with 4-pixel frames, a 6-pixel gap
    with pytest.raises(SystemExit, match=r"--picture .* exists; pass --overwrite"):
        cli_main(["query", "--db", str(test_db), str(image), "--picture", str(pic)])
    assert cli_main(["query", "--db", str(test_db), train_token, "--exclude-scene", "-k", "3"]) == 0
    table = capsys.readouterr().out
    assert f"query {train_token} (sample {train_token}" in table and "same place" in table
    assert len([line for line in table.splitlines() if line.strip()[:1].isdigit()]) == 3


def _independent_descriptors_of(db, dm, row):
    return _independent_descriptors(db.model["checkpoint"], dm, [row])[0]


def test_foreign_image_needs_a_camera(test_db, vpr_data, tmp_path, capsys):
    test = vpr_data.index.rows("test")
    token = vpr_data.index.tokens[test[1]]
    foreign = tmp_path / "elsewhere.jpg"
    shutil.copy(vpr_data.samples.image_path(int(test[1])), foreign)
    with pytest.raises(SystemExit, match=r"not an image of the database's sources .* needs its camera: give "
                                         r"--camera-from TOKEN"):
        cli_main(["query", "--db", str(test_db), str(foreign)])
    assert cli_main(["query", "--db", str(test_db), str(foreign), "--camera-from", token, "--json", "-k", "2",
                     "--picture", str(tmp_path / "f.png")]) == 0
    res = json.loads(capsys.readouterr().out)["queries"][0]
    assert res["token"] is None and res["pose"] is None
    assert res["matches"][0]["token"] == token and res["matches"][0]["distance"] < 1e-3  # the same pixels and camera
    assert res["matches"][0]["same_place"] is None  # no pose: not judged (a grey frame)
    frame = cv2.imread(str(tmp_path / "f.png"))[50, -3]  # the right edge of the last tile's frame, BGR
    assert frame.tolist() == [150, 150, 150]
    with pytest.raises(SystemExit, match=r"neither an image file nor a sample token of the database's index"):
        cli_main(["query", "--db", str(test_db), "no-such-token"])
    with pytest.raises(SystemExit, match=r"--nprobe does not apply to the index of .*, which is flat"):
        cli_main(["query", "--db", str(test_db), token, "--nprobe", "3"])


def test_add_and_refuse_another_model(test_db, stage1_ckpt, stage2_ckpt, vpr_data, tmp_path, capsys):
    db_path = tmp_path / "db"
    shutil.copytree(test_db, db_path)
    n_test, n_train = len(vpr_data.index.rows("test")), len(vpr_data.index.rows("train"))
    assert cli_main(["place", "add", "--db", str(db_path), "--split", "train", "--no-progress"]) == 0
    assert f"added {n_train} places" in capsys.readouterr().out
    db = PlaceDatabase.load(db_path)
    assert len(db) == n_test + n_train and [s["split"] for s in db.manifest["sources"]] == ["test", "train"]
    with pytest.raises(SystemExit, match=r"in the database already .* pass skip_existing=True \(--skip-existing\)"):
        cli_main(["place", "add", "--db", str(db_path), "--split", "all", "--no-progress"])
    assert cli_main(["place", "add", "--db", str(db_path), "--split", "test", "--skip-existing", "--no-progress"]) == 0
    assert "nothing new to add" in capsys.readouterr().out
    other = _stage2(stage1_ckpt, vpr_data, tmp_path / "other.ckpt", seed=1)
    with pytest.raises(SystemExit, match=r"other.ckpt is not the model of .*descriptors of two models cannot be "
                                         r"compared"):
        cli_main(["place", "add", "--db", str(db_path), "--ckpt", str(other), "--split", "bev_only"])
    assert len(PlaceDatabase.load(db_path)) == n_test + n_train
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db", "other.ckpt"]
    assert cli_main(["place", "info", "--db", str(db_path)]) == 0
    assert f"{n_test + n_train} places, 48-d descriptors, index flat" in capsys.readouterr().out


def test_build_from_predictions_and_from_an_image_folder(test_db, stage2_ckpt, vpr_data, tmp_path):
    db = PlaceDatabase.load(test_db)
    pred = tmp_path / "predictions"
    pred.mkdir()
    np.save(pred / "descriptors.npy", np.asarray(db.descriptors))
    (pred / "tokens.csv").write_text("token\n" + "\n".join(db.tokens) + "\n")
    assert cli_main(["place", "build", "--ckpt", str(stage2_ckpt), "--predictions", str(pred), "--out",
                     str(tmp_path / "p"), "--no-progress"]) == 0
    assert np.array_equal(PlaceDatabase.load(tmp_path / "p").descriptors, db.descriptors)
    np.save(pred / "descriptors.npy", np.random.default_rng(0).standard_normal(db.descriptors.shape).astype("f4"))
    with pytest.raises(SystemExit, match=r"was not predicted by .*last.ckpt: sample .* differs by"):
        cli_main(["place", "build", "--ckpt", str(stage2_ckpt), "--predictions", str(pred), "--out",
                  str(tmp_path / "p2"), "--no-progress"])
    # Three test images in a folder with poses.csv and the camera of their rig: the same descriptors as from the index.
    s, rows = vpr_data.samples, vpr_data.index.rows("test")[:3]
    folder = tmp_path / "images"
    folder.mkdir()
    lines = ["image,x,y,heading_deg,token"]
    for r in rows:
        shutil.copy(s.image_path(int(r)), folder / f"{s.token[r]}.jpg")
        lines.append(f"{s.token[r]}.jpg,{vpr_data.index['x'][r]},{vpr_data.index['y'][r]},,{s.token[r]}")
    (folder / "poses.csv").write_text("\n".join(lines) + "\n")
    from pyquaternion import Quaternion

    r0 = int(rows[0])  # the camera of the first image (the tiny world's logs differ in pitch): its descriptor matches
    camera = {"width": int(s.width[r0]), "height": int(s.height[r0]), "camera_intrinsic": s.intrinsics[r0].tolist(),
              "rotation": Quaternion(matrix=s.rotation[r0], atol=1e-6).elements.tolist(),
              "translation": s.translation[r0].tolist()}
    (tmp_path / "camera.json").write_text(json.dumps(camera))
    with pytest.raises(SystemExit, match=r"structural \(BEV\) stream, which needs each image's camera: give --camera"):
        cli_main(["place", "build", "--ckpt", str(stage2_ckpt), "--images", str(folder), "--out", str(tmp_path / "i")])
    assert cli_main(["place", "build", "--ckpt", str(stage2_ckpt), "--images", str(folder), "--camera",
                     str(tmp_path / "camera.json"), "--out", str(tmp_path / "i"), "--no-progress"]) == 0
    folder_db = PlaceDatabase.load(tmp_path / "i")
    assert folder_db.tokens == s.token[rows].tolist() and np.isnan(folder_db.poses[:, 2]).all()
    assert np.allclose(folder_db.descriptors[0], db.descriptors[0], atol=1e-5)
    (tmp_path / "bad.json").write_text(json.dumps({k: v for k, v in camera.items() if k != "rotation"}))
    with pytest.raises(SystemExit, match=r"camera file .*bad.json lacks 'rotation'"):
        cli_main(["place", "build", "--ckpt", str(stage2_ckpt), "--images", str(folder), "--camera",
                  str(tmp_path / "bad.json"), "--out", str(tmp_path / "i2")])
    (folder / "poses.csv").write_text("image,x,y,heading_deg\nmissing.jpg,1,2,3\n")
    with pytest.raises(SystemExit, match=r"poses.csv: line 2: image 'missing.jpg' is not a file under"):
        cli_main(["place", "build", "--ckpt", str(stage2_ckpt), "--images", str(folder), "--camera",
                  str(tmp_path / "camera.json"), "--out", str(tmp_path / "i3")])
