"""``bev2pr report``: the table's numbers against a brute-force recall, the Δ row, the pictures, bad input."""
import csv
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from bev2pr.app.cli import main as cli_main
from bev2pr.app.report.figures import PAIR_KINDS, SINGLE_KINDS, spread
from bev2pr.data import BEVGroundTruth, IndexConfig, RasterConfig, VPRIndex
from bev2pr.eval.pictures import text_band
from bev2pr.protocol import CONDITIONS
from bev2pr.report import (
    RECALL_N,
    choice_lines,
    choose_examples,
    find_run,
    find_stage1_run,
    load_bev_examples,
    load_run,
    load_runs,
    plot_bev,
    plot_retrievals,
    recall_curves,
    results_csv,
    results_table,
    retrievals,
)
from bev2pr.runs import RunFolderError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _config(dm, index_dir, aggregator: str, structural: bool, name: str) -> dict:
    return {"seed_everything": 0,
            "trainer": {"logger": {"class_path": "lightning.pytorch.loggers.TensorBoardLogger",
                                   "init_args": {"save_dir": "runs", "name": name, "version": None}}},
            "model": {"stage1_checkpoint": None, "aggregator": aggregator, "structural": structural},
            "data": {"dataroot": dm.dataroot, "version": "v1.0-trainval", "index_dir": str(index_dir),
                     "index": dataclasses.asdict(IndexConfig()), "predict_split": "test"}}


def _make_run(folder: Path, cfg: dict, tokens=None, desc=None) -> Path:
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text("# lightning.pytorch==2.6.6\n" + yaml.safe_dump(cfg, sort_keys=False))
    if desc is not None:
        (folder / "predictions").mkdir()
        np.save(folder / "predictions" / "descriptors.npy", np.asarray(desc, np.float32))
        (folder / "predictions" / "tokens.csv").write_text("token\n" + "\n".join(tokens) + "\n")
    return folder


def _position_descriptors(index, rows, rng, noise):
    """Descriptors that follow the image position and heading (positives are near), plus noise."""
    h = np.deg2rad(index["heading_deg"][rows])
    d = np.stack([index["x"][rows] / 10, index["y"][rows] / 10, 2 * np.cos(h), 2 * np.sin(h)], axis=1)
    return d + noise * rng.standard_normal(d.shape)


@pytest.fixture(scope="module")
def index_dir(vpr_data, tmp_path_factory) -> Path:
    """The tiny world's index with train and test merged into one test split: its test split alone holds no hard
    query, the merged one holds hard and semi-hard ones (positives stay within one split, so they all hold)."""
    tiny = vpr_data.index
    split = np.where(tiny["split"] == "train", "test", tiny["split"])
    meta = {**tiny.meta, "config": dataclasses.asdict(tiny.config)}  # as meta.json holds it
    merged = VPRIndex(tiny.config, {**tiny.columns, "split": split}, tiny.positives, meta)
    return merged.save(tmp_path_factory.mktemp("report-index") / "index")


@pytest.fixture(scope="module")
def index(index_dir) -> VPRIndex:
    return VPRIndex.load(index_dir)


@pytest.fixture(scope="module")
def runs(vpr_data, index, index_dir, tmp_path_factory):
    """runs/vpr_convap/version_0 (random descriptors of the test split, index order) and runs/vpr_convap_bev with
    version_0 (random), version_1 (position descriptors of *every* split, shuffled: the newest with predictions)
    and version_2 (no predictions yet)."""
    root = tmp_path_factory.mktemp("report") / "runs"
    rng = np.random.default_rng(0)
    test = index.rows("test")
    a = _make_run(root / "vpr_convap" / "version_0", _config(vpr_data, index_dir, "convap", False, "vpr_convap"),
                  index.tokens[test], rng.standard_normal((len(test), 16)))
    bev = _config(vpr_data, index_dir, "convap", True, "vpr_convap_bev")
    _make_run(root / "vpr_convap_bev" / "version_0", bev, index.tokens[test], rng.standard_normal((len(test), 16)))
    every = rng.permutation(len(index))
    b = _make_run(root / "vpr_convap_bev" / "version_1", bev, index.tokens[every],
                  _position_descriptors(index, every, rng, 1.5))
    _make_run(root / "vpr_convap_bev" / "version_2", bev)
    return {"root": root, "without": a, "with": b, "with_name": root / "vpr_convap_bev"}


