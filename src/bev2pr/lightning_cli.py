"""``bev2pr bev {fit,validate,test,predict}``: the LightningCLI over bev2pr's modules and DataModules.

The CLI only wires YAML to classes: every option is a constructor argument of the LightningModule, the
DataModule or the Trainer (``bev2pr bev fit --help``, ``--print_config``). A run writes everything under
one run folder, ``<save_dir>/<name>/version_<n>/`` of its TensorBoard logger (default ``runs/bev/``):
``config.yaml``, ``hparams.yaml``, the event log, ``checkpoints/`` (the best by ``val/miou`` and
``last.ckpt``), ``pictures/`` and, for ``predict``, ``predictions/``. ``fit --ckpt_path
<run>/checkpoints/last.ckpt`` resumes the run in its own folder.
"""
from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter, ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from bev2pr.geometry import CLASSES
from bev2pr.utils.config import init_args
from bev2pr.utils.io import write_image_atomic, write_text_atomic


class BEVPredictionWriter(BasePredictionWriter):
    """Writes each predicted BEV map as ``<run>/predictions/<token>.png``: one 8-bit probability per
    class in the colour channels (R, G, B = lane_divider, ped_crossing, lane_boundary; absent classes 0),
    row 0 = far, column 0 = left; and ``tokens.csv`` listing them.

    Args:
        output_dir: where to write (default: the run folder's ``predictions/``).
    """

    def __init__(self, output_dir: str | None = None) -> None:
        super().__init__(write_interval="batch")
        self.output_dir = output_dir
        self._tokens: list[str] = []

    def _folder(self, trainer) -> Path:
        return Path(self.output_dir) if self.output_dir else Path(trainer.log_dir or ".") / "predictions"

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx,
                           dataloader_idx) -> None:
        folder = self._folder(trainer)
        channels = [CLASSES.index(c) for c in pl_module.classes]
        probs = prediction["probabilities"].cpu().numpy()
        for token, p in zip(prediction["token"], probs):
            rgb = np.zeros((3, *p.shape[-2:]), np.uint8)
            rgb[channels] = np.round(p * 255).astype(np.uint8)
            write_image_atomic(folder / f"{token}.png", rgb.transpose(1, 2, 0)[..., ::-1].copy(), strict=True)
            self._tokens.append(token)

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        if self._tokens:
            write_text_atomic(self._folder(trainer) / "tokens.csv", "token\n" + "\n".join(self._tokens) + "\n")
        self._tokens = []


class BEV2PRCLI(LightningCLI):
    """LightningCLI with bev2pr's defaults: the model's BEV grid comes from the DataModule, checkpoints
    keep the best by :attr:`monitor` and the last, and a resumed fit continues in its checkpoint's folder."""

    prediction_writer: type = BasePredictionWriter

    monitor = "val/miou"

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        if "grid" in init_args(self.model_class) and hasattr(self.datamodule_class, "bev_grid"):
            parser.link_arguments("data.bev_grid", "model.grid", apply_on="instantiate")
        # Always-on callbacks, configurable as --checkpoint.* (a config's trainer.callbacks adds to them).
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        metric = self.monitor.replace("/", "_")
        parser.set_defaults({"checkpoint.monitor": self.monitor, "checkpoint.mode": "max", "checkpoint.save_last": True,
                             "checkpoint.auto_insert_metric_name": False, "checkpoint.enable_version_counter": False,
                             "checkpoint.filename": f"epoch{{epoch:03d}}-{metric}{{{self.monitor}:.4f}}"})
        if hasattr(self.model_class, "predict_step"):
            parser.add_lightning_class_args(self.prediction_writer, "prediction_writer")

    linked = ("grid",)  # model arguments that come from the DataModule

    def _parse_ckpt_path(self) -> None:
        # LightningCLI reads the model's hyper-parameters from --ckpt_path into the config; the linked ones
        # are no options and would not parse, so they are left out (the link sets them again).
        sub = self.config.get("subcommand")
        ckpt = self.config[sub].get("ckpt_path") if sub else None
        if not ckpt or not Path(ckpt).is_file():
            return
        hparams = torch.load(ckpt, weights_only=True, map_location="cpu").get("hyper_parameters", {})
        hparams = {k: v for k, v in hparams.items() if k not in self.linked and not k.startswith("_")}
        if hparams:
            self.config = self.parser.parse_object({sub: {"model": hparams}}, self.config)

    def before_instantiate_classes(self) -> None:
        # The Trainer types these Union[float, int], so the CLI reads "--trainer.limit_val_batches=5" as
        # 5.0, which Lightning refuses as a fraction > 1: read a whole number > 1 as a number of batches.
        trainer = self.config[self.subcommand]["trainer"]
        for key in ("limit_train_batches", "limit_val_batches", "limit_test_batches", "limit_predict_batches",
                    "val_check_interval", "overfit_batches"):
            v = trainer.get(key)
            if isinstance(v, float) and v > 1 and v.is_integer():
                trainer[key] = int(v)
        if self.subcommand != "fit":
            return
        cfg = self.config["fit"]
        ckpt = cfg.get("ckpt_path")
        logger = cfg["trainer"].get("logger")
        if not ckpt or not ckpt.endswith(".ckpt") or not hasattr(logger, "init_args"):
            return
        run = Path(ckpt).parent.parent  # <save_dir>/<name>/<version>/checkpoints/<file>.ckpt
        if Path(ckpt).parent.name == "checkpoints" and re.fullmatch(r"version_\d+", run.name):
            args = logger.init_args
            args.save_dir, args.name, args.version = str(run.parent.parent), run.parent.name, run.name


class BEVCLI(BEV2PRCLI):
    monitor = "val/miou"
    prediction_writer = BEVPredictionWriter


def run_bev(argv: Sequence[str]) -> None:
    """``bev2pr bev …``: Stage I through the LightningCLI."""
    from bev2pr.bev.module import BEVPretrainModule
    from bev2pr.data.datamodules import BEVPretrainDataModule

    logger = {"class_path": "lightning.pytorch.loggers.TensorBoardLogger", "init_args": {"save_dir": "runs",
                                                                                      "name": "bev"}}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter")  # we pass ours on purpose
        BEVCLI(BEVPretrainModule, BEVPretrainDataModule, args=list(argv), trainer_defaults={"logger": logger},
               save_config_kwargs={"overwrite": True}, parser_kwargs={"prog": "bev2pr bev"})
