"""KITTI Odometry (paper Table 6): reading, BEVPlace's database / query protocol, the level camera, recall per
sequence against brute force, and `bev2pr vpr test --config configs/kitti/eval.yaml` on a tiny fake layout."""
import re
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import pytest
import torch

from bev2pr.app.cli import main as cli_main
from bev2pr.data import DatasetError, ResizeCrop
from bev2pr.data.kitti import (
    BEVPLACE_SPLIT_POINTS,
    KITTIOdometryDataModule,
    camera_from_projection,
    level_camera_bev_from_camera,
    read_calib,
    read_poses,
    read_sequence,
)
from bev2pr.eval import RecallAtK, RetrievalGroundTruth
from bev2pr.eval.recall import group_table
from bev2pr.geometry import BEVGrid, apply_post
from helpers import ROOT, SIZE, TINY_VPR

IMAGE = (124, 38)  # KITTI's 1241×376, a tenth
# KITTI 00's P2 with the focal length and principal point scaled to a tenth (the baseline stays 6 cm).
P2 = np.array([[71.8856, 0, 60.71928, 4.538225], [0, 71.8856, 18.52157, -0.01130887], [0, 0, 1, 0.003779761]])
RADIUS = 10.0
# Sequence 00: a lap of 8 frames on a 10 m circle (the database), then a second lap (the queries) pushed
# outwards by these offsets, the camera also rising 0.4 m per frame (height must not count).
LAP2_OFFSETS = np.array([0.5, 1.0, 2.0, 3.0, 4.5, 6.0, 8.0, 0.2])
SPLITS = {"00": 8, "05": 6}


def _heading_pose(x: float, y: float, z: float, heading: float) -> np.ndarray:
    """Camera-0 pose (3×4): rotated by ``heading`` about the down axis (y), centre at (x, y, z)."""
    c, s = np.cos(heading), np.sin(heading)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # columns: right, down, forward = (sin, 0, cos)
    return np.concatenate([R, [[x], [y], [z]]], axis=1)


def _trajectories() -> dict[str, np.ndarray]:
    poses = {}
    angles = 2 * np.pi * np.arange(8) / 8
    lap = []
    for i, a in enumerate(np.concatenate([angles, angles + 0.05])):
        r = RADIUS + (LAP2_OFFSETS[i - 8] if i >= 8 else 0.0)
        lap.append(_heading_pose(r * np.cos(a), -0.4 * i, r * np.sin(a), -a))  # forward: tangent to the circle
    poses["00"] = np.stack(lap)
    # Sequence 05: 6 frames 6 m apart along z, then back (turned round) 1 m, 3 m, … aside: a revisit each.
    out = [_heading_pose(0.0, 0.0, 6.0 * i, 0.0) for i in range(6)]
    back = [_heading_pose(aside, 0.0, 6.0 * (5 - i), np.pi) for i, aside in enumerate([1.0, 3.0, 4.9, 5.5, 2.0, 7.0])]
    poses["05"] = np.stack(out + back)
    return poses


def _write_layout(root: Path, poses: dict[str, np.ndarray]) -> Path:
    rng = np.random.default_rng(0)
    (root / "poses").mkdir(parents=True)
    for name, seq in poses.items():
        folder = root / "sequences" / name
        (folder / "image_2").mkdir(parents=True)
        p0 = P2.copy()
        p0[:, 3] = 0
        p1 = p0.copy()
        p1[0, 3] = -0.54 * P2[0, 0]
        p3 = P2.copy()
        p3[0, 3] = -0.47 * P2[0, 0]
        lines = [f"{k}: " + " ".join(f"{v:.12e}" for v in m.ravel()) for k, m in
                 (("P0", p0), ("P1", p1), ("P2", P2), ("P3", p3), ("Tr", np.eye(3, 4)))]
        (folder / "calib.txt").write_text("\n".join(lines) + "\n")
        (root / "poses" / f"{name}.txt").write_text(
            "".join(" ".join(f"{v:.9e}" for v in p.ravel()) + "\n" for p in seq))
        for i in range(len(seq)):
            img = rng.integers(0, 256, (IMAGE[1], IMAGE[0], 3), dtype=np.uint8)
            cv2.imwrite(str(folder / "image_2" / f"{i:06d}.png"), img)
    return root


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    return _write_layout(tmp_path_factory.mktemp("kitti") / "kitti", _trajectories())