def _descriptors_of(run_dir: Path, index) -> dict[int, np.ndarray]:
    desc = np.load(run_dir / "predictions" / "descriptors.npy")
    tokens = (run_dir / "predictions" / "tokens.csv").read_text().split()[1:]
    row_of = {t: i for i, t in enumerate(index.tokens)}
    return {row_of[t]: d for t, d in zip(tokens, desc)}


def brute_force(run_dir: Path, index) -> dict[tuple[str, int], float]:
    """Recall@k in percent by hand: every test query with a test positive ranks all other test samples of other
    scenes by L2 distance; a success at k when one of the first k is a positive."""
    desc = _descriptors_of(run_dir, index)
    test = [int(r) for r in index.rows("test")]
    pos = {(int(q), int(p)) for q, p in index.positives}
    scene, diff = index["scene_name"], index["difficulty"]
    first_hit: list[tuple[str, float]] = []
    for q in test:
        if not any((q, c) in pos for c in test):
            continue
        cand = sorted((c for c in test if scene[c] != scene[q]), key=lambda c: float(np.sum((desc[c] - desc[q]) ** 2)))
        first = next((i for i, c in enumerate(cand) if (q, c) in pos), np.inf)
        first_hit.append((str(diff[q]), first))
    out = {}
    for k in RECALL_N:
        for subset in ("whole", "easy", "semi_hard", "hard"):
            hits = [f < k for d, f in first_hit if subset in ("whole", d)]
            out[subset, k] = 100.0 * float(np.mean(hits)) if hits else float("nan")
    return out


def test_recall_matches_brute_force(runs, index):
    loaded = load_runs([runs["without"], runs["with_name"]])
    assert loaded[1].path == runs["with"]  # the newest version holding descriptors
    assert [r.name for r in loaded] == ["Conv-AP w/o BEV", "Conv-AP w/ BEV"]
    assert loaded[0].queries() > 0 and loaded[0].queries("hard") > 0
    for run, folder in zip(loaded, (runs["without"], runs["with"])):
        ref = brute_force(folder, index)
        curves = recall_curves(run)
        for subset, curve in curves.items():
            assert curve.shape == (len(RECALL_N),)
            np.testing.assert_allclose(curve, [ref[subset, k] for k in RECALL_N], atol=1e-9, equal_nan=True)
        np.testing.assert_array_equal(run.rows, index.rows("test"))  # other splits dropped, each row once
    assert loaded[1].recall_at("whole", 1) > loaded[0].recall_at("whole", 1)  # position descriptors beat noise


def test_table_and_delta(runs, index):
    a, b = load_runs([runs["without"], runs["with"]])
    ref_a, ref_b = brute_force(runs["without"], index), brute_force(runs["with"], index)
    rows = list(csv.DictReader(results_csv([a, b]).splitlines()))
    assert [r["method"] for r in rows] == ["Conv-AP w/o BEV", "Conv-AP w/ BEV", "Δ Conv-AP (w/ − w/o BEV)"]
    for subset in ("whole", "easy", "hard", "semi_hard"):
        for k in (1, 5, 10):
            col = f"{subset}_R@{k}"
            for row, want in ((rows[0], ref_a[subset, k]), (rows[1], ref_b[subset, k]),
                              (rows[2], ref_b[subset, k] - ref_a[subset, k])):
                assert float(row[col]) == pytest.approx(want, abs=1e-4, nan_ok=True)
    assert rows[0]["structural"] == "false" and rows[1]["structural"] == "true" and rows[2]["run"] == ""
    table = results_table([a, b])
    header = table.splitlines()[0]
    assert header.index("Whole R@1") < header.index("E R@1") < header.index("H R@1") < header.index("SH R@1")
    line = next(t for t in table.splitlines() if t.startswith("| Conv-AP w/ BEV |"))
    assert line.split("|")[2].strip() == f"{ref_b['whole', 1]:.1f}"
    delta = next(t for t in table.splitlines() if t.startswith("| Δ"))
    assert delta.split("|")[2].strip() == f"{ref_b['whole', 1] - ref_a['whole', 1]:+.1f}"
    # No pair of one aggregator: no Δ row.
    assert "Δ" not in results_table([b])
    assert "Δ" not in results_table([a, load_run(runs["without"], name="again")])


def _ranked_by_hand(desc, index, q):
    test = [int(r) for r in index.rows("test")]
    cand = [c for c in test if index["scene_name"][c] != index["scene_name"][q]]
    return sorted(cand, key=lambda c: float(np.sum((desc[c] - desc[q]) ** 2)))


