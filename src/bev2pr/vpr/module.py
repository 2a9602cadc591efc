"""``BEV2PRModule``: Stage II training of :class:`~bev2pr.vpr.BEV2PRNet` (paper §III-F, §IV-B).

Loss ``α·L_F + β·L_V + γ·L_S`` (:class:`~bev2pr.vpr.loss.MultiHeadTripletLoss`, margin 0.5) over the
triplets of a PML miner (default: the data's tuples), filtered by the VPR-NuScenes rules
(:class:`~bev2pr.vpr.loss.TripletFilter`); Adam, lr 1e-5, weight decay 1e-3 (paper). Validation and test
report ``RecallAtK`` (R@1/5/10, whole and easy / semi-hard / hard), built by the module from its
DataModule's index and splits, so Lightning moves and syncs it with the module. NetVLAD's clusters are
initialised from training features before the first epoch. With ``feature_cache_dir`` the frozen parts'
outputs are computed once (:class:`~bev2pr.vpr.cache.FrozenFeatureCache`) and every epoch runs only the
trainable parts. ``predict_step`` returns descriptors with their sample tokens.

The module receives tensors and the index from its DataModule (:class:`bev2pr.data.VPRDataModule`:
batches of ``images``, cameras and ``ids``), never a devkit object. An evaluation DataModule without an
index brings its own protocol instead, ``dm.retrieval_ground_truth()`` (KITTI,
:class:`bev2pr.data.kitti.KITTIOdometryDataModule`): it tests and predicts, never fits; when that ground
truth has groups, ``test`` also prints recall per group and their mean (the paper's Table 6) and writes it
to the run folder's ``test_recall.md``.
"""
from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor

from bev2pr.backbone import DEFAULT_TRUNK
from bev2pr.errors import Bev2prError
from bev2pr.eval import FusionWeightSearch, Rankings, RecallAtK, RetrievalGroundTruth
from bev2pr.eval.fusion import check_weights
from bev2pr.eval.recall import group_table
from bev2pr.geometry import CAMERA_KEYS
from bev2pr.utils.config import init_args, plain
from bev2pr.utils.io import exclusive_lock, write_image_atomic, write_text_atomic
from bev2pr.utils.schedule import LRSchedule, lr_scheduler_config
from bev2pr.utils.trainer import run_folder
from bev2pr.vpr.augment import make_bev_augment
from bev2pr.vpr.cache import (
    CACHE_VERSION,
    FrozenFeatureCache,
    ViewedFeatureCache,
    build_viewed_cache,
    cache_key,
    view_folder,
)
from bev2pr.vpr.checkpoint import Stage2Checkpoint, check_stage1_carve, read_stage1_checkpoint, stage1_for_stage2
from bev2pr.vpr.loss import MultiHeadTripletLoss, TripletFilter, TupleMiner, make_miner, mine, tuple_labels
from bev2pr.vpr.mining import HardNegativeSampler, mining_options
from bev2pr.vpr.net import BEV2PRNet, Descriptors
from bev2pr.vpr.visualize import retrieval_picture


