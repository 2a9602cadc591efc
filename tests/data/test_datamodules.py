"""Image transform, datasets and DataModules on the tiny synthetic world."""
import cv2
import numpy as np
import pytest
import torch

from bev2pr.data import BEVGroundTruth, BEVPretrainDataModule, ImageAugment, IndexConfig, ResizeCrop, VPRDataModule
from bev2pr.eval import RecallAtK, RetrievalGroundTruth


@pytest.mark.parametrize("src,dst", [((1600, 900), (704, 256)), ((480, 270), (176, 64)), ((640, 640), (704, 256))])
def test_post_rot_tran_track_pixels(src, dst):
    """A bright dot at (u, v) lands where post_rot·(u, v, 1) + post_tran says (intensity centroid, < 0.3 px)."""
    t = ResizeCrop(dst)
    w, h = src
    rng = np.random.default_rng(0)
    post_rot, post_tran = t.matrices(w, h)
    checked = 0
    while checked < 5:
        u, v = rng.uniform(0.1 * w, 0.9 * w), rng.uniform(0.1 * h, 0.95 * h)
        pu, pv = (post_rot @ np.array([u, v, 1.0]) + post_tran)[:2]
        if not (10 <= pu < dst[0] - 10 and 10 <= pv < dst[1] - 10):
            continue
        checked += 1
        img = np.zeros((h, w, 3), np.uint8)
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 16 * 6, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
        out, post_rot, post_tran = t(img)
        assert out.shape == (dst[1], dst[0], 3)
        g = out[..., 0].astype(float)
        ys, xs = np.mgrid[0:g.shape[0], 0:g.shape[1]]
        centroid = np.array([(xs * g).sum() / g.sum(), (ys * g).sum() / g.sum()])
        # The drawn centroid sits at the circle's centre (cv2 pixel-centre convention).
        pred = (post_rot @ np.array([u, v, 1.0]) + post_tran)[:2]
        assert np.abs(centroid - pred).max() < 0.3, (centroid, pred)


def test_lifting_round_trip():
    """Undoing post_rot/post_tran and the intrinsics recovers the 3-D point (what lifting does)."""
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    post_rot, post_tran = ResizeCrop((704, 256)).matrices(1600, 900)
    X = np.array([2.0, 0.5, 17.0])
    u, v, _ = K @ X / X[2]
    aug = post_rot @ np.array([u, v, 1.0]) + post_tran  # augmented pixel
    back = np.linalg.solve(post_rot, aug - post_tran)
    lifted = np.linalg.solve(K, back * X[2])
    assert np.allclose(lifted, X)


@pytest.fixture(scope="module")
def vpr_dm(tiny_root, tmp_path_factory):
    dm = VPRDataModule(str(tiny_root), index_dir=str(tmp_path_factory.mktemp("idx") / "index"),
                       transform=ResizeCrop((176, 64)), batch_size=2, num_workers=0, pin_memory=False, n_negatives=3,
                       val_fraction=0.0)  # one training scene per condition: nothing to carve
    dm.setup("fit")
    return dm


def test_vpr_tuples(vpr_dm):
    dm = vpr_dm
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape == (2, 1 + 1 + 3, 3, 64, 176)
    assert batch["images"].dtype == torch.uint8  # the model normalises with its backbone's statistics
    assert 20 < batch["images"].float().mean() < 235
    idx = dm.index
    scenes = idx["scene_name"]
    pos = {tuple(p) for p in idx.positives.tolist()}
    ds = dm.train_set
    for k in range(len(ds)):
        rows = ds.draw(k)
        q, p, negs = rows[0], rows[1], rows[2:]
        assert (q, p) in pos
        assert dm.splits[q] == "train" and all(dm.splits[n] == "train" for n in negs)
        assert dm.splits[p] == "train"  # positives in the carved validation scenes are not trained on
        for n in negs:
            assert (q, n) not in pos and scenes[n] != scenes[q]
    # Deterministic per (seed, epoch, item); another epoch draws others.
    assert np.array_equal(ds.draw(0), ds.draw(0))
    before = [ds.draw(k) for k in range(len(ds))]
    ds.set_epoch(1)
    after = [ds.draw(k) for k in range(len(ds))]
    assert any(not np.array_equal(a, b) for a, b in zip(before, after))
    ds.set_epoch(0)