def test_retrievals_brute_force(runs, index):
    run = load_run(runs["with"])
    qs = run.rankings.query[::3]
    top, is_pos = retrievals(run, qs, 5)
    desc = _descriptors_of(runs["with"], index)
    pos = {(int(q), int(p)) for q, p in index.positives}
    for q, got, got_pos in zip(qs, top, is_pos):
        cand = _ranked_by_hand(desc, index, q)
        assert got.tolist()[:len(cand[:5])] == cand[:5]
        assert got_pos.tolist()[:len(cand[:5])] == [(int(q), c) in pos for c in cand[:5]]


def test_spread_takes_turns_and_the_middle_of_equal_parts():
    difficulty = np.array(["hard"] * 6 + ["easy"] * 4)
    rows = np.arange(10)
    # hard, easy, hard: 2 hard rows, the middles of [0..2] and [3..5]; 1 easy, the middle of [6..9]
    assert spread(rows, difficulty, 3).tolist() == [1, 4, 8]
    assert spread(rows, difficulty, 1).tolist() == [3]
    assert spread(rows[:2], difficulty, 5).tolist() == [0, 1]  # fewer than asked: all
    assert spread(rows[:0], difficulty, 2).tolist() == []


def test_example_choice_against_brute_force(runs, index, tmp_path):
    """The kinds of retrieval_examples.png are R@1 of each run by hand; the report says what it shows."""
    without, with_ = load_runs([runs["without"], runs["with"]])
    choice = choose_examples([without, with_], n=2)
    assert choice.runs == (without, with_) and [k for k, _ in choice.kinds] == [k for k, _ in PAIR_KINDS]
    pos = {(int(q), int(p)) for q, p in index.positives}
    hit = {}
    for name, folder in (("without", runs["without"]), ("with", runs["with"])):
        desc = _descriptors_of(folder, index)
        hit[name] = {int(q): (int(q), _ranked_by_hand(desc, index, q)[0]) in pos for q in with_.rankings.query}
    want = {"miss_to_hit": (False, True), "hit_to_miss": (True, False), "both_hit": (True, True),
            "both_miss": (False, False)}
    for key, (a, b) in want.items():
        members = [q for q in sorted(hit["with"]) if (hit["without"][q], hit["with"][q]) == (a, b)]
        assert choice.members[key].tolist() == members
        assert choice.shown[key].tolist() == spread(np.array(members, np.int64),
                                                    np.asarray(index["difficulty"]).astype(str), 2).tolist()
    assert sum(len(m) for m in choice.members.values()) == with_.queries()
    assert choose_examples([with_], 3).kinds == SINGLE_KINDS  # one run: its hits and misses
    pic = plot_retrievals([without, with_], tmp_path / "ex.png", n_queries=2, k=3)
    assert _png(tmp_path / "ex.png").shape == pic.shape
    lines = choice_lines(choice)
    cli_main(["report", str(runs["without"]), str(runs["with"]), "--out", str(tmp_path / "r"), "--queries", "2"])
    md = (tmp_path / "r" / "results.md").read_text()
    for (key, title), line in zip(choice.kinds, lines[1:]):
        assert line in md and line.startswith(f"- {title}: {len(choice.members[key])} of ")
        assert [t.split(" ")[0] for t in line.split("shown: ")[1].split("), ")] if "shown" in line else [] \
            == [index.tokens[q] for q in choice.shown[key]]


def test_captions_fit_their_band():
    band = text_band(["a caption far too long for its band " * 3, "short"], 120)
    assert band.shape == (2 * 15 + 5, 120, 3)
    assert band[:, -2:].min() == 255 and band.min() < 128  # drawn, and nothing past the right edge


def _png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_MAGIC
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.ndim == 3 and min(img.shape[:2]) > 50
    return img


def test_cli_writes_the_report(runs, tmp_path, capsys):
    cli_main(["report", str(runs["without"]), str(runs["with_name"])])  # default --out: runs/report
    out = runs["root"] / "report"
    printed = capsys.readouterr().out
    assert "| Conv-AP w/o BEV |" in printed and "| Δ Conv-AP" in printed and "skipped" in printed
    md = (out / "results.md").read_text()
    assert "| Conv-AP w/ BEV |" in md and "skipped" in md and "recall_at_n.png" in md
    assert (out / "results.csv").read_text().startswith("method,run,aggregator,structural,whole_R@1")
    curves, examples = _png(out / "recall_at_n.png"), _png(out / "retrieval_examples.png")
    assert curves.shape[1] > curves.shape[0] and examples.shape[0] > 300
    assert not (out / "bev_examples.png").exists()
    msg = _fail(["report", str(runs["without"])], capsys)  # an existing report without --overwrite
    assert "--overwrite" in msg
    cli_main(["report", str(runs["without"]), str(runs["with"]), "--out", str(tmp_path / "r"),
              "--names", "baseline", "ours", "--queries", "1"])
    rows = list(csv.DictReader((tmp_path / "r" / "results.csv").read_text().splitlines()))
    assert [r["method"] for r in rows][:2] == ["baseline", "ours"]


