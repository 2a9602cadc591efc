"""LightningDataModules: Stage I (BEV pre-training) and Stage II (VPR tuples + retrieval evaluation)."""
from __future__ import annotations

import math
from pathlib import Path

import lightning as L
from torch.utils.data import DataLoader

from bev2pr.bev.rasterize import BEVGroundTruth, RasterConfig
from bev2pr.data.datasets import (
    BEVPretrainDataset,
    EpochSampler,
    EvalImages,
    FrontCameraImages,
    VPRTupleDataset,
    align,
)
from bev2pr.data.index import IndexConfig, VPRIndex, build_index
from bev2pr.data.reading import FrontCameraSamples, read_front_camera
from bev2pr.data.transforms import ResizeCrop
from bev2pr.utils.io import check_output_dir


def _check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer ≥ {low}, got {value!r}")


class _NuScenesData(L.LightningDataModule):
    """Shared set-up: read the dataroot, load (or build) the index, prepare the image loader."""

    def __init__(self, dataroot: str, version: str = "v1.0-trainval", index_dir: str | None = None,
                 image_size: tuple[int, int] = (704, 256), crop_bottom: int = 0, batch_size: int = 8,
                 num_workers: int = 4, pin_memory: bool = True, cache_dir: str | None = None,
                 dist_m: float = 10.0, angle_deg: float = 30.0, split_seed: int = 0,
                 test_fraction: float = 0.3) -> None:
        super().__init__()
        _check_int("batch_size", batch_size, 1)
        _check_int("num_workers", num_workers, 0)
        self.save_hyperparameters()
        self.dataroot, self.version = dataroot, version
        self.index_dir = index_dir
        self.transform = ResizeCrop(tuple(image_size), crop_bottom)
        self.batch_size, self.num_workers, self.pin_memory = batch_size, num_workers, pin_memory
        self.cache_dir = cache_dir
        self.index_config = IndexConfig(dist_m=dist_m, angle_deg=angle_deg, seed=split_seed,
                                        test_fraction=test_fraction)
        self.index_config.validate()
        self.samples: FrontCameraSamples | None = None
        self.index: VPRIndex | None = None

    def prepare_index(self) -> VPRIndex:
        """Load ``index_dir`` (checking its settings) or build the index, writing it there if given."""
        samples = self.samples or read_front_camera(self.dataroot, self.version)
        if self.index_dir is not None and (Path(self.index_dir) / "meta.json").is_file():
            return VPRIndex.load(self.index_dir, expect=self.index_config, tables_sha256=samples.tables_sha256,
                                 source=f"{samples.dataroot / samples.version}")
        if self.index_dir is not None:
            check_output_dir(self.index_dir, "index", flag="index_dir")  # before minutes of building
        index = build_index(samples, self.index_config)
        if self.index_dir is not None:
            index.save(self.index_dir)
        return index

    def setup(self, stage: str | None = None) -> None:
        if self.samples is None:
            self.samples = read_front_camera(self.dataroot, self.version)
            self.samples.check_images()
        if self.index is None:
            self.index = self.prepare_index()
        self.sample_of_row = align(self.samples, self.index)
        self.images = FrontCameraImages(self.samples, self.transform, self.cache_dir)

    def _loader(self, ds, shuffle: bool, batch_size: int | None = None, sampler=None,
                persistent: bool = True) -> DataLoader:
        return DataLoader(ds, batch_size=batch_size or self.batch_size, shuffle=shuffle if sampler is None else None,
                          sampler=sampler, num_workers=self.num_workers, pin_memory=self.pin_memory,
                          persistent_workers=persistent and self.num_workers > 0, drop_last=False)


class BEVPretrainDataModule(_NuScenesData):
    """Stage I data: trains on the ``train`` and ``bev_only`` scenes, validates on ``test``.

    Batches are dicts of :class:`bev2pr.data.datasets.BEVPretrainDataset` items stacked on dim 0.
    Ground truth rasters are cached under ``cache_dir`` when given.
    """

    def __init__(self, *args, line_width_m: float = 0.5, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.raster = RasterConfig(line_width_m=line_width_m)

    def setup(self, stage: str | None = None) -> None:
        super().setup(stage)
        cache = self.samples.cache_root(self.cache_dir) if self.cache_dir is not None else None
        gt = BEVGroundTruth(self.dataroot, cache, self.raster)
        gt.prepare(self.samples.location)  # a missing map fails here, not in a worker
        self.train_set = BEVPretrainDataset(self.index, self.index.rows(["train", "bev_only"]), self.images, gt,
                                            self.sample_of_row)
        self.val_set = BEVPretrainDataset(self.index, self.index.rows("test"), self.images, gt, self.sample_of_row)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, shuffle=False)


class VPRDataModule(_NuScenesData):
    """Stage II data: tuples of the train split and the test split for recall@k.

    Training batches: ``images`` (B, 1 + P + N, 3, H, W) (query, positives, negatives) and ``ids``;
    tuples are drawn anew each epoch (:class:`~bev2pr.data.datasets.EpochSampler`) and the training
    loader starts fresh workers every epoch, so a negative sampler installed between epochs
    (hard-negative mining) is used from the next epoch on.
    Validation/test batches: ``image`` (B, 3, H, W) and ``id`` (index rows) of every test sample; feed
    them to :meth:`recall_metric`'s ``RecallAtK``. VPR-NuScenes has no validation split: validation
    *is* the test split, as in the paper's protocol; do not select checkpoints on it when reporting.
    """

    def __init__(self, *args, n_positives: int = 1, n_negatives: int = 6, eval_batch_size: int | None = None,
                 seed: int = 0, negative_min_dist_m: float = 0.0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _check_int("n_positives", n_positives, 1)
        _check_int("n_negatives", n_negatives, 1)
        if eval_batch_size is not None:
            _check_int("eval_batch_size", eval_batch_size, 1)
        if not (math.isfinite(negative_min_dist_m) and negative_min_dist_m >= 0):
            raise ValueError(f"negative_min_dist_m must be a finite number ≥ 0, got {negative_min_dist_m!r}")
        self.n_positives, self.n_negatives, self.seed = n_positives, n_negatives, seed
        self.negative_min_dist_m = negative_min_dist_m
        self.eval_batch_size = eval_batch_size

    def setup(self, stage: str | None = None) -> None:
        super().setup(stage)
        self.train_set = VPRTupleDataset(self.index, self.images, self.sample_of_row, "train", self.n_positives,
                                         self.n_negatives, self.seed, self.negative_min_dist_m)
        self.eval_set = EvalImages(self.index.rows("test"), self.images, self.sample_of_row)

    def recall_metric(self, k=(1, 5, 10)):
        """A fresh :class:`bev2pr.eval.RecallAtK` for this index."""
        from bev2pr.eval.recall import RecallAtK, RetrievalGroundTruth

        return RecallAtK(RetrievalGroundTruth.from_index(self.index), k=k)

    def train_dataloader(self) -> DataLoader:
        trainer = self.trainer
        sampler = EpochSampler(len(self.train_set), self.seed,
                               epoch_fn=(lambda: trainer.current_epoch) if trainer is not None else None)
        return self._loader(self.train_set, shuffle=True, sampler=sampler, persistent=False)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.eval_set, shuffle=False, batch_size=self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self.val_dataloader()


__all__ = ["BEVPretrainDataModule", "VPRDataModule"]
