"""RecallAtK against a brute-force numpy reference, the exclusion rule, and two-process DDP."""
import os

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bev2pr.eval import RecallAtK, RetrievalGroundTruth


def reference(desc, ids, gt: RetrievalGroundTruth, ks=(1, 5, 10)):
    """Direct transcription of the protocol: per query, sort the other samples of its split by distance,
    drop its scene, success at k if a positive is among the first k."""
    ids = list(dict.fromkeys(int(i) for i in ids))  # first occurrence wins
    row = {i: k for k, i in enumerate(ids)}
    pos = {(int(q), int(p)) for q, p in gt.positives}
    results = []
    for q in ids:
        cands = [c for c in ids if gt.split[c] == gt.split[q] and gt.scene[c] != gt.scene[q]]
        if not any((q, c) in pos for c in cands):
            continue
        d = [float(np.sum((desc[row[q]] - desc[row[c]]) ** 2)) for c in cands]
        ranked = [cands[k] for k in np.argsort(d, kind="stable")]
        results.append((gt.difficulty[q], [any((q, c) in pos for c in ranked[:k]) for k in ks]))
    out = {"queries": float(len(results))}
    for j, k in enumerate(ks):
        out[f"recall@{k}"] = 100.0 * np.mean([r[1][j] for r in results])
    for sub in ("easy", "semi_hard", "hard"):
        rs = [r for r in results if r[0] == sub]
        out[f"{sub}/queries"] = float(len(rs))
        for j, k in enumerate(ks):
            out[f"{sub}/recall@{k}"] = 100.0 * np.mean([r[1][j] for r in rs]) if rs else float("nan")
    for k in ks:  # the unweighted mean over the subsets that have queries
        out[f"balanced/recall@{k}"] = float(np.mean([out[f"{sub}/recall@{k}"] for sub in ("easy", "semi_hard", "hard")
                                                     if out[f"{sub}/queries"] > 0]))
    return out


def random_case(rng, n, n_scenes, dim=8, pos_rate=0.15):
    scene = rng.integers(0, n_scenes, n)
    split = rng.integers(0, 2, n)
    same_split = split[:, None] == split[None]
    other_scene = scene[:, None] != scene[None]
    mask = (rng.random((n, n)) < pos_rate) & same_split & other_scene
    mask = np.triu(mask, 1)
    mask |= mask.T
    pos = np.argwhere(mask)
    difficulty = rng.choice(["easy", "semi_hard", "hard"], n)
    difficulty[~mask.any(axis=1)] = "none"
    gt = RetrievalGroundTruth(scene, split, difficulty, pos)
    desc = rng.normal(size=(n, dim)).astype(np.float32)
    return gt, desc


def assert_same(a: dict, b: dict):
    assert set(a) == set(b)
    for k in a:
        x, y = float(a[k]), float(b[k])
        assert (np.isnan(x) and np.isnan(y)) or abs(x - y) < 1e-6, (k, x, y)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(4, 60), n_scenes=st.integers(2, 12),
       ks=st.sampled_from([(1, 5, 10), (1, 2, 3), (3,), (1, 20)]))
def test_matches_brute_force(seed, n, n_scenes, ks):
    rng = np.random.default_rng(seed)
    gt, desc = random_case(rng, n, n_scenes)
    if not len(gt.positives):
        return
    ids = rng.permutation(n)
    metric = RecallAtK(gt, k=ks)
    half = len(ids) // 2
    metric.update(torch.from_numpy(desc[ids[:half]]), torch.from_numpy(ids[:half]))
    metric.update(torch.from_numpy(desc[ids[half:]]), torch.from_numpy(ids[half:]))
    ref = reference(desc[ids], ids, gt, ks)
    if ref["queries"] == 0:
        with pytest.raises(ValueError, match="no evaluated sample has a positive"):
            metric.compute()
        return
    assert_same({k: v.item() for k, v in metric.compute().items()}, ref)


def test_same_scene_frames_are_excluded():
    # Query 0 (scene 0); its nearest neighbour is frame 1 of its own scene, then the positive 2.
    gt = RetrievalGroundTruth(np.array([0, 0, 1, 2]), np.zeros(4, int), np.array(["hard", "none", "hard", "none"]),
                              np.array([[0, 2], [2, 0]]))
    desc = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.5, 0.0], [0.3, 0.0]])
    metric = RecallAtK(gt, k=(1, 2))
    metric.update(desc, torch.arange(4))
    out = metric.compute()
    # Query 0: ranked [3 (0.3), 2 (0.5)] after dropping itself and frame 1 -> miss at 1, hit at 2.
    # Query 2: ranked [3 (0.2), 0 (0.5), 1 (0.4)] -> 1 is at 0.4, so [3, 1, 0]: hit at 3 only.
    assert out["queries"] == 2
    assert out["recall@1"] == 0.0
    assert out["recall@2"] == 50.0
    assert out["hard/recall@2"] == 50.0 and torch.isnan(out["easy/recall@1"])


