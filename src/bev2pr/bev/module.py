"""``BEVPretrainModule``: Stage I training (paper §III-F, after Lift-Splat-Shoot and HDMapNet).

Loss: binary cross-entropy per class and cell with ``pos_weight`` (2.13, HDMapNet's value for thin map
classes). Optimiser: Adam, lr 1e-3, weight decay 1e-7 (paper); gradient norm clipped at
``grad_clip_norm`` unless the Trainer sets its own. Validation and test: intersection over union of
each class over every cell of the split, thresholded at ``iou_threshold``, logged per class
(``val/iou/<class>``) and as the mean (``val/miou``); a few validation samples are drawn as pictures
(prediction beside ground truth top-down, and the prediction projected on the image), logged to the
active logger when it takes images (TensorBoard) and written as PNG under ``<log dir>/pictures/``.
``predict_step`` returns the sample tokens and the BEV probabilities.

The module receives tensors from its DataModule (:class:`bev2pr.data.BEVPretrainDataModule` batches:
``image``, ``intrinsics``, ``post_rot``, ``post_tran``, ``bev_from_camera``, ``gt`` with all three
classes, ``token``) and never a devkit object.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.classification import BinaryJaccardIndex, MultilabelJaccardIndex

from bev2pr.backbone import DEFAULT_TRUNK
from bev2pr.bev.lift import DepthBins
from bev2pr.bev.model import CameraToBEV
from bev2pr.bev.visualize import draw_bev, draw_bev_on_image
from bev2pr.errors import Bev2prError
from bev2pr.geometry import CAMERA_KEYS, CLASSES, BEVGrid
from bev2pr.utils.config import as_config, init_args, plain
from bev2pr.utils.io import write_image_atomic
from bev2pr.utils.schedule import LRSchedule, lr_scheduler_config
from bev2pr.utils.trainer import run_folder


def class_iou(num_classes: int, threshold: float = 0.5) -> Metric:
    """Each class's IoU of ``(B, C, H, W)`` probabilities against ``{0, 1}`` targets: torchmetrics' multilabel
    Jaccard index (``average="none"``, ``(C,)``), or its binary one for a model of one class (Table 5's single-class
    Stage I), which torchmetrics' multilabel metric refuses; its scalar is read as ``(1,)``."""
    if num_classes == 1:
        return BinaryJaccardIndex(threshold=threshold)
    return MultilabelJaccardIndex(num_classes, threshold=threshold, average="none")