def _fail(args, capsys) -> str:
    with pytest.raises(SystemExit) as err:
        cli_main(args)
    msg = err.value.code if isinstance(err.value.code, str) else capsys.readouterr().err
    assert msg.startswith("bev2pr report: ") and "\n" not in msg and "Traceback" not in msg
    return msg


def test_bad_input(runs, vpr_data, index, index_dir, tmp_path, capsys):
    out = ["--out", str(tmp_path / "out")]
    bare = _make_run(tmp_path / "runs" / "x" / "version_0", _config(vpr_data, index_dir, "gem", False, "x"))
    msg = _fail(["report", str(bare), *out], capsys)
    assert f"{bare / 'predictions' / 'descriptors.npy'} is missing" in msg
    assert (f"bev2pr vpr predict --config {bare / 'config.yaml'} --ckpt_path "
            f"{bare / 'checkpoints' / 'last.ckpt'} --data.predict_split test") in msg
    assert "is not a run folder" in _fail(["report", str(tmp_path), *out], capsys)
    assert "does not exist" in _fail(["report", str(tmp_path / "nope"), *out], capsys)
    assert "--names gives 1 name(s) for 2 run(s)" in _fail(["report", str(runs["without"]), str(runs["with"]),
                                                             "--names", "one", *out], capsys)
    test = index.rows("test")
    part = _make_run(tmp_path / "runs" / "part" / "version_0", _config(vpr_data, index_dir, "gem", False, "part"),
                     index.tokens[test[:-2]], np.ones((len(test) - 2, 4)))
    assert f"of {len(test) - 2} of the {len(test)} test samples" in _fail(["report", str(part), *out], capsys)
    other = index.rows("bev_only")
    wrong = _make_run(tmp_path / "runs" / "other" / "version_0", _config(vpr_data, index_dir, "gem", False, "o"),
                      index.tokens[other], np.ones((len(other), 4)))
    assert "descriptors of the bev_only split, none of the test split" in _fail(["report", str(wrong), *out], capsys)
    nan = _make_run(tmp_path / "runs" / "nan" / "version_0", _config(vpr_data, index_dir, "gem", False, "nan"),
                    index.tokens[test], np.full((len(test), 4), np.nan))
    assert "NaN" in _fail(["report", str(nan), *out], capsys)
    stage1 = _make_run(tmp_path / "runs" / "bev" / "version_0", {"model": {"classes": ["ped_crossing"]},
                                                                  "data": {"dataroot": vpr_data.dataroot}})
    assert "Stage I run" in _fail(["report", str(stage1), *out], capsys)
    assert not (tmp_path / "out").exists()
    with pytest.raises(RunFolderError, match="is not a run folder"):
        find_run(tmp_path)