@pytest.fixture(scope="module")
def kitti_dm(kitti_root) -> KITTIOdometryDataModule:
    dm = KITTIOdometryDataModule(str(kitti_root), sequences=("00", "05"), split_points=SPLITS,
                                 transform=ResizeCrop(SIZE), batch_size=4, num_workers=0, pin_memory=False)
    dm.setup("test")
    return dm


def _brute_force_protocol(poses: dict[str, np.ndarray], radius: float = 5.0):
    """Per sequence: image_2 positions (x, z) and the (query, database) pairs closer than ``radius``, by loops."""
    K_inv = np.linalg.inv(P2[:, :3])
    centre = -(K_inv @ P2[:, 3])
    out = {}
    for name, seq in poses.items():
        xz = [(p[:, :3] @ centre + p[:, 3])[[0, 2]] for p in seq]
        split = SPLITS[name]
        pairs = [(q, d) for q in range(split, len(seq)) for d in range(split)
                 if np.hypot(*(xz[q] - xz[d])) < radius]
        out[name] = (np.array(xz), pairs)
    return out


# --- reading -------------------------------------------------------------------------------------------------

def test_calib_p2_and_poses_are_read(kitti_root):
    calib = read_calib(kitti_root / "sequences" / "00" / "calib.txt")
    assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
    K, centre = camera_from_projection(calib["P2"])
    assert np.allclose(K, P2[:, :3], atol=1e-9)
    # P2[:, 3] = K t, K upper triangular: t_z = P2[2, 3], then t_y, t_x by back-substitution; the centre is −t.
    tz = P2[2, 3]
    ty = (P2[1, 3] - P2[1, 2] * tz) / P2[1, 1]
    tx = (P2[0, 3] - P2[0, 2] * tz) / P2[0, 0]
    assert np.allclose(centre, [-tx, -ty, -tz]) and abs(centre[0]) == pytest.approx(0.06, abs=1e-3)
    poses = read_poses(kitti_root / "poses" / "00.txt")
    assert poses.shape == (16, 3, 4)
    assert np.allclose(poses, _trajectories()["00"], atol=1e-8)
    seq = read_sequence(kitti_root, 0)  # a number names the two-digit folder
    assert seq.name == "00" and len(seq) == 16 and seq.image_size == IMAGE
    assert seq.image_path(3).name == "000003.png"


def test_database_queries_and_positives_match_brute_force(kitti_dm):
    ref = _brute_force_protocol(_trajectories())
    offsets = {"00": 0, "05": 16}
    want_pairs = sorted((q + offsets[s], d + offsets[s]) for s, (_, pairs) in ref.items() for q, d in pairs)
    assert sorted(map(tuple, kitti_dm.positives.tolist())) == want_pairs
    assert np.allclose(kitti_dm.positions, np.concatenate([ref["00"][0], ref["05"][0]]))
    for s, (xz, pairs) in ref.items():
        rows = offsets[s] + np.arange(len(xz))
        split = SPLITS[s]
        assert kitti_dm.database[rows].tolist() == [i < split for i in range(len(xz))]
        kept = sorted({q for q, _ in pairs})
        left_out = sorted(set(range(split, len(xz))) - set(kept))
        queries = kitti_dm.rows("query")
        assert (queries[kitti_dm.sequence_index[queries] == ["00", "05"].index(s)] - offsets[s]).tolist() == kept
        assert kitti_dm.counts[s] == {"database": split, "query": len(kept), "left_out": len(left_out),
                                      "frames": len(xz)}
    # The hand-made trajectories: lap 2's 6 m and 8 m offsets find nothing, the 4.5 m one does although the
    # camera rose 3.2 m since (height does not count). 05 comes back 5.5 m and 7 m aside, and 4.9 m aside
    # between camera-0 centres: turned round, image_2's 6 cm baseline adds 12 cm: 5.02 m, no positive.
    assert kitti_dm.counts["00"]["left_out"] == 2 and kitti_dm.counts["05"]["left_out"] == 3
    assert (12, 4) in want_pairs and 16 + 8 in kitti_dm.rows("left_out")
    assert set(kitti_dm.rows("test")) == set(kitti_dm.rows("database")) | set(kitti_dm.rows("query"))
    assert "| 00 | 16 | 8 | 8 | 6 | 2 |" in kitti_dm.summary()


def test_bevplace_split_points_are_the_defaults(kitti_root):
    dm = KITTIOdometryDataModule(str(kitti_root), num_workers=0)
    assert dm.split_points == BEVPLACE_SPLIT_POINTS == {"00": 3000, "02": 3400, "05": 1000, "06": 600}
    dm = KITTIOdometryDataModule(str(kitti_root), sequences=[0, "5"], split_points={5: 4}, num_workers=0)
    assert dm.sequence_names == ("00", "05") and dm.split_points == {"00": 3000, "05": 4}