def test_hard_negative_hook(vpr_dm):
    ds = vpr_dm.train_set
    seen = {}

    def nearest_first(query, candidates, count, rng):
        seen["called"] = (query, len(candidates))
        return np.sort(candidates)[:count]

    ds.set_negative_sampler(nearest_first)
    try:
        rows = ds.draw(0)
        assert np.array_equal(rows[2:], np.sort(ds.candidates(0))[:3]) and seen["called"][0] == rows[0]
    finally:
        from bev2pr.data.datasets import random_negatives

        ds.set_negative_sampler(random_negatives)


def test_eval_loader_and_metric(vpr_dm):
    dm = vpr_dm
    metric = RecallAtK(RetrievalGroundTruth.from_index(dm.index))
    n = 0
    for batch in dm.test_dataloader():
        assert batch["image"].shape[1:] == (3, 64, 176)
        # A descriptor that knows the place: the image position (perfect retrieval up to ties).
        xy = torch.from_numpy(np.stack([dm.index["x"], dm.index["y"]], 1)[batch["id"].numpy()]).float()
        metric.update(xy, batch["id"])
        n += len(batch["id"])
    assert n == len(dm.index.rows("test"))
    out = metric.compute()
    assert out["recall@1"] > 90.0


@pytest.mark.slow
def test_validation_split_is_carved_from_train(default_poses_root, tmp_path):
    from bev2pr.data.index import carve_validation

    dm = VPRDataModule(str(default_poses_root), index_dir=str(tmp_path / "index"), transform=ResizeCrop((96, 48)),
                       num_workers=0, val_fraction=0.15)
    dm.setup("fit")
    splits = dm.splits
    idx = dm.index
    assert set(np.unique(splits)) <= {"train", "val", "test", "bev_only"} and (splits == "val").any()
    assert (splits[idx["split"] == "test"] == "test").all()  # test untouched: the paper's protocol
    assert set(idx["scene_name"][splits == "val"]).isdisjoint(idx["scene_name"][splits == "train"])
    assert np.array_equal(carve_validation(idx, dm.val_fraction, 0), splits)  # deterministic
    # Validation describes the val samples (the queries) and the train samples (their database).
    assert set(dm.val_set.rows.tolist()) == set(np.nonzero(np.isin(splits, ["val", "train"]))[0].tolist())
    gt = dm.retrieval_ground_truth()
    assert len(gt) == len(idx)
    # The carve holds queries of every difficulty of Table 1 (the default town has them all), each found by a
    # descriptor that knows the place; train samples are candidates, never queries.
    metric = RecallAtK(gt)
    xy = torch.from_numpy(np.stack([idx["x"], idx["y"]], 1)).float()
    rows = torch.from_numpy(dm.val_set.rows)
    metric.update(xy[rows], rows)
    out = metric.compute()
    assert all(out[f"{d}/queries"] > 0 for d in ("easy", "semi_hard", "hard")), out
    assert out["queries"] <= (splits == "val").sum()
    assert out["recall@1"] > 80 and out["balanced/recall@1"] == pytest.approx(
        np.mean([out[f"{d}/recall@1"] for d in ("easy", "semi_hard", "hard")]))
    # Stage I carves the same scenes and trains on none of them, nor on test.
    bdm = BEVPretrainDataModule(str(default_poses_root), index_dir=str(tmp_path / "index"),
                                transform=ResizeCrop((96, 48)), num_workers=0, val_fraction=0.15)
    bdm.setup("fit")
    assert np.array_equal(bdm.splits, splits)
    assert set(bdm.val_set.rows.tolist()) == set(np.nonzero(splits == "val")[0].tolist())
    assert not np.isin(bdm.train_set.rows, np.nonzero(np.isin(splits, ["val", "test"]))[0]).any()
    assert set(bdm.test_set.rows.tolist()) == set(np.nonzero(splits == "test")[0].tolist())
    # What the carve leaves Stage I still holds both night conditions (the town's rule: three of each).
    assert {"night", "night_rain"} <= set(idx["condition"][bdm.train_set.rows].tolist())