def test_stage1_examples(runs, vpr_data, tmp_path, capsys):
    """A Stage I run's predictions beside ground truth drawn independently from the map."""
    index = vpr_data.index
    cfg = {"model": {"classes": ["lane_divider", "lane_boundary"]},
           "data": {"dataroot": vpr_data.dataroot, "index_dir": vpr_data.index_dir,
                    "index": dataclasses.asdict(IndexConfig())}}
    run = _make_run(tmp_path / "runs" / "bev" / "version_0", cfg)
    gt_of = BEVGroundTruth(vpr_data.dataroot, None, RasterConfig().grid(index.config.ahead_m))
    samples = index.samples(vpr_data.dataroot)
    rows = index.rows("test")[:2]
    (run / "predictions").mkdir()
    truth = {}
    for i in rows:
        gt = gt_of(samples.token[i], samples.location[i], samples.rotation[i], samples.translation[i])
        truth[samples.token[i]] = gt
        rgb = (gt * 255).astype(np.uint8).copy()
        rgb[1] = 0  # ped_crossing is not one of the model's classes
        cv2.imwrite(str(run / "predictions" / f"{samples.token[i]}.png"),
                    np.ascontiguousarray(rgb.transpose(1, 2, 0)[..., ::-1]))
    (run / "predictions" / "tokens.csv").write_text("token\n" + "\n".join(samples.token[rows]) + "\n")
    examples = load_bev_examples(run, n=4)
    conditions = [CONDITIONS.index(str(index["condition"][i])) for i in rows]
    first_of_each = [int(rows[conditions.index(c)]) for c in sorted(set(conditions))]
    want = list(dict.fromkeys(first_of_each + [int(i) for i in rows]))  # one per condition first, then the rest
    assert [e.token for e in examples] == list(samples.token[want])
    for e, i in zip(examples, want):
        assert e.classes == ("lane_divider", "lane_boundary")
        assert (e.scene, e.condition) == (index["scene_name"][i], index["condition"][i])
        np.testing.assert_array_equal(e.gt, truth[e.token][[0, 2]])
        np.testing.assert_allclose(e.pred, truth[e.token][[0, 2]], atol=1e-6)
        # the prediction is the ground truth: IoU 1 where the class is present, undefined where absent
        for c, v in e.iou().items():
            assert v == 1.0 if e.gt[e.classes.index(c)].any() else np.isnan(v)
    pic = plot_bev(examples, tmp_path / "bev.png")
    assert pic.dtype == np.uint8 and _png(tmp_path / "bev.png").shape == pic.shape
    cli_main(["report", str(runs["with"]), "--stage1", str(run.parent), "--out", str(tmp_path / "r")])
    assert _png(tmp_path / "r" / "bev_examples.png").shape == pic.shape
    assert "bev_examples.png" in (tmp_path / "r" / "results.md").read_text()
    capsys.readouterr()
    bare = _make_run(tmp_path / "runs" / "bev" / "version_1", cfg)  # now the newest, but without predictions
    assert find_stage1_run(run.parent) == run  # the newest version with predictions
    msg = _fail(["report", str(runs["with"]), "--stage1", str(bare), "--out", str(tmp_path / "r2")], capsys)
    assert f"bev2pr bev predict --config {bare / 'config.yaml'}" in msg
    assert "is not a Stage I run folder" in _fail(["report", str(runs["with"]), "--stage1", str(tmp_path / "r"),
                                                   "--out", str(tmp_path / "r2")], capsys)
    assert not (tmp_path / "r2").exists()


def _hand_thumbnail(path) -> np.ndarray:
    t = cv2.resize(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), (32, 18), interpolation=cv2.INTER_AREA)
    t = t.astype(np.float64).ravel()
    t = (t - t.mean()) / t.std()
    return t / np.linalg.norm(t)


def _hand_pooling(maps: np.ndarray) -> np.ndarray:
    cells = np.stack([cv2.GaussianBlur(cv2.resize(m.astype(np.float32), (10, 10), interpolation=cv2.INTER_AREA),
                                       (3, 3), 0.8) for m in maps]).ravel()
    return cells / np.linalg.norm(cells)


