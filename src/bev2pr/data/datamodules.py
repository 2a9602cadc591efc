"""LightningDataModules: Stage I (BEV pre-training) and Stage II (VPR tuples + retrieval evaluation).

One source for each sample: the index folder holds every sample's camera (intrinsics, pose, image
size), so ``setup`` reads the index and not the devkit. The devkit is read once, in ``prepare_data``
(rank 0), when the index folder does not exist yet; that is also where the images are checked.
Without ``index_dir`` the index is built in memory in ``setup`` (on every rank).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from bev2pr.data.datasets import (
    IMAGE_CACHE_VERSION,
    BEVPretrainDataset,
    EpochSampler,
    EvalImages,
    FrontCameraImages,
    ImageViews,
    VPRTupleDataset,
)
from bev2pr.data.errors import DatasetError
from bev2pr.data.ground_truth import BEVGroundTruth, RasterConfig
from bev2pr.data.index import IndexConfig, VPRIndex, build_index, carve_validation
from bev2pr.data.reading import FrontCameraSamples, check_dataroot, read_front_camera, tables_hash
from bev2pr.data.transforms import ImageAugment, ResizeCrop
from bev2pr.eval.recall import RetrievalGroundTruth
from bev2pr.geometry import BEVGrid
from bev2pr.protocol import DEFAULT_VAL_FRACTION
from bev2pr.utils.config import as_config, init_args, plain
from bev2pr.utils.io import check_output_dir


def default_num_workers() -> int:
    """DataLoader workers that fit the machine: the cores this process may use, at most 8."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        cores = os.cpu_count() or 1
    return min(8, cores)


def _check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise DatasetError(f"{name} must be an integer ≥ {low}, got {value!r}")


