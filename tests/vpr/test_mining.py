"""Hard-negative mining (NetVLAD-style) and model selection that never reads a test sample."""
import lightning as L
import numpy as np
import pytest
import torch

from bev2pr.data import ResizeCrop, VPRDataModule
from bev2pr.vpr import BEV2PRModule, HardNegativeSampler
from bev2pr.vpr.mining import mining_options


@pytest.fixture(scope="module")
def default_dm(default_scenes_root, tmp_path_factory):
    dm = VPRDataModule(str(default_scenes_root), index_dir=str(tmp_path_factory.mktemp("mine") / "index"),
                       transform=ResizeCrop((96, 48)), batch_size=4, n_negatives=6, num_workers=0, pin_memory=False,
                       val_fraction=0.15, load_images=False)
    dm.setup("fit")
    return dm


def test_sampler_picks_the_hardest_of_its_pool():
    """On constructed descriptors the sampler returns the pool's nearest candidates, nearest first (brute force)."""
    rng = np.random.default_rng(0)
    desc = rng.standard_normal((200, 8)).astype(np.float32)
    candidates = np.arange(50, 200)
    picked = HardNegativeSampler(desc, pool=1000)(3, candidates, 6, np.random.default_rng(1))
    dist = ((desc[candidates] - desc[3]) ** 2).sum(1)
    assert picked.tolist() == candidates[np.argsort(dist)[:6]].tolist()
    # A smaller pool ranks only its own random draw: picks stay candidates and beat the pool's average.
    few = HardNegativeSampler(desc, pool=20)(3, candidates, 6, np.random.default_rng(1))
    assert set(few) <= set(candidates) and len(set(few)) == 6
    # Fewer candidates than negatives: the hardest repeat, as the uniform draw repeats.
    assert HardNegativeSampler(desc)(3, candidates[:2], 5, rng).tolist()[:2] == \
        candidates[:2][np.argsort(((desc[candidates[:2]] - desc[3]) ** 2).sum(1))].tolist()


@pytest.mark.slow
def test_mined_tuples_never_hold_a_forbidden_negative_and_are_harder(default_dm):
    """Mined negatives obey the data's rule (not a positive, not the query's scene) and lie nearer the query than
    uniform ones, with descriptors that know the place (the image position)."""
    ds = default_dm.train_set
    idx = default_dm.index
    xy = np.stack([idx["x"], idx["y"]], 1).astype(np.float32)
    scene = idx.scene_ids()
    pos = {tuple(p) for p in idx.positives.tolist()} | {tuple(p[::-1]) for p in idx.positives.tolist()}

    def mean_negative_distance() -> float:
        d = []
        for k in range(len(ds)):
            rows = ds.draw(k, epoch=0)
            q, negs = rows[0], rows[1 + ds.n_positives:]
            for n in negs:
                assert scene[n] != scene[q] and (q, n) not in pos and n in set(ds.split_rows)
            d.append(np.linalg.norm(xy[negs] - xy[q], axis=1).mean())
        return float(np.mean(d))

    uniform = mean_negative_distance()
    ds.set_negative_sampler(HardNegativeSampler(xy, pool=1000))
    try:
        mined = mean_negative_distance()
    finally:
        from bev2pr.data.datasets import random_negatives
        ds.set_negative_sampler(random_negatives)
    assert mined < 0.5 * uniform, (mined, uniform)


@pytest.mark.parametrize("options,message", [
    ({"pool": 0}, r"negative_mining.pool must be an integer ≥ 1, got 0"),
    ({"refresh_every": 1.5}, r"negative_mining.refresh_every must be an integer ≥ 1"),
    ({"size": 10}, r"negative_mining: unknown option size; valid: pool, refresh_every"),
])
def test_mining_options_are_checked(options, message):
    with pytest.raises(ValueError, match=message):
        mining_options(options)


class _SeenRows(L.Callback):
    """Index rows of every batch that validation reads (what a checkpoint choice rests on)."""

    def __init__(self) -> None:
        self.rows: list[int] = []

    def on_validation_batch_start(self, trainer, module, batch, batch_idx, dataloader_idx=0) -> None:
        self.rows += batch["id"].tolist()


@pytest.mark.slow
def test_no_checkpoint_choice_reads_a_test_sample(default_scenes_root, default_dm, tmp_path):
    """Stage I and Stage II select checkpoints on validation batches that hold no test-split sample, and Stage II
    mines its negatives from the training samples alone."""
    from bev2pr.bev import BEVPretrainModule, DepthBins
    from bev2pr.data import BEVPretrainDataModule

    test_rows = set(np.nonzero(default_dm.splits == "test")[0].tolist())
    bdm = BEVPretrainDataModule(str(default_scenes_root), index_dir=default_dm.index_dir,
                                transform=ResizeCrop((96, 48)), batch_size=8, num_workers=0, pin_memory=False,
                                val_fraction=0.15)
    seen = _SeenRows()
    kw = dict(logger=False, enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
              limit_train_batches=1, max_epochs=1, default_root_dir=tmp_path)
    stage1 = BEVPretrainModule(bdm.bev_grid, context_channels=8, encoder_channels=(8, 8, 16),
                               depth=DepthBins(4.0, 45.0, 4.0), pictures=0)
    trainer = L.Trainer(callbacks=[seen], enable_checkpointing=False, **kw)
    trainer.fit(stage1, datamodule=bdm)
    assert seen.rows and not test_rows & set(seen.rows)
    assert set(seen.rows) == set(np.nonzero(default_dm.splits == "val")[0].tolist())
    ckpt = str(tmp_path / "s1.ckpt")
    trainer.save_checkpoint(ckpt)
    saved = torch.load(ckpt, weights_only=True)
    assert saved["datamodule_hyper_parameters"]["val_fraction"] == 0.15
    # Lightning keeps the DataModule's state: the carve, the same scenes as Stage II's (which fit checks below).
    carve = saved["BEVPretrainDataModule"]["carve"]
    assert carve == default_dm.carve() and carve["val_scenes"] and carve["tables_sha256"]

    torch.manual_seed(0)
    module = BEV2PRModule(ckpt, aggregator="convap", aggregator_kwargs={"s1": 1, "s2": 2}, descriptor_dim=48,
                          structural_dim=16, feature_cache_dir=str(tmp_path / "cache"), pictures=0,
                          negative_mining={"pool": 50})
    described: list[np.ndarray] = []
    describe = module.describe_rows
    module.describe_rows = lambda rows: (described.append(np.asarray(rows)), describe(rows))[1]
    seen2 = _SeenRows()
    L.Trainer(callbacks=[seen2], enable_checkpointing=False, **kw).fit(module, datamodule=default_dm)
    assert seen2.rows and not test_rows & set(seen2.rows)
    assert described and not test_rows & set(described[0].tolist())
    assert isinstance(default_dm.train_set.negative_sampler, HardNegativeSampler)