def test_seeds_summary_and_references(vpr_data, index, index_dir, tmp_path, capsys):
    """Three seeds of each kind: each row's mean ± std and the Δ of each seed's pair against numpy of the brute-force
    recall; the thumbnail, the pooling of a Stage I's maps and the ceiling against descriptors made by hand and
    ranked by brute force; the claim's verdict."""
    from bev2pr.report import delta_pairs, load_references, load_stage1, summary_table

    rng = np.random.default_rng(1)
    test = index.rows("test")
    tokens = index.tokens[test]
    root = tmp_path / "runs"
    paths = {}
    for structural, name in ((False, "vpr_convap"), (True, "vpr_convap_bev")):
        for seed in (0, 1, 2):
            cfg = _config(vpr_data, index_dir, "convap", structural, name)
            cfg["seed_everything"] = seed
            cfg["model"]["stage1_checkpoint"] = "runs/bev/version_0/checkpoints/last.ckpt"
            desc = (_position_descriptors(index, test, rng, 1.0 + seed) if structural
                    else rng.standard_normal((len(test), 4)))
            paths[structural, seed] = _make_run(root / name / f"version_{seed}", cfg, tokens, desc)
    order = [paths[s, seed] for s in (False, True) for seed in (0, 1, 2)]
    runs = load_runs(order)
    assert [r.name for r in runs] == [f"Conv-AP {w} BEV, seed {s}" for w in ("w/o", "w/") for s in (0, 1, 2)]
    pairs = delta_pairs(runs)
    assert [(a.seed, b.seed) for _, a, b in pairs] == [(0, 0), (1, 1), (2, 2)]
    brute = {p: brute_force(p, index) for p in order}
    table = summary_table(runs)
    for kind, rows in (("Conv-AP w/o BEV", order[:3]), ("Conv-AP w/ BEV", order[3:])):
        line = next(t for t in table.splitlines() if t.startswith(f"| {kind}, mean ± std |"))
        v = np.array([brute[p]["hard", 1] for p in rows])
        assert line.split("|")[2].strip() == "3"
        assert line.split("|")[8].strip() == f"{v.mean():.1f} ± {v.std():.1f}"  # H R@1
        for seed, p in enumerate(rows):  # each seed's row before the mean
            one = next(t for t in table.splitlines() if t.startswith(f"| {kind}, seed {seed} |"))
            assert one.split("|")[8].strip() == f"{brute[p]['hard', 1]:.1f}"
    d = np.array([brute[order[3 + i]]["whole", 1] - brute[order[i]]["whole", 1] for i in range(3)])
    delta = next(t for t in table.splitlines() if t.startswith("| Δ Conv-AP (w/ − w/o BEV), mean ± std |"))
    assert delta.split("|")[3].strip() == f"{d.mean():+.1f} ± {d.std():.1f}"  # Whole R@1
    for seed in range(3):
        one = next(t for t in table.splitlines() if t.startswith(f"| Δ Conv-AP, seed {seed} |"))
        assert one.split("|")[3].strip() == f"{d[seed]:+.1f}"

    # A Stage I run whose predictions are the ground-truth rasters of every test sample: its pooling is the ceiling.
    gt_of = BEVGroundTruth(vpr_data.dataroot, None, RasterConfig().grid(index.config.ahead_m))
    samples = index.samples(vpr_data.dataroot)
    stage1 = _make_run(root / "bev" / "version_0", {"model": {}, "data": {
        "dataroot": vpr_data.dataroot, "index_dir": str(index_dir), "index": dataclasses.asdict(IndexConfig()),
        "val_fraction": 0}})
    (stage1 / "predictions").mkdir()
    thumbs, pooled = [], []
    for i in test:
        gt = gt_of(samples.token[i], samples.location[i], samples.rotation[i], samples.translation[i])
        cv2.imwrite(str(stage1 / "predictions" / f"{samples.token[i]}.png"),
                    np.ascontiguousarray((gt * 255).astype(np.uint8).transpose(1, 2, 0)[..., ::-1]))
        thumbs.append(_hand_thumbnail(samples.image_path(int(i))))
        pooled.append(_hand_pooling(gt))
    (stage1 / "predictions" / "tokens.csv").write_text("token\n" + "\n".join(tokens) + "\n")
    refs, notes = load_references(runs[0], [load_stage1(stage1)])
    assert not notes and [r.name.split(":")[0] for r in refs] == ["floor", "Stage I's predicted maps, 3×10×10 (no "
                                                                             "training)", "ceiling"]
    for ref, hand in ((refs[0], thumbs), (refs[1], pooled), (refs[2], pooled)):
        want = brute_force(_make_run(tmp_path / "hand" / ref.name[:5] / str(len(list(tmp_path.glob("hand/*/*")))),
                                     _config(vpr_data, index_dir, "gem", False, "h"), tokens, np.stack(hand)), index)
        for subset in ("whole", "easy", "hard"):
            for k in (1, 5):
                assert ref.recall_at(subset, k) == pytest.approx(want[subset, k], abs=1e-9, nan_ok=True)

    cli_main(["report", *map(str, order), "--stage1", str(stage1), "--out", str(tmp_path / "r"),
              "--claim", f"whole@1={d.mean():.3f}:0.5", "hard@1=+99:1"])
    printed = capsys.readouterr().out
    md = (tmp_path / "r" / "results.md").read_text()
    assert "| floor: 32×18 grey thumbnail (no training) | – |" in md and "| ceiling: ground-truth BEV" in md
    verdicts = [line for line in md.splitlines() if line.startswith("- verdict")]
    assert len(verdicts) == 2 and ": within the claim's std" in verdicts[0] and "NOT within" in verdicts[1]
    assert "verdict" in printed and "| Δ Conv-AP (w/ − w/o BEV), mean ± std | 3 |" in printed
    assert "bev2pr report: --claim 'hard@1=lots'" in _fail(["report", str(order[0]), "--claim", "hard@1=lots",
                                                            "--out", str(tmp_path / "r3")], capsys)
    # A Stage I run that started from ImageNet weights adds that trunk untrained, block 16 GeM-pooled: against timm's
    # own features_only model of the same weights, the images as the run's transform gives them, GeM by numpy.
    import timm

    from bev2pr.backbone import create_timm_model
    from bev2pr.data import BEVPretrainDataModule, ResizeCrop

    cfg = yaml.safe_load((stage1 / "config.yaml").read_text())
    cfg["model"] = {"trunk": "efficientnet_lite0", "weights": "imagenet"}
    cfg["data"]["transform"] = {"size": [176, 64]}
    (stage1 / "config.yaml").write_text(yaml.safe_dump(cfg))
    refs, _ = load_references(runs[0], [load_stage1(stage1)])
    assert refs[-1].name == "ImageNet trunk efficientnet_lite0, GeM of block 16 (no training)"
    feats = timm.create_model("tf_efficientnet_lite0", features_only=True, out_indices=(4,)).eval()
    feats.load_state_dict(create_timm_model("imagenet", "efficientnet_lite0").state_dict(), strict=False)
    bdm = BEVPretrainDataModule(vpr_data.dataroot, index_dir=str(index_dir), transform=ResizeCrop((176, 64)),
                                val_fraction=0, num_workers=0)
    bdm.setup("predict")
    row_of = {t: i for i, t in enumerate(bdm.samples.token)}
    hand = []
    with torch.no_grad():
        for t in tokens:
            x = bdm.images.item(row_of[t])["image"][None].float()
            f = feats((x - 127.5) / 127.5)[0].numpy()[0].astype(np.float64)
            g = np.mean(np.clip(f, 1e-6, None) ** 3, axis=(1, 2)) ** (1 / 3)
            hand.append(g / np.linalg.norm(g))
    want = brute_force(_make_run(tmp_path / "hand" / "imagenet", _config(vpr_data, index_dir, "gem", False, "h"),
                                 tokens, np.stack(hand)), index)
    for subset in ("whole", "easy", "hard"):
        assert refs[-1].recall_at(subset, 1) == pytest.approx(want[subset, 1], abs=1e-9, nan_ok=True)
    # Predictions of part of the test split: the pooling is left out, with the command that predicts them all.
    (stage1 / "predictions" / "tokens.csv").write_text("token\n" + "\n".join(tokens[:3]) + "\n")
    refs, notes = load_references(runs[0], [load_stage1(stage1)])
    assert [r.name.split(":")[0] for r in refs] == ["floor", "ceiling", refs[-1].name]
    assert f"hold 3 of the {len(tokens)} test samples" in notes[0] and "bev2pr bev predict" in notes[0]