class _NuScenesData(L.LightningDataModule):
    """Shared set-up: the index (loaded, or built once), the samples it holds, the image loader."""

    def __init__(self, dataroot: str, version: str = "v1.0-trainval", index_dir: str | None = None,
                 index: IndexConfig = IndexConfig(), transform: ResizeCrop = ResizeCrop(), batch_size: int = 8,
                 num_workers: int | None = None, pin_memory: bool | None = None, cache_dir: str | None = None,
                 strict_conditions: bool = False, val_fraction: float = DEFAULT_VAL_FRACTION) -> None:
        super().__init__()
        _check_int("batch_size", batch_size, 1)
        if not (isinstance(val_fraction, (int, float)) and math.isfinite(val_fraction) and 0 <= val_fraction < 1):
            raise DatasetError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
        self.val_fraction = float(val_fraction)
        if num_workers is None:
            num_workers = default_num_workers()
        _check_int("num_workers", num_workers, 0)
        if pin_memory is None:
            pin_memory = torch.cuda.is_available()
        index, transform = as_config(IndexConfig, index, "index"), as_config(ResizeCrop, transform, "transform")
        index.validate()
        self.dataroot, self.version = str(dataroot), version
        self.index_dir = index_dir
        self.index_config, self.transform = index, transform
        self.batch_size, self.num_workers, self.pin_memory = batch_size, num_workers, pin_memory
        self.cache_dir = cache_dir
        self.strict_conditions = strict_conditions
        self.index: VPRIndex | None = None
        self.samples: FrontCameraSamples | None = None

    def _read(self) -> FrontCameraSamples:
        samples = read_front_camera(self.dataroot, self.version, strict_conditions=self.strict_conditions)
        samples.check_images()
        return samples

    def prepare_data(self) -> None:
        """Build and save the index when ``index_dir`` has none yet (the only place that reads the devkit)."""
        if self.index_dir is None or (Path(self.index_dir) / "meta.json").is_file():
            return
        check_output_dir(self.index_dir, "index", flag="index_dir")  # before minutes of building
        build_index(self._read(), self.index_config).save(self.index_dir)

    def _load_index(self) -> VPRIndex:
        if self.index_dir is None:
            return build_index(self._read(), self.index_config)
        if not (Path(self.index_dir) / "meta.json").is_file():
            self.prepare_data()  # set up without a Trainer: build it here
        root = check_dataroot(self.dataroot, self.version)
        return VPRIndex.load(self.index_dir, expect=self.index_config, tables_sha256=tables_hash(root, self.version),
                             source=str(root / self.version))

    def setup(self, stage: str | None = None) -> None:
        if self.index is None:
            self.index = self._load_index()
            self.samples = self.index.samples(self.dataroot)
        # One carve for both stages: the same index, fraction and seed give the same validation scenes.
        self.splits = carve_validation(self.index, self.val_fraction, self.index_config.seed)
        for w, h in sorted(set(zip(self.samples.width.tolist(), self.samples.height.tolist()))):
            self.transform.params(w, h)  # a crop that does not fit fails here, not in a worker
        self.images = FrontCameraImages(self.samples, self.transform, self.cache_dir)

    def carve(self) -> dict:
        """What a checkpoint records of this DataModule's validation carve, so that the next stage can check
        that it validates on the scenes this one left out: ``val_fraction``, the ``val`` scenes' names and the
        index's ``tables_sha256`` (the dataset they are scenes of)."""
        if self.index is None:
            self.setup()
        scenes = np.unique(np.asarray(self.index["scene_name"])[self.splits == "val"]).tolist()
        return {"val_fraction": self.val_fraction, "val_scenes": [str(s) for s in scenes],
                "tables_sha256": self.index.meta.get("tables_sha256")}

    def state_dict(self) -> dict:
        """Saved in every checkpoint by Lightning (under this class's name): the carve (:meth:`carve`)."""
        return {"carve": self.carve()} if self.index is not None else {}

    def content_key(self) -> str:
        """A sha256 of what a model sees of every sample: the index's tables and settings, the image
        transform, and each image file's size and modification time (to key caches of model outputs)."""
        h = hashlib.sha256(json.dumps({"tables": self.index.meta.get("tables_sha256"),
                                       "index": plain(self.index_config), "transform": plain(self.transform),
                                       "images": IMAGE_CACHE_VERSION}, sort_keys=True).encode())
        for i in range(len(self.samples)):
            try:
                st = self.samples.image_path(i).stat()
                h.update(f"{self.samples.image[i]}:{st.st_size}:{st.st_mtime_ns};".encode())
            except OSError:
                h.update(f"{self.samples.image[i]}:missing;".encode())
        return h.hexdigest()

    def rows(self, split: str) -> np.ndarray:
        """Index rows of ``train``, ``val``, ``test`` or ``bev_only`` (after carving the validation split)."""
        return np.nonzero(self.splits == split)[0]

    def _epoch_sampler(self, n: int) -> EpochSampler:
        """A fresh order each epoch, fixed by ``seed`` and the trainer's epoch (so a resumed run draws alike)."""
        trainer = self.trainer
        return EpochSampler(n, self.seed, epoch_fn=(lambda: trainer.current_epoch) if trainer is not None else None)

    def _loader(self, ds, shuffle: bool, batch_size: int | None = None, sampler=None,
                persistent: bool = True) -> DataLoader:
        return DataLoader(ds, batch_size=batch_size or self.batch_size, shuffle=shuffle if sampler is None else None,
                          sampler=sampler, num_workers=self.num_workers, pin_memory=self.pin_memory,
                          persistent_workers=persistent and self.num_workers > 0, drop_last=False)