def test_splits_do_not_mix_and_duplicates_count_once():
    gt = RetrievalGroundTruth(np.array([0, 1, 2, 3]), np.array([0, 0, 1, 1]), np.array(["easy"] * 4),
                              np.array([[0, 1], [1, 0], [2, 3], [3, 2]]))
    # Sample 2 (other split) sits next to 0 but must not be ranked for it.
    desc = torch.tensor([[0.0], [1.0], [0.01], [5.0]])
    m = RecallAtK(gt, k=(1,))
    m.update(desc, torch.arange(4))
    m.update(desc[:2], torch.arange(2))  # padding duplicates
    out = m.compute()
    assert out["queries"] == 4 and out["recall@1"] == 100.0


def test_no_positive_raises():
    gt = RetrievalGroundTruth(np.arange(3), np.zeros(3, int), np.array(["none"] * 3), np.zeros((0, 2), int))
    m = RecallAtK(gt)
    m.update(torch.randn(3, 4), torch.arange(3))
    with pytest.raises(ValueError, match="no evaluated sample has a positive"):
        m.compute()
    with pytest.raises(ValueError, match=r"sample ids must lie in \[0, 3\)"):
        m.update(torch.randn(1, 4), torch.tensor([7]))


def _worker(rank, world, init_file, desc, ids, gt, out_file):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        m = RecallAtK(gt)
        part = slice(rank, None, world)
        m.update(torch.from_numpy(desc[part]), torch.from_numpy(ids[part]))
        res = {k: v.item() for k, v in m.compute().items()}
        if rank == 0:
            torch.save(res, out_file)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_two_process_ddp_equals_one_process(tmp_path):
    rng = np.random.default_rng(11)
    gt, desc = random_case(rng, 41, 9)  # odd size: uneven shards
    ids = np.arange(41)
    single = RecallAtK(gt)
    single.update(torch.from_numpy(desc), torch.from_numpy(ids))
    expected = {k: v.item() for k, v in single.compute().items()}
    out = tmp_path / "ddp.pt"
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), desc, ids, gt, str(out)), nprocs=2, join=True)
    assert_same(torch.load(out, weights_only=True), expected)


def test_subsets_follow_evaluated_positives():
    """With conditions, a query's subset comes from the positives actually evaluated."""
    # Query 0 (day) has an easy positive 1 (day) and a hard positive 2 (night); only 2 is evaluated.
    gt = RetrievalGroundTruth(np.array([0, 1, 2]), np.zeros(3, int), np.array(["easy", "easy", "hard"]),
                              np.array([[0, 1], [1, 0], [0, 2], [2, 0]]), np.array(["day", "day", "night"]))
    m = RecallAtK(gt, k=(1,))
    m.update(torch.tensor([[0.0], [5.0]]), torch.tensor([0, 2]))
    out = m.compute()
    assert out["hard/queries"] == 2 and out["easy/queries"] == 0


def reference_ranking(desc, ids, gt, q, k):
    """The protocol's ranked list of query ``q``: other samples of its split, its scene dropped, by distance."""
    row = {int(i): j for j, i in enumerate(ids)}
    cands = [int(c) for c in ids if gt.split[c] == gt.split[q] and gt.scene[c] != gt.scene[q]]
    d = [float(np.sum((desc[row[q]] - desc[row[c]]) ** 2)) for c in cands]
    return [cands[j] for j in np.argsort(d, kind="stable")[:k]]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rankings_match_brute_force_and_compute(seed):
    rng = np.random.default_rng(seed)
    gt, desc = random_case(rng, 50, 8)
    ids = rng.permutation(50)
    metric = RecallAtK(gt, k=(1, 5, 10))
    metric.update(torch.from_numpy(desc[ids]), torch.from_numpy(ids))
    r = metric.rankings(25)
    pos = {(int(a), int(b)) for a, b in gt.positives}
    for q, ranked, hits in zip(r.query, r.ranked, r.hits):
        want = reference_ranking(desc[ids], ids, gt, int(q), 25)
        assert [int(c) for c in ranked if c >= 0] == want
        assert hits[:len(want)].tolist() == [(int(q), c) in pos for c in want]
    out = metric.compute()
    for key in ("recall@1", "recall@5", "recall@10"):
        n = int(key.split("@")[1])
        assert r.recall_at(n) == pytest.approx(float(out[key]))
        for sub in ("easy", "semi_hard", "hard"):
            want = float(out[f"{sub}/{key}"])
            assert (np.isnan(want) and np.isnan(r.recall_at(n, sub))) or r.recall_at(n, sub) == pytest.approx(want)