def test_run_summary_reads_the_checkpoint_and_the_run_folders_times(tmp_path):
    """Epochs, steps and the best monitored score from the checkpoint; minutes from config.yaml (written as fit starts)
    to the checkpoint, and the seconds a step they make."""
    import os

    import torch

    from bev2pr.app.report.writing import fit_phrase, timing
    from bev2pr.runs.layout import run_summary, write_machine_record

    run = _make_run(tmp_path / "runs" / "bev" / "version_0", {"model": {}})
    (run / "checkpoints").mkdir()
    state = {"monitor": "val/miou", "best_model_score": torch.tensor(0.25), "current_score": torch.tensor(0.2)}
    torch.save({"epoch": 7, "global_step": 1040, "callbacks": {"ModelCheckpoint{'monitor': 'val/miou'}": state}},
               run / "checkpoints" / "last.ckpt")
    os.utime(run / "config.yaml", (1000.0, 1000.0))
    os.utime(run / "checkpoints" / "last.ckpt", (1000.0 + 780.0, 1000.0 + 780.0))
    info = run_summary(run)
    assert (info["epochs"], info["steps"], info["monitor"]) == (8, 1040, "val/miou")
    assert info["score"] == pytest.approx(0.25) and info["minutes"] == pytest.approx(13.0)
    assert info["seconds_per_step"] == pytest.approx(0.75) and info["torch_threads"] is None
    assert timing(info) == "in 13.0 minutes, 0.75 s a step (threads not recorded)"
    # machine.json, as fit writes it: the threads beside the seconds a step.
    record = write_machine_record(run)
    assert json.loads(record.read_text())["torch_threads"] == torch.get_num_threads()
    info = run_summary(run)
    assert info["torch_threads"] == torch.get_num_threads()
    threads = torch.get_num_threads()
    assert timing(info).endswith(f"0.75 s a step on {threads} torch thread{'s' if threads != 1 else ''}")
    assert fit_phrase(run) == f"; fit: 8 epochs, 1040 steps {timing(info)}"
    with pytest.raises(RunFolderError, match="holds no checkpoint"):
        run_summary(_make_run(tmp_path / "runs" / "bev" / "version_1", {"model": {}}))