class BEVPretrainDataModule(_NuScenesData):
    """Stage I data: trains on the ``train`` and ``bev_only`` scenes less the validation scenes, validates on
    those (carved from train exactly as :class:`VPRDataModule` carves them: ``val_fraction``), tests on ``test``.

    No checkpoint choice reads a test sample, and Stage II's validation scenes are maps of scenes Stage I never
    trained on, as its test scenes are. Batches are dicts of :class:`~bev2pr.data.datasets.BEVPretrainDataset`
    items stacked on dim 0 (``token`` a list). Predictions run over the ``test`` split.

    Args:
        dataroot: nuScenes dataroot, real or from ``bev2pr synth``.
        version: table folder, e.g. ``v1.0-trainval``.
        index_dir: the VPR-NuScenes index folder (``bev2pr index --out``); built there once when absent.
            ``None``: built in memory on every set-up.
        index: the index's thresholds and split; must match those of ``index_dir``. Its ``ahead_m`` is
            the centre of the BEV map.
        transform: resize and crop of the images to the network input.
        raster: how the ground truth is drawn (line width, map size, resolution).
        batch_size: samples per batch.
        num_workers: DataLoader worker processes (``None``: the usable cores, at most 8).
        pin_memory: pin batches in page-locked memory, for faster copies to a GPU (``None``: when CUDA is there).
        cache_dir: keeps resized images and ground truth on disk between runs (``None``: no cache).
        strict_conditions: fail on scene descriptions that name no condition (index building only).
        augment: random augmentation of the training images (``None``: none, the paper's reading);
            validation, test and prediction images are never augmented.
        seed: seed of the training order and of the augmentation draws (with the epoch and the item).
        val_fraction: share of each condition's training scenes moved to the validation split and left out of
            training; give Stage II the same value (0: none; then validation runs on the test split).
    """

    def __init__(self, dataroot: str, version: str = "v1.0-trainval", index_dir: str | None = None,
                 index: IndexConfig = IndexConfig(), transform: ResizeCrop = ResizeCrop(),
                 raster: RasterConfig = RasterConfig(), batch_size: int = 8, num_workers: int | None = None,
                 pin_memory: bool | None = None, cache_dir: str | None = None, strict_conditions: bool = False,
                 augment: ImageAugment | None = None, seed: int = 0,
                 val_fraction: float = DEFAULT_VAL_FRACTION) -> None:
        super().__init__(dataroot, version, index_dir, index, transform, batch_size, num_workers, pin_memory,
                         cache_dir, strict_conditions, val_fraction)
        self.raster = as_config(RasterConfig, raster, "raster")
        self.augment = as_config(ImageAugment, augment, "augment") if augment is not None else None
        _check_int("seed", seed, 0)
        self.seed = seed
        args = locals()
        self.save_hyperparameters({k: plain(args[k]) for k in init_args(type(self))})

    @property
    def bev_grid(self) -> BEVGrid:
        """The grid of the ground truth: ``raster``'s size and resolution, centred ``index.ahead_m`` ahead."""
        return self.raster.grid(self.index_config.ahead_m)

    def setup(self, stage: str | None = None) -> None:
        super().setup(stage)
        cache = self.samples.cache_root(self.cache_dir) if self.cache_dir is not None else None
        gt = BEVGroundTruth(self.dataroot, cache, self.bev_grid, self.raster.line_width_m)
        gt.prepare(self.samples.location)  # a missing or broken map fails here, not in a worker
        train = np.sort(np.concatenate([self.rows("train"), self.rows("bev_only")]))
        self.train_set = BEVPretrainDataset(train, self.images, gt, self.augment, self.seed)
        self.val_set = BEVPretrainDataset(self.rows("val" if self.val_fraction > 0 else "test"), self.images, gt)
        self.test_set = BEVPretrainDataset(self.rows("test"), self.images, gt)
        if not len(self.train_set) or not len(self.val_set) or not len(self.test_set):
            raise DatasetError(f"the index of {self.dataroot} has {len(self.train_set)} train + bev_only, "
                               f"{len(self.val_set)} validation and {len(self.test_set)} test samples; Stage I "
                               f"needs all three")

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True, sampler=self._epoch_sampler(len(self.train_set)))

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.test_set, shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()