# --- the camera ----------------------------------------------------------------------------------------------

def test_level_camera_puts_a_ground_point_where_the_grid_says(kitti_dm):
    """A ground point (x ahead, y left) seen by a level pinhole camera h high lies at u = c_x − f·y/x,
    v = c_y + f·h/x; lifting that pixel at depth x through the batch's cameras lands in its BEV cell."""
    from bev2pr.bev.lift import VoxelPooling, lift

    h = 1.65
    T = level_camera_bev_from_camera(h)
    x, y = 20.1, 3.1
    f, cx, cy = P2[0, 0], P2[0, 2], P2[1, 2]
    u, v = cx - f * y / x, cy + f * h / x
    cam = np.linalg.inv(T) @ np.array([x, y, 0.0, 1.0])
    assert np.allclose(cam[:3], [-y, h, x])  # OpenCV axes: right, down, forward
    proj = P2[:, :3] @ cam[:3]
    assert np.allclose(proj[:2] / proj[2], [u, v])
    batch = next(iter(kitti_dm.test_dataloader()))
    assert set(batch) == {"image", "intrinsics", "post_rot", "post_tran", "bev_from_camera", "id", "token"}
    assert batch["image"].dtype == torch.uint8 and batch["image"].shape[1:] == (3, SIZE[1], SIZE[0])
    assert batch["token"][0] == "00/000000" and batch["id"][0] == 0
    assert torch.allclose(batch["bev_from_camera"][0], torch.from_numpy(T).float())
    uvd = apply_post(batch["post_rot"][:1].double(), batch["post_tran"][:1].double(),
                     torch.tensor([[u, v, x]], dtype=torch.float64))  # the pixel in the network input
    point = lift(uvd.float().view(1, 1, 1, 3), batch["intrinsics"][:1], batch["post_rot"][:1],
                 batch["post_tran"][:1], batch["bev_from_camera"][:1])
    assert torch.allclose(point.view(3), torch.tensor([x, y, 0.0]), atol=1e-3)
    grid = BEVGrid()
    flat, keep = VoxelPooling(grid).cells(point.view(1, 1, 3))
    row, col = int((grid.x_max - x) // grid.resolution), int((grid.y_half - y) // grid.resolution)
    assert keep.all() and int(flat) == row * grid.shape[1] + col
    assert np.allclose(grid.cell_centres()[row, col], [x, y], atol=grid.resolution / 2)


# --- recall --------------------------------------------------------------------------------------------------

def _brute_force_recall(desc: dict[int, np.ndarray], database, group, positives, ks=(1, 5, 10), split=None,
                        scene=None):
    """Per query (a non-database sample with an evaluated positive): the evaluated database samples of its
    split, its scene dropped, sorted by distance; per group and the unweighted mean over groups."""
    n = len(database)
    split = np.zeros(n, int) if split is None else split
    scene = np.arange(n) if scene is None else scene
    pos = {(int(q), int(p)) for q, p in positives}
    ids = sorted(desc)
    found = {}
    for q in ids:
        if database[q]:
            continue
        cands = [c for c in ids if database[c] and split[c] == split[q] and scene[c] != scene[q]]
        if not any((q, c) in pos for c in cands):
            continue
        d = [float(np.sum((desc[q] - desc[c]) ** 2)) for c in cands]
        ranked = [cands[j] for j in np.argsort(d, kind="stable")]
        found[q] = [any((q, c) in pos for c in ranked[:k]) for k in ks]
    out = {"queries": float(len(found)), "left_out": float((~np.asarray(database)).sum() - len(found))}
    for j, k in enumerate(ks):
        out[f"recall@{k}"] = 100.0 * np.mean([f[j] for f in found.values()])
    groups = list(dict.fromkeys(group))
    for g in groups:
        qs = [q for q in found if group[q] == g]
        out[f"{g}/queries"] = float(len(qs))
        out[f"{g}/left_out"] = float(sum(1 for i in range(n) if group[i] == g and not database[i]) - len(qs))
        for j, k in enumerate(ks):
            out[f"{g}/recall@{k}"] = 100.0 * np.mean([found[q][j] for q in qs]) if qs else float("nan")
    for k in ks:
        vals = [out[f"{g}/recall@{k}"] for g in groups if out[f"{g}/queries"] > 0]
        out[f"mean/recall@{k}"] = float(np.mean(vals))
    return out


def _assert_same(got: dict, want: dict) -> None:
    got = {k: float(v) for k, v in got.items()}
    assert set(got) == set(want), set(got) ^ set(want)
    for k in want:
        assert (np.isnan(got[k]) and np.isnan(want[k])) or got[k] == pytest.approx(want[k], abs=1e-6), k


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_database_and_group_recall_match_brute_force(seed):
    """Random database masks, splits, groups and scenes; half the samples evaluated, in two updates."""
    rng = np.random.default_rng(seed)
    n = 60
    database = rng.random(n) < 0.5
    split, scene = rng.integers(0, 2, n), rng.integers(0, 25, n)
    group = np.array(["seqA", "seqB", "seqC"])[rng.integers(0, 3, n)]
    mask = (rng.random((n, n)) < 0.2) & ~database[:, None] & database[None] & (scene[:, None] != scene[None])
    positives = np.argwhere(mask)
    gt = RetrievalGroundTruth(scene, split, np.full(n, "none"), positives, database=database, group=group)
    desc = rng.normal(size=(n, 6)).astype(np.float32)
    ids = rng.permutation(n)[: 3 * n // 4]
    metric = RecallAtK(gt)
    metric.update(torch.from_numpy(desc[ids[:20]]), torch.from_numpy(ids[:20]))
    metric.update(torch.from_numpy(desc[ids[20:]]), torch.from_numpy(ids[20:]))
    want = _brute_force_recall({int(i): desc[i] for i in ids}, database, group, positives, split=split, scene=scene)
    _assert_same(metric.compute(), want)
    assert metric.groups == tuple(dict.fromkeys(group.tolist()))


def test_kitti_recall_per_sequence_matches_brute_force(kitti_dm):
    gt = kitti_dm.retrieval_ground_truth()
    rows = kitti_dm.rows("test")
    rng = np.random.default_rng(5)
    # Descriptors near the positions, so that recall is neither 0 nor 100 everywhere.
    desc = np.concatenate([kitti_dm.positions / 4, rng.normal(size=(len(gt), 2))], axis=1).astype(np.float32)
    metric = RecallAtK(gt)
    metric.update(torch.from_numpy(desc[rows]), torch.from_numpy(rows))
    groups = np.array(["seq00", "seq05"])[kitti_dm.sequence_index]
    want = _brute_force_recall({int(i): desc[i] for i in rows}, kitti_dm.database, groups, kitti_dm.positives,
                               split=kitti_dm.sequence_index)
    got = metric.compute()
    _assert_same(got, want)
    assert got["seq00/left_out"] == kitti_dm.counts["00"]["left_out"] == 2
    table = group_table(got, metric.groups)
    assert table.splitlines()[0] == "| recall (%) | seq00 | seq05 | mean |"
    assert f"| R@1 | {want['seq00/recall@1']:.1f} | {want['seq05/recall@1']:.1f} | {want['mean/recall@1']:.1f} |" \
        in table
    assert "| queries | 6 | 3 | Σ 9 |" in table and "| left out | 2 | 3 | Σ 5 |" in table


def test_ground_truth_rejects_bad_database_and_groups():
    scene, split, diff = np.arange(4), np.zeros(4, int), np.full(4, "none")
    with pytest.raises(ValueError, match="must pair a query outside the database with a database sample"):
        RetrievalGroundTruth(scene, split, diff, np.array([[0, 1]]), database=np.array([True, True, False, False]))
    with pytest.raises(ValueError, match="database must be a .* bool mask"):
        RetrievalGroundTruth(scene, split, diff, np.array([[2, 0]]), database=np.array([1, 1, 0, 0]))
    with pytest.raises(ValueError, match="group holds 'mean'"):
        RetrievalGroundTruth(scene, split, diff, np.array([[2, 0]]), group=np.array(["mean", "a", "a", "a"]))


# --- bad input -----------------------------------------------------------------------------------------------

def test_bad_layouts_get_one_clear_error(kitti_root, tmp_path):
    poses = _trajectories()
    with pytest.raises(DatasetError, match=r"sequences/02/image_2 is not a folder.*sequences found: 00, 05"):
        read_sequence(kitti_root, "02")
    broken = _write_layout(tmp_path / "a", {"00": poses["00"]})
    (broken / "sequences/00/image_2/000004.png").unlink()
    with pytest.raises(DatasetError, match=r"one PNG per pose .*\(16 poses.*missing 000004.png"):
        read_sequence(broken, "00")
    broken = _write_layout(tmp_path / "b", {"00": poses["00"]})
    calib = broken / "sequences/00/calib.txt"
    calib.write_text("\n".join(line for line in calib.read_text().splitlines() if not line.startswith("P2")))
    with pytest.raises(DatasetError, match="has no P2 line"):
        read_sequence(broken, "00")
    (broken / "poses/00.txt").write_text("1 0 0\n")
    with pytest.raises(DatasetError, match=r"00.txt, line 1: expected 12 numbers"):
        read_poses(broken / "poses/00.txt")
    with pytest.raises(ValueError, match=r"sequence 08 has no split point: give split_points=\{'08': N\}"):
        KITTIOdometryDataModule(str(kitti_root), sequences=["08"], num_workers=0)
    with pytest.raises(DatasetError, match="sequence 05 has 12 frames, so split point 1000 leaves no query"):
        KITTIOdometryDataModule(str(kitti_root), sequences=["05"], num_workers=0).setup("test")


def test_fit_is_refused(kitti_dm, stage1_ckpt, tmp_path):
    from bev2pr.vpr import BEV2PRModule

    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, default_root_dir=tmp_path)
    with pytest.raises(DatasetError, match="is for evaluation only.*bev2pr vpr test"):
        trainer.fit(BEV2PRModule(str(stage1_ckpt), **TINY_VPR), datamodule=kitti_dm)
    # The module asks such a DataModule for its ground truth, and refuses to fit on it by itself too.
    from types import SimpleNamespace

    module = BEV2PRModule(str(stage1_ckpt), **TINY_VPR)
    module._trainer = SimpleNamespace(datamodule=kitti_dm)
    module.setup("test")
    assert module.test_recall.groups == ("seq00", "seq05") and module.test_recall.gt.database is not None
    with pytest.raises(ValueError, match="KITTIOdometryDataModule has no training tuples.*VPRDataModule"):
        module.setup("fit")


# --- the CLI -------------------------------------------------------------------------------------------------

def test_cli_test_prints_table6(kitti_root, kitti_dm, vpr_data, stage1_ckpt, tmp_path, monkeypatch,
                                capsys):
    """A tiny Stage II checkpoint tested by `bev2pr vpr test --config configs/kitti/eval.yaml`: the printed
    table holds the recall of the checkpoint's own descriptors, computed here by brute force."""
    import lightning

    from bev2pr.vpr import BEV2PRModule

    torch.manual_seed(0)
    module = BEV2PRModule(str(stage1_ckpt), **TINY_VPR)
    ckpt = tmp_path / "stage2.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": lightning.__version__}, ckpt)
    monkeypatch.chdir(tmp_path)
    cli_main(["vpr", "test", "--config", str(ROOT / "configs/kitti/eval.yaml"), f"--data.root={kitti_root}",
              "--data.sequences=['00', '05']", "--data.split_points={'00': 8, '05': 6}",
              f"--data.transform.size=[{SIZE[0]}, {SIZE[1]}]", "--data.num_workers=0", "--data.batch_size=4",
              "--data.pin_memory=false", f"--ckpt_path={ckpt}", "--trainer.enable_progress_bar=false",
              "--trainer.enable_model_summary=false"])
    out = capsys.readouterr().out
    module.eval()
    desc = {}
    with torch.no_grad():
        for batch in kitti_dm.test_dataloader():
            for i, d in zip(batch["id"].tolist(), module(batch).fused.numpy()):
                desc[i] = d
    groups = np.array(["seq00", "seq05"])[kitti_dm.sequence_index]
    want = _brute_force_recall(desc, kitti_dm.database, groups, kitti_dm.positives, split=kitti_dm.sequence_index)
    table = out.split("recall@k per group, test (KITTIOdometryDataModule):\n", 1)[1].split("\n\n", 1)[0]
    lines = table.splitlines()
    assert lines[0] == "| recall (%) | seq00 | seq05 | mean |"
    for k in (1, 5, 10):
        cells = [float(c) for c in re.findall(r"[\d.]+", lines[2 + (1, 5, 10).index(k)].split("|", 2)[2])]
        assert cells == pytest.approx([want[f"seq00/recall@{k}"], want[f"seq05/recall@{k}"],
                                       want[f"mean/recall@{k}"]], abs=0.051)
    assert lines[-2:] == ["| queries | 6 | 3 | Σ 9 |", "| left out | 2 | 3 | Σ 5 |"]
    written = (tmp_path / "runs/kitti_eval/version_0/test_recall.md").read_text()
    assert written == table + "\n"