def test_index_settings_checked(vpr_dm, tiny_root):
    with pytest.raises(Exception, match="angle_deg: index has 30.0, asked 20.0"):
        VPRDataModule(str(tiny_root), index_dir=vpr_dm.index_dir, index=IndexConfig(angle_deg=20.0),
                      num_workers=0).setup("fit")


def test_bev_pretrain_batches(tiny_root, tmp_path):
    dm = BEVPretrainDataModule(str(tiny_root), transform=ResizeCrop((176, 64)), batch_size=3, num_workers=0,
                               pin_memory=False, cache_dir=str(tmp_path / "cache"), val_fraction=0.0)
    dm.setup("fit")
    rows_train = set(dm.train_set.rows.tolist())
    assert rows_train == set(dm.index.rows(["train", "bev_only"]).tolist())
    assert set(dm.val_set.rows.tolist()) == set(dm.index.rows("test").tolist())
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (3, 3, 64, 176)
    assert batch["gt"].shape == (3, 3, 200, 200) and set(batch["gt"].unique().tolist()) <= {0, 1}
    assert len(batch["token"]) == 3 and batch["token"][0] == dm.samples.token[int(batch["id"][0])]
    assert batch["intrinsics"].shape == (3, 3, 3) and batch["post_rot"].shape == (3, 3, 3)
    assert batch["post_tran"].shape == (3, 3) and batch["bev_from_camera"].shape == (3, 4, 4)
    # bev_from_camera maps the camera centre to (0, 0, height) and the optical axis to +x.
    T = batch["bev_from_camera"][0].double().numpy()
    assert np.allclose(T[:2, 3], 0, atol=1e-6) and 1.3 < T[2, 3] < 1.7
    assert (T[:3, :3] @ [0, 0, 1.0])[0] > 0.99
    # Ground truth equals the rasteriser's, and the cache now holds it and the resized images.
    i = int(batch["id"][0])
    s = dm.samples
    ref = BEVGroundTruth(tiny_root)(s.token[i], s.location[i], s.rotation[i], s.translation[i])
    assert np.array_equal(batch["gt"][0].numpy(), ref)
    cached = list((tmp_path / "cache").rglob("*.png"))
    assert len(cached) >= 3
    again = dm.images.load(i)[0]
    fresh = dm.images.transform(cv2.imread(str(s.image_path(i)))[..., ::-1])[0]
    assert np.array_equal(again, fresh)  # lossless: the cache changes no pixel
    assert np.array_equal(batch["image"][0].permute(1, 2, 0).numpy(), fresh)  # first epoch, through the loader


def test_epochs_draw_new_tuples_through_the_loader(vpr_dm):
    loader = vpr_dm.train_dataloader()
    ids0 = torch.cat([b["ids"] for b in loader])
    again = torch.cat([b["ids"] for b in loader])
    assert torch.equal(ids0, again)  # same epoch, same tuples and order
    loader.sampler.set_epoch(1)  # what Lightning calls at each epoch
    ids1 = torch.cat([b["ids"] for b in loader])
    assert not torch.equal(ids0, ids1)
    assert sorted(ids0[:, 0].tolist()) == sorted(ids1[:, 0].tolist())  # every query once per epoch


def test_negative_min_distance(vpr_dm):
    from bev2pr.data.datasets import VPRTupleDataset

    dm = vpr_dm
    ds = VPRTupleDataset(dm.index, dm.images, n_negatives=3, negative_min_dist_m=25.0)
    xy = np.stack([dm.index["x"], dm.index["y"]], 1)
    for k in range(len(ds)):
        q = ds.queries[k]
        cand = ds.candidates(k)
        assert (np.linalg.norm(xy[cand] - xy[q], axis=1) >= 25.0).all()
        assert len(cand) <= len(dm.train_set.candidates(k))