class BEV2PRModule(L.LightningModule):
    """Stage II (module doc).

    Args:
        stage1_checkpoint: a checkpoint of ``bev2pr bev fit``, or its run folder (``runs/bev_pretrain``: the
            best checkpoint of its newest version, recorded as that file); needed for the structural stream and
            the shared bottom, ``None`` only for a plain single-stream network.
        aggregator: the visual stream's aggregator, by registry name (plugins included).
        aggregator_kwargs: its options, e.g. ``{s1: 2, s2: 2}`` for Conv-AP.
        descriptor_dim: length of the fused descriptor (paper: 640).
        structural_dim: length of the structural descriptor (the visual one gets the rest).
        structural: use the structural stream (paper Tables 3–4 "w" / ②④).
        share_bottom: the visual stream sits on Stage I's frozen bottom (Table 4 ②④).
        visual_weights: weights of the trunk parts the visual stream owns (``none``, ``imagenet``, a file).
        visual_head: keep ``conv_head`` + ``bn2`` (1280 channels, SiLU) in the visual stream: the paper's backbone
            "cropped at the last convolutional layer" (§IV-B); ``False`` ends at block 16 (320 channels).
        train_visual_bottom: without sharing, train the visual trunk's bottom too.
        bev_tap: the Stage I features the structural stream refines (``bottleneck``, ``splat``, ``decoder``, ``map``).
        normalize_fused: L2-normalise the fused descriptor (see :mod:`bev2pr.vpr.net`).
        structural_aggregator: the structural stream's pooling by registry name (paper: ``gem``).
        structural_aggregator_kwargs: its options, e.g. ``{s1: 4, s2: 4}`` for ``convap``.
        normalize_bev: divide each image's BEV features by their mean magnitude before the refinement
            (:class:`~bev2pr.vpr.BEV2PRNet`; ``False``: the paper's stream).
        structural_head: channels of an expansion (1×1 conv, BN, SiLU) before the structural pooling (0: none,
            the paper's stream; :class:`~bev2pr.vpr.BEV2PRNet`).
        w_s_init: initial fusion weight of the structural descriptor (paper: 1, as ``w_v``).
        refinement_strides: strides of the refinement's first four stages (``None``: the tap's default;
            :class:`~bev2pr.vpr.BEV2PRNet`).
        structural_layout: the structural stream as :class:`~bev2pr.vpr.layout.MapLayout` with these options
            (``{grid: 10, hidden: 32}``): Stage I's predicted map on a coarse grid plus a learned, zero-initialised
            residual, instead of the paper's refinement and GeM (needs ``bev_tap: map`` and ``structural_dim`` =
            classes × grid cells; ``None``: the paper's stream).
        fusion_weights: choose the fusion weight on the validation scenes instead of learning it: after every
            validation ``w_s`` becomes the value of this grid (``w_v`` = 1) whose fused descriptor scores best by
            the balanced R@1 (:class:`~bev2pr.eval.FusionWeightSearch`), and neither scalar trains; the logged
            ``val/`` recall is the chosen weight's (``None``: two learned scalars, the paper's).
        structural_warmup_epochs: train the structural stream alone (its loss γ·L_S only) for this many epochs
            before the joint loss (0: joint from the start, the paper's).
        bev_augment: random camera motion of the structural stream's BEV features while training,
            ``{shift_m: …, yaw_deg: …}``, and with ``range_m`` (``range_p``) a random visibility limit
            (:class:`~bev2pr.vpr.augment.BEVAugment`; ``None``: none, the paper's setting).
        margin: triplet margin (paper: 0.5).
        alpha: weight of the fused head's loss. beta: of the visual head's. gamma: of the structural head's.
        reducer: ``mean`` (over all triplets, the paper's average) or ``nonzero`` (over active triplets).
        miner: ``tuple`` (the data's tuples) or the name of a pytorch-metric-learning miner
            (``TripletMarginMiner``, ``BatchHardMiner``, ``MultiSimilarityMiner``…).
        miner_kwargs: the miner's options, e.g. ``{margin: 0.2, type_of_triplets: semihard}``.
        negative_mining: hard negatives, NetVLAD-style (:mod:`bev2pr.vpr.mining`): ``{pool: 1000,
            refresh_every: 1}``: every ``refresh_every`` epochs the training samples are described with the
            current weights, and each tuple's negatives are the hardest of a random pool of ``pool`` allowed
            ones (``None``: uniform random negatives, the data's draw).
        lr: Adam learning rate (paper: 1e-5).
        new_lr: learning rate of the parts that start from random weights — the aggregator, the refinement,
            the structural GeM, the fusion scalars and, with ``visual_weights: none``, ``conv_head`` (``None``:
            ``lr`` for everything, the paper's setting).
        fusion_gate: a learned per-image gate on the visual descriptor (:class:`~bev2pr.vpr.BEV2PRNet`; a deviation
            from the paper's two scalars).
        fusion_lr: learning rate of the two fusion scalars ``w_v``, ``w_s`` and of the gate (``None``: as the other
            new parts). At ``lr`` 1e-4 Adam moves a scalar by about 1e-4 a step, so in a short fit the learned
            fusion stays at its start; a larger rate lets the paper's learned weighting actually learn.
        weight_decay: Adam weight decay (paper: 1e-3).
        k: the ranks of recall@k.
        feature_cache_dir: keep the frozen parts' outputs here and train from them (``None``: compute every step).
        feature_cache_dtype: how the cache stores them: ``float16`` (half the disk) or ``float32`` (exact).
        netvlad_init_samples: training samples whose features initialise NetVLAD's clusters.
        stage1_hparams: Stage I's hyper-parameters (filled in from the checkpoint; lets a Stage II
            checkpoint load without the Stage I file).
        stage1_carve: the validation carve Stage I left out of its training (filled in from its checkpoint:
            ``{val_fraction, val_scenes, tables_sha256}``); ``fit`` and ``validate`` need its scenes to be the
            DataModule's validation scenes (only ``val_fraction`` is compared where no scenes are recorded), so
            that validation never measures maps of scenes Stage I trained on.
        pictures: hard validation queries drawn with their top 5 after every validation (TensorBoard and the
            run's ``pictures/``; ``0``: none).
        lr_schedule: learning-rate schedule of both groups, e.g. ``{name: cosine, warmup_epochs: 1}``
            (:class:`~bev2pr.utils.schedule.LRSchedule`; ``None``: constant ``lr`` / ``new_lr``).
        visual_trunk: the trunk of the parts the visual stream owns, ``efficientnet_b0`` or ``efficientnet_lite0``
            (``None``: Stage I's, which its checkpoint records, also for a row without Stage I's model that names
            a ``stage1_checkpoint``, e.g. Table 4 ①; else B0).
    """

    #: What a checkpoint's weights fix: ``--ckpt_path`` with another value of these is refused.
    fixed_by_checkpoint = ("aggregator", "aggregator_kwargs", "descriptor_dim",
                           "structural_dim", "structural", "share_bottom", "visual_head", "bev_tap",
                           "structural_aggregator", "structural_aggregator_kwargs", "structural_head",
                           "refinement_strides", "structural_layout", "stage1_hparams", "visual_trunk",
                           "fusion_gate")

    def __init__(self, stage1_checkpoint: str | None = None, aggregator: str = "convap",
                 aggregator_kwargs: dict | None = None, descriptor_dim: int = 640, structural_dim: int = 128,
                 structural: bool = True, share_bottom: bool = True, visual_weights: str = "none",
                 visual_head: bool = True, train_visual_bottom: bool = False, bev_tap: str = "bottleneck",
                 normalize_fused: bool = True, structural_aggregator: str = "gem",
                 structural_aggregator_kwargs: dict | None = None, normalize_bev: bool = False,
                 structural_head: int = 0, w_s_init: float = 1.0, refinement_strides: Sequence[int] | None = None,
                 structural_layout: dict | None = None, fusion_weights: Sequence[float] | None = None,
                 structural_warmup_epochs: int = 0,
                 bev_augment: dict | None = None, margin: float = 0.5, alpha: float = 1.0, beta: float = 1.0,
                 gamma: float = 1.0, reducer: str = "mean", miner: str = "tuple", miner_kwargs: dict | None = None,
                 negative_mining: dict | None = None, lr: float = 1e-5, new_lr: float | None = None,
                 weight_decay: float = 1e-3, k: Sequence[int] = (1, 5, 10), feature_cache_dir: str | None = None,
                 feature_cache_dtype: str = "float16", netvlad_init_samples: int = 500,
                 stage1_hparams: dict | None = None, stage1_carve: dict | None = None,
                 pictures: int = 4, lr_schedule: dict | None = None, visual_trunk: str | None = None,
                 fusion_lr: float | None = None, fusion_gate: bool = False) -> None:
        super().__init__()
        LRSchedule.from_options(lr_schedule)  # a bad schedule is said now, not after the first epoch
        # The frozen parts stay in eval mode by design (batch-norm statistics never move).
        warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode at the start of training")
        if feature_cache_dtype not in ("float16", "float32"):
            raise Bev2prError(f"feature_cache_dtype must be float16 or float32, got {feature_cache_dtype!r}")
        stage1 = None
        if structural or share_bottom:  # read from stage1_checkpoint, or shaped from stage1_hparams (restoring)
            stage1, stage1_checkpoint, stage1_hparams, stage1_carve = stage1_for_stage2(
                stage1_checkpoint, stage1_hparams, stage1_carve)
        elif visual_trunk is None and stage1_checkpoint is not None:
            # A visual stream of its own and no Stage I model (Table 4 ①): Stage I's trunk all the same, recorded.
            visual_trunk = read_stage1_checkpoint(stage1_checkpoint).hparams.get("trunk", DEFAULT_TRUNK)
        self.negative_mining = mining_options(negative_mining)
        args = locals()
        self.save_hyperparameters({k: plain(args[k]) for k in init_args(type(self))})
        self.net = BEV2PRNet(stage1, aggregator, aggregator_kwargs, descriptor_dim, structural_dim, structural,
                             share_bottom, visual_weights, visual_head, train_visual_bottom, bev_tap, normalize_fused,
                             structural_aggregator, structural_aggregator_kwargs, normalize_bev, structural_head,
                             w_s_init, refinement_strides, structural_layout, visual_trunk, fusion_gate)
        if fusion_weights is not None:
            check_weights(fusion_weights)
            if not structural:
                raise Bev2prError("fusion_weights weigh the structural descriptor: they need structural: true")
            for w in (self.net.w_v, self.net.w_s):
                w.requires_grad_(False)  # chosen on the validation scenes, not learned
        self.val_fusion: FusionWeightSearch | None = None
        self.bev_augment = make_bev_augment(bev_augment, stage1.grid if structural else None)
        self.loss = MultiHeadTripletLoss(margin, (alpha, beta, gamma), reducer)
        self.miner = make_miner(miner, miner_kwargs or {})
        self.register_buffer("clusters_initialised", torch.zeros((), dtype=torch.bool))
        self.cache: ViewedFeatureCache | None = None
        self.triplet_filter: TripletFilter | None = None

    @classmethod
    def from_checkpoint(cls, ck: Stage2Checkpoint) -> BEV2PRModule:
        """The module of a Stage II checkpoint (:func:`bev2pr.vpr.read_stage2_checkpoint`) with its weights, in
        eval mode on the CPU: built from the stored hyper-parameters alone (no Stage I file, no ImageNet file),
        without a feature cache (``feature_cache_dir=None``) or pictures (``pictures=0``).

        Raises:
            CheckpointError: a module that cannot be rebuilt (no record of Stage I, an aggregator that is not
                installed, …) or weights that do not fit it.
        """
        return ck.module(cls, feature_cache_dir=None, pictures=0, visual_weights="none")

    # --- set-up from the DataModule --------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        dm = self._trainer.datamodule if self._trainer is not None else None
        if dm is not None and hasattr(dm, "retrieval_ground_truth") and not hasattr(dm, "index"):
            # An evaluation DataModule with a protocol of its own (KITTI): its ground truth, no training tuples.
            if stage == "fit":
                raise Bev2prError(f"{type(dm).__name__} has no training tuples (no VPR index): it evaluates "
                                  f"(`bev2pr vpr test`); fit on bev2pr.data.VPRDataModule")
            gt = dm.retrieval_ground_truth()
            self.val_recall = RecallAtK(gt, k=self.hparams.k)
            self.test_recall = RecallAtK(gt, k=self.hparams.k)
            return
        if dm is None or not hasattr(dm, "index"):
            raise Bev2prError("BEV2PRModule needs its DataModule (bev2pr.data.VPRDataModule) to know the index: "
                              "call Trainer.fit/validate/test(module, datamodule=dm)")
        if dm.index is None:
            dm.setup(stage)
        if stage in ("fit", "validate") and self.net.stage1 is not None and hasattr(dm, "carve"):
            check_stage1_carve(dm, self.hparams.stage1_carve, self.hparams.stage1_checkpoint)
        self.triplet_filter = TripletFilter(dm.index.positives, dm.index.scene_ids()).to(self.device)
        if hasattr(dm, "retrieval_ground_truth"):  # its protocol: validation queries may search train too
            gt = dm.retrieval_ground_truth()
        else:  # val and test rows lie in their own splits
            gt = RetrievalGroundTruth.from_index(dm.index, split=getattr(dm, "splits", None))
        self.val_recall = RecallAtK(gt, k=self.hparams.k)
        self.test_recall = RecallAtK(gt, k=self.hparams.k)
        if self.hparams.get("fusion_weights") is not None:
            self.val_fusion = FusionWeightSearch(gt, self.hparams.fusion_weights, k=self.hparams.k)

    def on_fit_start(self) -> None:
        self._prepare_cache()
        self._init_clusters()

    def on_train_epoch_start(self) -> None:
        mining = self.negative_mining
        if mining is None or self.current_epoch % mining["refresh_every"]:
            return
        train_set = self.trainer.datamodule.train_set
        train_set.set_negative_sampler(HardNegativeSampler(self.describe_rows(train_set.split_rows), mining["pool"]))

    @torch.no_grad()
    def describe_rows(self, rows: np.ndarray) -> np.ndarray:
        """``(N, D)`` float32 fused descriptors, by the current weights in eval mode, of index rows ``rows`` of the
        DataModule (row ``r`` of the result is index row ``r``; the others are zero)."""
        dm = self.trainer.datamodule
        was_training = self.training
        self.eval()
        out = np.zeros((len(self.test_recall.gt), self.net.descriptor_dim), np.float32)
        for batch in dm.image_loader(np.asarray(rows)):
            batch = self.transfer_batch_to_device(batch, self.device, 0)
            out[batch["id"].cpu().numpy()] = self(batch).fused.float().cpu().numpy()
        self.train(was_training)
        return out

    def on_validation_start(self) -> None:
        self._prepare_cache()

    def on_test_start(self) -> None:
        self._prepare_cache()

    def on_predict_start(self) -> None:
        self._prepare_cache()

    def _prepare_cache(self) -> None:
        if self.hparams.feature_cache_dir is None or self.cache is not None:
            return
        dm = self.trainer.datamodule
        parts = {**self.net.frozen_key(), "data": dm.content_key(), "dtype": self.hparams.feature_cache_dtype,
                 "version": CACHE_VERSION}
        folder = Path(self.hparams.feature_cache_dir) / f"frozen-{cache_key(parts)}"
        views = getattr(dm, "views", None)  # augmented views of the training rows (VPRDataModule(augment=…))
        view_rows = dm.rows("train") if views is not None else np.zeros(0, np.int64)
        view_parts = {**parts, "views": views.key(), "rows": view_rows.tolist()} if views is not None else {}
        view_folders = [view_folder(folder, v, view_parts) for v in range(1, views.views + 1)] if views else []
        if self.trainer.is_global_zero:
            # Two fits on one cache folder: the first builds, the second waits for it and reuses it.
            with exclusive_lock(folder.with_name(f".{folder.name}.lock")):
                self._build_cache(folder, view_folders, view_rows, dm, parts["bev"])
        self.trainer.strategy.barrier("bev2pr-feature-cache")
        self.cache = ViewedFeatureCache(FrozenFeatureCache(folder), [FrozenFeatureCache(f) for f in view_folders])

    def _build_cache(self, folder: Path, view_folders: list[Path], view_rows: np.ndarray, dm, bev: bool) -> None:
        """Fill the frozen-feature cache ``folder`` (every row of the DataModule) and those of the augmented views
        of the training rows, where missing."""
        n_rows = len(self.test_recall.gt)  # the DataModule's rows (its index, or its own ground truth)
        was_training = self.net.training
        self.net.eval()

        def compute(batch: dict) -> dict[str, Tensor]:
            batch = self.transfer_batch_to_device(batch, self.device, 0)
            return self.net.frozen(batch["image"], *(batch[k] for k in CAMERA_KEYS), bev=bev)

        def loader(view: int):  # every row of the images (predict may ask for any split), the training rows' views
            return dm.image_loader(np.arange(n_rows)) if view == 0 else dm.image_loader(view_rows, view=view)

        # Its own generator state: a fit that builds the cache must train what one that finds it does.
        with torch.random.fork_rng(devices=[]):
            build_viewed_cache(folder, compute, loader, n_rows, view_folders, dtype=self.hparams.feature_cache_dtype,
                               progress=self.trainer.progress_bar_callback is not None)
        self.net.train(was_training)

    @torch.no_grad()
    def _init_clusters(self) -> None:
        agg = self.net.aggregator
        if not hasattr(agg, "init_clusters") or bool(self.clusters_initialised):
            return
        dm = self.trainer.datamodule
        rows = dm.rows("train")
        rng = np.random.default_rng(0)
        rows = rng.choice(rows, size=min(len(rows), self.hparams.netvlad_init_samples), replace=False)
        maps = []
        for batch in dm.image_loader(np.sort(rows)):
            batch = self.transfer_batch_to_device(batch, self.device, 0)
            maps.append(self.net.visual_map(self._frozen(batch, single=True)["block11"]).float())
        agg.init_clusters(torch.cat(maps))
        self.clusters_initialised.fill_(True)

    # --- descriptors -----------------------------------------------------------------------------------
    def _frozen(self, batch: dict, single: bool) -> dict[str, Tensor]:
        ids = batch["id"] if single else batch["ids"]
        if self.cache is not None:
            names = ("block11", "bev") if self.net.structural else ("block11",)
            return {k: v.reshape(-1, *v.shape[ids.ndim:])
                    for k, v in self.cache.lookup(ids, self.device, names=names, views=batch.get("views")).items()}
        if "image" not in batch and "images" not in batch:
            raise Bev2prError("the batch holds no images (load_images=False) and the module has no feature_cache_dir")
        images = batch["image"] if single else batch["images"].flatten(0, 1)
        cams = [batch[k] if single else batch[k].flatten(0, 1) for k in CAMERA_KEYS] if self.net.structural else []
        return self.net.frozen(images, *cams)

    def forward(self, batch: dict) -> Descriptors:
        """Descriptors of a validation/test/predict batch (``image`` or cached ``id`` and the cameras)."""
        return self.net.from_frozen(self._frozen(batch, single=True))

    # --- steps -----------------------------------------------------------------------------------------
    def losses(self, batch: dict) -> dict[str, Tensor]:
        """The loss of a training batch and its parts: ``loss``, ``fused``, ``visual`` (, ``structural``),
        ``active`` (triplets with a positive hinge) and ``triplets`` (after the index's rules)."""
        ids = batch["ids"]
        B, T = ids.shape
        frozen = self._frozen(batch, single=False)
        if self.bev_augment is not None and self.training:
            # Motions drawn from (run seed, step), not the global generator: a resumed run moves the same maps.
            step = self.trainer.global_step if self._trainer is not None else 0
            generator = torch.Generator().manual_seed((torch.initial_seed() * 1_000_003 + step) % 2**63)
            frozen = {**frozen, "bev": self.bev_augment(frozen["bev"], generator=generator)}
        desc = self.net.from_frozen(frozen)
        P = self.trainer.datamodule.n_positives if self._trainer is not None else 1
        labels = tuple_labels(B, T, P, device=ids.device)
        if isinstance(self.miner, TupleMiner):
            self.miner.tuple_size, self.miner.n_positives = T, P
        triplets = self.triplet_filter(mine(self.miner, desc.fused.detach(), labels), ids.reshape(-1))
        # A single stream has one descriptor (fused is visual): one loss term, not the same one twice.
        heads = list(desc) if self.net.structural else [desc.fused, None, None]
        if self.net.structural and self.current_epoch < self.hparams.structural_warmup_epochs:
            heads = [None, None, desc.structural]  # the structural head alone learns first
        out = self.loss(heads, labels, triplets)
        out["triplets"] = torch.tensor(len(triplets[0]), device=ids.device)
        return out

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        out = self.losses(batch)
        B = len(batch["ids"])
        log = {"train/loss": out["loss"], "train/triplets": out["triplets"].float(),
               "train/active_triplets": out["active"].float()}
        log |= {f"train/loss_{head}": out[head] for head in self.loss.HEADS if head in out}
        if self.net.structural:
            log.update({"train/w_v": self.net.w_v.detach(),
                        "train/w_s": self.net.w_s.detach()})
        self.log_dict(log, batch_size=B)
        self.log("loss", out["loss"], prog_bar=True, logger=False, batch_size=B)
        return out["loss"]

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        desc = self(batch)
        if self.val_fusion is not None:  # the fused descriptor follows from the weight chosen at the epoch's end
            self.val_fusion.update(desc.visual.float(), desc.structural.float(), batch["id"])
        else:
            self.val_recall.update(desc.fused.float(), batch["id"])

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self.test_recall.update(self(batch).fused.float(), batch["id"])

    def _log_recall(self, metric: RecallAtK, prefix: str) -> dict[str, Tensor]:
        try:
            res = metric.compute()
        except ValueError as err:
            limit = getattr(self.trainer, f"limit_{prefix}_batches", 1.0)
            if self.trainer.fast_dev_run:  # Lightning's smoke test: one batch, no recall to be had
                rank_zero_warn(f"{prefix} recall skipped under fast_dev_run: {err}")
                metric.reset()
                return {}
            if isinstance(limit, float) and limit == 1.0:
                raise
            raise Bev2prError(f"{err}; {prefix} ran on part of its split (limit_{prefix}_batches={limit}): "
                              f"let it see the whole split") from None
        self.log_dict({f"{prefix}/{k}": v.float() for k, v in res.items() if not torch.isnan(v)})
        self.log(f"{prefix}/R@1", res["recall@1"].float(), prog_bar=True, logger=False)
        metric.reset()
        return res

    def on_validation_epoch_end(self) -> None:
        if self.trainer.sanity_checking:  # a few batches hold too few places for a recall; the steps ran
            self.val_recall.reset()
            if self.val_fusion is not None:
                self.val_fusion.reset()
            return
        metric = self.val_recall if self.val_fusion is None else self._choose_fusion_weight()
        if metric is None:
            return
        if self.hparams.get("pictures", 0) and self.trainer.is_global_zero and not self.trainer.fast_dev_run:
            self.log_retrievals(metric.rankings(5))
        self._log_recall(metric, "val")

    def _choose_fusion_weight(self) -> RecallAtK | None:
        """``fusion_weights``: set ``w_s`` to the validation's best weight; the chosen weight's validation
        descriptors in a recall metric of their own (every process holds all of them after the search's sync)."""
        try:
            found = self.val_fusion.compute()
        except ValueError as err:
            if self.trainer.fast_dev_run:  # Lightning's smoke test: one batch, no recall to be had
                rank_zero_warn(f"val fusion weight not chosen under fast_dev_run: {err}")
                self.val_fusion.reset()
                return None
            raise
        with torch.no_grad():
            self.net.w_v.fill_(1.0)
            self.net.w_s.fill_(found["weight"])
        self.val_fusion.reset()
        self.val_recall.reset()
        metric = RecallAtK(self.val_recall.gt, k=self.hparams.k, sync_on_compute=False).to(self.device)
        metric.update(found["descriptors"], found["ids"])
        self.log("val/fusion_weight", float(found["weight"]))
        return metric

    def retrieval_picture(self, rankings: Rankings, n: int) -> np.ndarray | None:
        """RGB picture of ``n`` queries (hard ones first, in id order) beside their top 5, framed green where a
        match is a positive; images come from the DataModule (``images.item(row)["image"]``)."""
        images = getattr(self.trainer.datamodule, "images", None) if self._trainer is not None else None
        return None if images is None else retrieval_picture(rankings, images, n)

    def log_retrievals(self, rankings: Rankings) -> None:
        """The :meth:`retrieval_picture` of ``rankings`` to the logger (when it takes images) and as PNG under
        ``<log dir>/pictures/``."""
        pic = self.retrieval_picture(rankings, self.hparams.pictures)
        if pic is None:
            return
        experiment = getattr(self.logger, "experiment", None) if self.logger is not None else None
        if hasattr(experiment, "add_image"):
            experiment.add_image("val/retrievals", pic, self.global_step, dataformats="HWC")
        run = run_folder(self.trainer)
        if run is not None:  # no run folder (no logger, fast_dev_run): no files
            write_image_atomic(run / "pictures" / f"epoch{self.current_epoch:03d}_retrievals.png",
                               pic[..., ::-1].copy())

    def on_test_epoch_end(self) -> None:
        groups = self.test_recall.groups
        res = self._log_recall(self.test_recall, "test")
        if groups and res and self.trainer.is_global_zero:  # per-group recall (KITTI sequences): the paper's Table 6
            table = group_table(res, groups, self.test_recall.k)
            print(f"\nrecall@k per group, test ({type(self.trainer.datamodule).__name__}):\n{table}\n", flush=True)
            run = run_folder(self.trainer)
            if run is not None:
                write_text_atomic(run / "test_recall.md", table + "\n")

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict:
        """``{"token": [str], "id": (B,), "descriptor": (B, descriptor_dim)}``."""
        return {"token": list(batch["token"]), "id": batch["id"], "descriptor": self(batch).fused.float()}

    def configure_optimizers(self):
        lr, new_lr, fusion_lr = self.hparams.lr, self.hparams.new_lr, self.hparams.get("fusion_lr")
        new = {id(p) for p in self.net.new_parameters(random_head=self.hparams.visual_weights == "none")}
        fusion = [getattr(self.net, w) for w in ("w_v", "w_s") if hasattr(self.net, w)]
        if self.net.fusion_gate is not None:
            fusion += list(self.net.fusion_gate.parameters())
        fusion = {id(p) for p in fusion} if fusion_lr else set()
        params = [p for p in self.parameters() if p.requires_grad]
        groups = [{"params": [p for p in params if id(p) not in new], "lr": lr},
                  {"params": [p for p in params if id(p) in new and id(p) not in fusion],
                   "lr": lr if new_lr is None else new_lr},
                  {"params": [p for p in params if id(p) in fusion], "lr": fusion_lr}]
        optimizer = torch.optim.Adam([g for g in groups if g["params"]], lr=lr, weight_decay=self.hparams.weight_decay)
        if self.hparams.get("lr_schedule") is None:  # (no Trainer needed: tests and users call this bare)
            return optimizer
        return {"optimizer": optimizer,
                "lr_scheduler": lr_scheduler_config(optimizer, self.hparams.lr_schedule, self.trainer)}