def test_each_stream_alone_beside_the_fused_rows(vpr_data, index, index_dir, tmp_path):
    """A two-stream run's fused descriptor is [w_v·f_v, w_s·f_s], normalised: the summary gives each stream's recall
    alone, the brute force of its own columns, beside the fused rows; a config whose dimensions do not fit the
    descriptors is one error naming the file."""
    from bev2pr.report import summary_table

    rng = np.random.default_rng(3)
    test = index.rows("test")
    root = tmp_path / "runs"
    paths, parts = [], []
    for seed in (0, 1):
        visual = rng.standard_normal((len(test), 4))
        structural = _position_descriptors(index, test, rng, 0.5 + seed)
        unit = [x / np.linalg.norm(x, axis=1, keepdims=True) for x in (visual, structural)]
        fused = np.concatenate([unit[0], 3.0 * unit[1]], 1)
        cfg = _config(vpr_data, index_dir, "convap", True, "bev")
        cfg["seed_everything"] = seed
        cfg["model"] |= {"descriptor_dim": 8, "structural_dim": 4}
        paths.append(_make_run(root / "bev" / f"version_{seed}", cfg, index.tokens[test],
                               fused / np.linalg.norm(fused, axis=1, keepdims=True)))
        parts.append(unit)
    runs = load_runs(paths)
    table = summary_table(runs)
    for j, stream in enumerate(("visual", "structural")):
        want = []
        for seed, unit in enumerate(parts):
            alone = _make_run(tmp_path / "alone" / f"{stream}{seed}", _config(vpr_data, index_dir, "gem", False, "a"),
                              index.tokens[test], unit[j])
            want.append([brute_force(alone, index)[s, k] for s, k in (("whole", 1), ("hard", 1))])
        want = np.array(want)
        line = next(t for t in table.splitlines() if t.startswith(f"| Conv-AP w/ BEV: its {stream} stream alone"))
        cells = [c.strip() for c in line.split("|")]
        assert cells[2] == "2"
        assert cells[3] == f"{want[:, 0].mean():.1f} ± {want[:, 0].std():.1f}"  # Whole R@1
        assert cells[8] == f"{want[:, 1].mean():.1f} ± {want[:, 1].std():.1f}"  # H R@1
    # Which stream finds what: each query's first candidate by hand, for the fused descriptor and each stream.
    from bev2pr.report import stream_overlap_table

    pos = {(int(q), int(p)) for q, p in index.positives}
    test_rows = [int(r) for r in test]
    overlap = stream_overlap_table(runs).splitlines()
    assert overlap[0] == "| Run | Whole | E | SH | H |"
    for r, unit, line in zip(runs, parts, overlap[2:]):
        descs = {"fused": dict(zip(test_rows, r.descriptors)), "visual": dict(zip(test_rows, unit[0])),
                 "structural": dict(zip(test_rows, unit[1]))}
        found = {n: {} for n in descs}
        for q in test_rows:
            if not any((q, c) in pos for c in test_rows):
                continue
            for n, d in descs.items():
                found[n][q] = (q, _ranked_by_hand(d, index, q)[0]) in pos
        cells = [c.strip() for c in line.split("|")[2:-1]]
        for cell, subset in zip(cells, ("whole", "easy", "semi_hard", "hard")):
            qs = [q for q in found["fused"] if subset in ("whole", str(index["difficulty"][q]))]
            v, st = [found["visual"][q] for q in qs], [found["structural"][q] for q in qs]
            both, either = sum(a and b for a, b in zip(v, st)), sum(a or b for a, b in zip(v, st))
            fused = sum(found["fused"][q] for q in qs)
            assert cell == f"{fused} / {sum(v)} / {sum(st)} / {both} / {either} of {len(qs)}"
    bad = _config(vpr_data, index_dir, "convap", True, "bad")
    bad["model"] |= {"descriptor_dim": 640, "structural_dim": 300}
    run = _make_run(root / "bad" / "version_0", bad, index.tokens[test], rng.standard_normal((len(test), 8)))
    with pytest.raises(ValueError, match=r"descriptors.npy: descriptors of 8 columns, but the run's config gives "
                                         r"descriptor_dim 640 and structural_dim 300"):
        load_run(run)