def test_hard_positive_fraction_draws_other_light_positives(vpr_dm):
    from bev2pr.data.datasets import VPRTupleDataset
    from bev2pr.protocol import pair_difficulty

    dm = vpr_dm
    cond = np.asarray(dm.index["condition"]).astype(str)
    always = VPRTupleDataset(dm.index, dm.images, n_negatives=3, hard_positive_fraction=1.0)
    never = VPRTupleDataset(dm.index, dm.images, n_negatives=3, hard_positive_fraction=0.0)
    with_hard = 0
    for k in range(len(always)):
        q = always.queries[k]
        kinds = {pair_difficulty(cond[q], cond[p]) for p in always._pos[k]}
        for epoch in range(3):
            kind = pair_difficulty(cond[q], cond[always.draw(k, epoch)[1]])
            if "hard" in kinds:  # a query with an other-light positive always gets one
                assert kind == "hard"
                with_hard += 1
        # 0 is the paper's draw, exactly the tuples of the default dataset
        assert np.array_equal(never.draw(k, 1), dm.train_set.draw(k, 1))
    assert with_hard > 0
    with pytest.raises(ValueError, match=r"hard_positive_fraction must lie in \[0, 1\], got 1.5"):
        VPRDataModule(str(dm.dataroot), hard_positive_fraction=1.5)


def test_crop_bottom_checked():
    with pytest.raises(ValueError, match=r"crop_bottom=500 does not fit.*0 ≤ crop_bottom ≤ 140"):
        ResizeCrop((704, 256), crop_bottom=500).matrices(1600, 900)


def test_augmented_views_are_fixed_draws_of_the_augmentation(vpr_dm):
    """A training tuple's images are views: view 0 the image, view v ≥ 1 the augmentation drawn from
    (seed, v, row) whatever the epoch; the rows drawn are those without views, and a view's cameras without the
    image are those with it (the augmentation's geometry is in post_rot / post_tran)."""
    from bev2pr.data.datasets import ImageViews, VPRTupleDataset, view_rng

    dm = vpr_dm
    aug = ImageAugment(scale=(0.9, 1.1), shift=0.05, brightness=0.8, contrast=0.5)
    views = ImageViews(aug, views=3, p=0.7)
    ds = VPRTupleDataset(dm.index, dm.images, n_negatives=3, views=views)
    seen = set()
    for k in range(len(ds)):
        for epoch in range(2):
            rows, shown = ds.draw_views(k, epoch)
            assert np.array_equal(rows, dm.train_set.draw(k, epoch))  # views do not change the tuples
            item = ds[(k, epoch)]
            assert torch.equal(item["views"], torch.from_numpy(shown))
            for j, (r, v) in enumerate(zip(rows, shown)):
                seen.add(int(v))
                plain = dm.images.item(int(r))
                if v == 0:
                    assert torch.equal(item["images"][j], plain["image"])
                    continue
                img, post_rot, post_tran = aug(dm.images.load(int(r))[0], plain["post_rot"].double().numpy(),
                                               plain["post_tran"].double().numpy(), view_rng(0, int(v), int(r)))
                assert torch.equal(item["images"][j], torch.from_numpy(img).permute(2, 0, 1))
                np.testing.assert_allclose(item["post_rot"][j].numpy(), post_rot, atol=1e-5)
                cams = views.item(dm.images, int(r), int(v), image=False)
                assert "image" not in cams
                np.testing.assert_allclose(cams["post_tran"].numpy(), post_tran, atol=1e-4)
    assert seen == {0, 1, 2, 3}
    with pytest.raises(ValueError, match=r"augment_views must be an integer ≥ 1 .* got 0"):
        VPRDataModule(str(dm.dataroot), augment={"brightness": 0.5}, augment_views=0)
    with pytest.raises(ValueError, match=r"augment_p must lie in \[0, 1\] .* got 2"):
        VPRDataModule(str(dm.dataroot), augment={"brightness": 0.5}, augment_p=2)