class BEVPretrainModule(L.LightningModule):
    """Stage I: trains :class:`~bev2pr.bev.model.CameraToBEV` on BEV ground truth.

    Args:
        grid: the BEV grid of the ground truth (the CLI links it to the DataModule's ``bev_grid``).
        classes: the classes to learn, any subset of lane_divider, ped_crossing, lane_boundary (Table 5).
        weights: trunk weights: ``none``, ``imagenet`` or a path to a weights file of the trunk
            (:mod:`bev2pr.backbone`: timm's hub for B0, the ``lite0`` extra's file for Lite0).
        depth: the depth bins of the frustum, m.
        context_channels: feature channels lifted per frustum point.
        splat_factor: the splat grid is this many times coarser than ``grid``.
        encoder_channels: widths of the BEV encoder at 1, 1/2 and 1/4 of the splat grid.
        z_range: heights the splat keeps, m.
        ground_prior: start the depth distribution where a flat road would put it.
        frustum_upsample: lift a frustum this many times denser than the stride-16 features.
        head_prior: the probability each map cell starts at (``None``: 0.5, PyTorch's default bias).
        pos_weight: weight of the positive cells in the BCE loss.
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        grad_clip_norm: clip the gradient norm to this (``None``: no clipping), unless the Trainer clips.
        iou_threshold: probability above which a cell counts as the class, for IoU and pictures.
        pictures: validation samples drawn per validation run (0: none).
        channels_last: keep the convolutions' tensors channels-last (NHWC): about 25% faster training on
            CPUs together with coarser depth bins; the results are the same up to float rounding.
        lr_schedule: learning-rate schedule, e.g. ``{name: cosine, warmup_epochs: 1}``
            (:class:`~bev2pr.utils.schedule.LRSchedule`; ``None``: constant ``lr``).
        trunk: the image trunk, ``efficientnet_b0`` (the paper's, default) or ``efficientnet_lite0``
            (:data:`bev2pr.backbone.TRUNKS`).
        trunk_lr: Adam learning rate of the trunk (``None``: ``lr``, as the paper), e.g. lower for ImageNet
            weights that should move less than the randomly initialised BEV parts.
    """

    #: What a checkpoint's weights fix: ``--ckpt_path`` with another value of these is refused.
    fixed_by_checkpoint = ("classes", "depth", "context_channels", "splat_factor", "encoder_channels", "z_range",
                           "frustum_upsample", "trunk")

    def __init__(self, grid: BEVGrid = BEVGrid(), classes: Sequence[str] = CLASSES, weights: str = "none",
                 depth: DepthBins = DepthBins(), context_channels: int = 64, splat_factor: int = 2,
                 encoder_channels: Sequence[int] = (32, 64, 128), z_range: tuple[float, float] = (-10.0, 10.0),
                 ground_prior: bool = True, frustum_upsample: int = 2, head_prior: float | None = 0.02,
                 pos_weight: float = 2.13, lr: float = 1e-3,
                 weight_decay: float = 1e-7, grad_clip_norm: float | None = 5.0, iou_threshold: float = 0.5,
                 pictures: int = 4, channels_last: bool = False, lr_schedule: dict | None = None,
                 trunk: str = DEFAULT_TRUNK, trunk_lr: float | None = None) -> None:
        super().__init__()
        grid, depth = as_config(BEVGrid, grid, "grid"), as_config(DepthBins, depth, "depth")
        LRSchedule.from_options(lr_schedule)  # a bad schedule is said now, not after the first epoch
        args = locals()
        self.save_hyperparameters({k: plain(args[k]) for k in init_args(type(self))})
        self.model = CameraToBEV(grid, classes, weights, depth, context_channels, splat_factor,
                                 tuple(encoder_channels), tuple(z_range), ground_prior, frustum_upsample, head_prior,
                                 trunk=trunk)
        if channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.classes = self.model.classes
        self.register_buffer("channels", torch.tensor([CLASSES.index(c) for c in self.classes]), persistent=False)
        self.register_buffer("pos_weight", torch.full((len(self.classes), 1, 1), float(pos_weight)),
                             persistent=False)
        self.val_iou = class_iou(len(self.classes), iou_threshold)
        self.test_iou = class_iou(len(self.classes), iou_threshold)

    # --- the model -------------------------------------------------------------------------------------
    def forward(self, batch: dict) -> Tensor:
        """BEV logits ``(B, len(classes), H, W)`` of a batch."""
        return self.model(batch["image"], *(batch[k] for k in CAMERA_KEYS))

    def targets(self, batch: dict) -> Tensor:
        """The ground truth of the module's classes, float ``(B, len(classes), H, W)``."""
        gt = batch["gt"].index_select(1, self.channels).float()
        if gt.shape[-2:] != self.model.grid.shape:
            raise Bev2prError(f"ground truth is {tuple(gt.shape[-2:])} cells but the model's grid is "
                              f"{self.model.grid.shape}: build the module with the DataModule's bev_grid")
        return gt

    def loss(self, logits: Tensor, gt: Tensor) -> Tensor:
        """Mean BCE with ``pos_weight`` of logits and ground truth ``(B, len(classes), H, W)``, in float32."""
        return F.binary_cross_entropy_with_logits(logits.float(), gt, pos_weight=self.pos_weight)

    # --- steps -----------------------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        grid = getattr(dm, "bev_grid", None)
        if grid is not None and grid != self.model.grid:
            raise Bev2prError(f"the DataModule's bev_grid {grid} differs from the model's grid {self.model.grid}; "
                              f"build BEVPretrainModule(grid=datamodule.bev_grid, ...)")

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        loss = self.loss(self(batch), self.targets(batch))
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["image"]))
        return loss

    def _eval_step(self, batch: dict, metric: Metric, prefix: str) -> Tensor:
        logits = self(batch)
        gt = self.targets(batch)
        loss = self.loss(logits, gt)
        self.log(f"{prefix}/loss", loss, prog_bar=True, sync_dist=True, batch_size=len(batch["image"]))
        metric.update(logits.float().sigmoid(), gt.int())
        return logits

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        logits = self._eval_step(batch, self.val_iou, "val")
        if batch_idx == 0 and self.hparams.pictures > 0 and not self.trainer.sanity_checking:
            self.log_pictures(batch, logits.float().sigmoid()[: self.hparams.pictures])

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, self.test_iou, "test")

    def _log_iou(self, metric: Metric, prefix: str) -> None:
        iou = metric.compute().reshape(-1)  # (C,): a single class's metric gives a scalar
        for name, v in zip(self.classes, iou):
            self.log(f"{prefix}/iou/{name}", v)
        self.log(f"{prefix}/miou", iou.mean(), prog_bar=True)
        metric.reset()

    def on_validation_epoch_end(self) -> None:
        self._log_iou(self.val_iou, "val")

    def on_test_epoch_end(self) -> None:
        self._log_iou(self.test_iou, "test")

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict:
        """``{"token": [str], "probabilities": (B, len(classes), H, W) float}``, in the BEV frame."""
        return {"token": list(batch["token"]), "probabilities": self(batch).float().sigmoid()}

    def configure_optimizers(self):
        trunk_lr = self.hparams.get("trunk_lr")
        params = self.parameters()
        if trunk_lr is not None:  # the trunk (ImageNet weights, say) at its own rate, the rest at lr
            trunk = list(self.model.trunk.parameters())
            ids = {id(p) for p in trunk}
            params = [{"params": trunk, "lr": trunk_lr}, {"params": [p for p in self.parameters() if id(p) not in ids]}]
        optimizer = torch.optim.Adam(params, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        if self.hparams.get("lr_schedule") is None:  # (no Trainer needed: tests and users call this bare)
            return optimizer
        return {"optimizer": optimizer,
                "lr_scheduler": lr_scheduler_config(optimizer, self.hparams.lr_schedule, self.trainer)}

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None) -> None:
        if gradient_clip_val is None and self.hparams.grad_clip_norm is not None:
            gradient_clip_val, gradient_clip_algorithm = self.hparams.grad_clip_norm, "norm"
        self.clip_gradients(optimizer, gradient_clip_val, gradient_clip_algorithm)

    # --- pictures --------------------------------------------------------------------------------------
    def pictures(self, batch: dict, probs: Tensor) -> list[np.ndarray]:
        """One RGB picture per sample: the prediction on the image, then ground truth | prediction top-down."""
        out = []
        gt = self.targets(batch)
        for k in range(len(probs)):
            image = batch["image"][k].permute(1, 2, 0).cpu().numpy().astype(np.uint8)
            p = probs[k].cpu().numpy()
            cam_from_bev = torch.linalg.inv(batch["bev_from_camera"][k].double()).cpu().numpy()
            overlay = draw_bev_on_image(image, p, batch["intrinsics"][k].double().cpu().numpy(), cam_from_bev,
                                        self.model.grid, batch["post_rot"][k].double().cpu().numpy(),
                                        batch["post_tran"][k].double().cpu().numpy(), self.classes,
                                        threshold=self.hparams.iou_threshold)
            top = draw_bev(gt[k].cpu().numpy(), p, threshold=self.hparams.iou_threshold, classes=self.classes)
            h = int(round(overlay.shape[0] * top.shape[1] / overlay.shape[1]))
            out.append(np.vstack([cv2.resize(overlay, (top.shape[1], h), interpolation=cv2.INTER_AREA), top]))
        return out

    def log_pictures(self, batch: dict, probs: Tensor) -> None:
        """On rank zero only: the :meth:`pictures` of ``probs`` ``(n, len(classes), H, W)`` to the logger (when it takes
        images) and as PNG files under ``<log dir>/pictures/``."""
        if self.trainer is None or not self.trainer.is_global_zero:
            return
        pics = self.pictures(batch, probs)
        experiment = getattr(self.logger, "experiment", None) if self.logger is not None else None
        run = run_folder(self.trainer)
        for k, pic in enumerate(pics):
            if hasattr(experiment, "add_image"):
                experiment.add_image(f"val/picture_{k}", pic, self.global_step, dataformats="HWC")
            if run is not None:  # no run folder (no logger, fast_dev_run): no files
                write_image_atomic(run / "pictures" / f"epoch{self.current_epoch:03d}_sample{k}.png",
                                   pic[..., ::-1].copy())