class VPRDataModule(_NuScenesData):
    """Stage II data: tuples of the train split; a validation split carved from it; the test split.

    Training batches: ``images`` (B, 1 + P + N, 3, H, W) uint8 (query, positives, negatives), their
    cameras (``intrinsics``, ``post_rot``, ``post_tran``, ``bev_from_camera``, each (B, 1 + P + N, …))
    and ``ids`` (with ``augment``, also ``views``: which augmented view each image is, 0 for the image itself);
    tuples are drawn anew each epoch (:class:`~bev2pr.data.datasets.EpochSampler`) and the training loader starts
    fresh workers every epoch, so a negative sampler installed between epochs
    (hard-negative mining) is used from the next epoch on. Validation and test batches: ``image``
    (B, 3, H, W) uint8, the cameras, ``id`` (index rows) and ``token``, of the ``val`` and ``test``
    samples. VPR-NuScenes has no validation split, so :attr:`splits` moves whole training scenes to
    ``val`` (``val_fraction``, condition-stratified, deterministic): checkpoints are selected without
    looking at test, and test stays the paper's protocol. A LightningModule builds its ``RecallAtK``
    from :attr:`index` and :attr:`splits`. With ``load_images=False`` batches hold no images (for a
    model that reads cached features).

    Args:
        dataroot: nuScenes dataroot, real or from ``bev2pr synth``.
        version: table folder, e.g. ``v1.0-trainval``.
        index_dir: the VPR-NuScenes index folder (``bev2pr index --out``); built there once when absent.
        index: the index's thresholds and split; must match those of ``index_dir``.
        transform: resize and crop of the images to the network input.
        batch_size: tuples per training batch.
        num_workers: DataLoader worker processes (``None``: the usable cores, at most 8).
        pin_memory: pin batches in page-locked memory (``None``: when CUDA is there).
        cache_dir: keeps resized images on disk between runs (``None``: no cache).
        strict_conditions: fail on scene descriptions that name no condition (index building only).
        n_positives: positives per tuple.
        n_negatives: negatives per tuple (paper: 6).
        eval_batch_size: images per validation / test batch (default ``batch_size``).
        seed: seed of the tuple draws (with the epoch and the item).
        negative_min_dist_m: also keep samples closer than this to the query out of its negatives
            (0: the paper's rule).
        hard_positive_fraction: chance that a tuple's positive is one of the query's other-light (hard,
            Table 1) positives when it has any (0: uniform over its positives, the paper's draw).
        val_fraction: share of each condition's training scenes moved to the validation split (0: none;
            then validation runs on the test split); Stage I's DataModule must carve the same.
        load_images: put the images in the batches (``False`` when the model reads cached features).
        predict_split: the samples ``predict`` describes: ``train``, ``val``, ``test``, ``bev_only`` or ``all``.
        val_against_train: validation queries (the ``val`` samples) search the ``train`` samples too, as a
            database of mapped runs (``False``: the ``val`` samples alone, which on a small world hold few
            queries); see :meth:`retrieval_ground_truth`.
        augment: random augmentation of the training tuples' images (``None``: none, the paper's reading), e.g.
            ``{brightness: 0.8, contrast: 0.5, saturation: 0.5}`` for other light; validation, test and prediction
            images are never augmented. Each training image has ``augment_views`` fixed augmented views
            (:class:`~bev2pr.data.datasets.ImageViews`), so that a model training from cached features caches
            each view once.
        augment_views: augmented views of each training image.
        augment_p: chance that a tuple's image is shown as one of its augmented views.
    """

    PREDICT_SPLITS = ("train", "val", "test", "bev_only", "all")

    def __init__(self, dataroot: str, version: str = "v1.0-trainval", index_dir: str | None = None,
                 index: IndexConfig = IndexConfig(), transform: ResizeCrop = ResizeCrop(), batch_size: int = 8,
                 num_workers: int | None = None, pin_memory: bool | None = None, cache_dir: str | None = None,
                 strict_conditions: bool = False, n_positives: int = 1, n_negatives: int = 6,
                 eval_batch_size: int | None = None, seed: int = 0, negative_min_dist_m: float = 0.0,
                 val_fraction: float = DEFAULT_VAL_FRACTION, load_images: bool = True, predict_split: str = "test",
                 hard_positive_fraction: float = 0.0, val_against_train: bool = True,
                 augment: ImageAugment | None = None, augment_views: int = 4, augment_p: float = 0.5) -> None:
        super().__init__(dataroot, version, index_dir, index, transform, batch_size, num_workers, pin_memory,
                         cache_dir, strict_conditions, val_fraction)
        self.views = ImageViews(as_config(ImageAugment, augment, "augment"), augment_views, augment_p) \
            if augment is not None else None
        _check_int("n_positives", n_positives, 1)
        _check_int("n_negatives", n_negatives, 1)
        if eval_batch_size is not None:
            _check_int("eval_batch_size", eval_batch_size, 1)
        if not (math.isfinite(negative_min_dist_m) and negative_min_dist_m >= 0):
            raise DatasetError(f"negative_min_dist_m must be a finite number ≥ 0, got {negative_min_dist_m!r}")
        if not (math.isfinite(hard_positive_fraction) and 0 <= hard_positive_fraction <= 1):
            raise DatasetError(f"hard_positive_fraction must lie in [0, 1], got {hard_positive_fraction!r}")
        if predict_split not in self.PREDICT_SPLITS:
            raise DatasetError(f"predict_split must be one of {', '.join(self.PREDICT_SPLITS)}, got {predict_split!r}")
        self.predict_split = predict_split
        self.n_positives, self.n_negatives, self.seed = n_positives, n_negatives, seed
        self.negative_min_dist_m, self.hard_positive_fraction = negative_min_dist_m, hard_positive_fraction
        self.eval_batch_size = eval_batch_size
        self.load_images, self.val_against_train = load_images, val_against_train
        args = locals()
        self.save_hyperparameters({k: plain(args[k]) for k in init_args(type(self))})

    def setup(self, stage: str | None = None) -> None:
        super().setup(stage)
        train_rows = np.nonzero(self.splits == "train")[0]
        self.train_set = VPRTupleDataset(self.index, self.images, train_rows, self.n_positives, self.n_negatives,
                                         self.seed, self.negative_min_dist_m, self.load_images, split_name="train",
                                         hard_positive_fraction=self.hard_positive_fraction, views=self.views)
        if self.val_fraction == 0:
            val_rows = self.rows("test")
        elif self.val_against_train:
            val_rows = np.sort(np.concatenate([self.rows("val"), train_rows]))
        else:
            val_rows = self.rows("val")
        self.val_set = EvalImages(val_rows, self.images, self.load_images)
        self.test_set = EvalImages(self.rows("test"), self.images, self.load_images)

    def retrieval_ground_truth(self) -> RetrievalGroundTruth:
        """The protocol of validation and test, over index rows: a test query ranks the other test samples;
        a validation query (a ``val`` sample) ranks the ``val`` and, with ``val_against_train``, the ``train``
        samples, which are candidates only. Frames of the query's scene are never ranked."""
        split = self.splits.copy()
        if self.val_against_train:
            split[split == "val"] = "train"  # one pool; only the val samples ask
        return RetrievalGroundTruth.from_index(self.index, split=split, queries=self.splits != "train")

    def image_loader(self, rows: np.ndarray, batch_size: int | None = None, view: int = 0) -> DataLoader:
        """Images and cameras of any index rows (e.g. to precompute a model's frozen features); with ``view`` ≥ 1,
        that augmented view of each (``augment``)."""
        return self._loader(EvalImages(rows, self.images, views=self.views, view=view), shuffle=False,
                            batch_size=batch_size or self.eval_batch_size)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True, sampler=self._epoch_sampler(len(self.train_set)),
                            persistent=False)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, shuffle=False, batch_size=self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.test_set, shuffle=False, batch_size=self.eval_batch_size)

    def predict_dataloader(self) -> DataLoader:
        rows = np.arange(len(self.index)) if self.predict_split == "all" else self.rows(self.predict_split)
        return self._loader(EvalImages(rows, self.images, self.load_images), shuffle=False,
                            batch_size=self.eval_batch_size)


__all__ = ["BEVPretrainDataModule", "VPRDataModule"]
