"""``bev2pr bev|vpr {fit,validate,test,predict}``: the LightningCLI over bev2pr's modules and DataModules.

The CLI only wires YAML to classes: every option is a constructor argument of the LightningModule, the
DataModule or the Trainer (``bev2pr bev fit --help``, ``--print_config``). A run writes everything under
one run folder, ``<save_dir>/<name>/version_<n>/`` of its TensorBoard logger (default ``runs/<config file
name>/``, or ``runs/bev/`` / ``runs/vpr/`` without a config):
``config.yaml``, ``hparams.yaml``, the event log, ``checkpoints/`` (the best by ``val/miou`` and
``last.ckpt``), ``pictures/`` and, for ``predict``, ``predictions/``. ``fit --ckpt_path
<run>/checkpoints/last.ckpt`` resumes the run in its own folder.
"""
from __future__ import annotations

import io
import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter, ModelCheckpoint, ProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.plugins.io import TorchCheckpointIO

from bev2pr.app.arguments import one_line_errors
from bev2pr.runs.layout import CONFIG_FILE, predictions_dir, stage_config_file, write_machine_record
from bev2pr.runs.predictions import write_bev_map, write_descriptors, write_tokens
from bev2pr.utils.config import init_args, plain
from bev2pr.utils.io import write_bytes_atomic
from bev2pr.utils.lightning_progress import LineProgressBar
from bev2pr.utils.progress import on_terminal
from bev2pr.vpr.checkpoint import CheckpointError, read_checkpoint


class BEVPredictionWriter(BasePredictionWriter):
    """Writes each predicted BEV map as ``<run>/predictions/<token>.png`` and ``tokens.csv`` listing them
    (:mod:`bev2pr.runs.predictions`).

    Args:
        output_dir: where to write (default: the run folder's ``predictions/``).
    """

    def __init__(self, output_dir: str | None = None) -> None:
        super().__init__(write_interval="batch")
        self.output_dir = output_dir
        self._tokens: list[str] = []

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx,
                           dataloader_idx) -> None:
        folder = predictions_dir(self.output_dir, trainer.log_dir)
        for token, p in zip(prediction["token"], prediction["probabilities"].cpu().numpy()):
            write_bev_map(folder, token, p, pl_module.classes)
            self._tokens.append(token)

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        if self._tokens:
            write_tokens(predictions_dir(self.output_dir, trainer.log_dir), self._tokens)
        self._tokens = []


class DescriptorWriter(BasePredictionWriter):
    """Writes the predicted place descriptors as ``descriptors.npy`` (N, D) float32 and ``tokens.csv``
    (row ``i`` = descriptor ``i``; :mod:`bev2pr.runs.predictions`) into the run folder's ``predictions/``.

    Args:
        output_dir: where to write (default: the run folder's ``predictions/``).
    """

    def __init__(self, output_dir: str | None = None) -> None:
        super().__init__(write_interval="epoch")
        self.output_dir = output_dir

    def write_on_epoch_end(self, trainer, pl_module, predictions, batch_indices) -> None:
        batches = predictions[0] if predictions and isinstance(predictions[0], list) else predictions
        write_descriptors(predictions_dir(self.output_dir, trainer.log_dir),
                          np.concatenate([b["descriptor"].cpu().numpy() for b in batches]),
                          [t for b in batches for t in b["token"]])


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints written to a temporary sibling and renamed into place (:func:`bev2pr.utils.io.write_bytes_atomic`):
    a full disk or a kill mid-save leaves the previous file, never a partial one. (Lightning's own save goes
    through fsspec, whose transaction writes in the system's temporary folder and moves the file across, which
    copies when that is another disk.) Remote paths (``s3://…``) keep Lightning's way."""

    def save_checkpoint(self, checkpoint: dict, path, storage_options=None) -> None:
        if "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)
        write_bytes_atomic(Path(path), buffer.getvalue(), strict=True)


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
        parser.set_defaults({"checkpoint.monitor": self.monitor, "checkpoint.mode": "max",
                             "checkpoint.save_last": False, "checkpoint.auto_insert_metric_name": False,
                             "checkpoint.enable_version_counter": False,
                             "checkpoint.filename": f"epoch{{epoch:03d}}-{metric}{{{self.monitor}:.4f}}"})
        # last.ckpt after every validation, improved or not (ModelCheckpoint's save_last only follows a new
        # best); after the best-checkpoint callback, so that it holds that callback's state for a resume.
        parser.add_lightning_class_args(ModelCheckpoint, "last_checkpoint")
        parser.set_defaults({"last_checkpoint.monitor": None, "last_checkpoint.save_top_k": 1,
                             "last_checkpoint.filename": "last", "last_checkpoint.enable_version_counter": False})
        if hasattr(self.model_class, "predict_step"):
            parser.add_lightning_class_args(self.prediction_writer, "prediction_writer")

    linked = ("grid",)  # model arguments that come from the DataModule

    def parse_arguments(self, parser: LightningArgumentParser, args) -> None:
        self._argv = list(args) if args is not None else None
        super().parse_arguments(parser, args)

    def _given(self, group: str) -> set[str]:
        """The ``--<group>.<key>`` options written on the command line (``key`` of ``--model.key.sub=…`` too)."""
        keys = set()
        for a in self._argv or ():
            if a.startswith(f"--{group}."):
                keys.add(a[len(group) + 3:].split("=", 1)[0].split(".", 1)[0])
        return keys

    def _parse_ckpt_path(self) -> None:
        # LightningCLI reads the model's hyper-parameters from --ckpt_path over the config. Here an option
        # given on the command line wins (--model.k, --model.feature_cache_dir), except one that would change
        # the network the checkpoint's weights fit (the model's ``fixed_by_checkpoint``): that is refused. The
        # linked ones are no options and would not parse, so they are left out (the link sets them again).
        sub = self.config.get("subcommand")
        ckpt = self.config[sub].get("ckpt_path") if sub else None
        if ckpt and not Path(ckpt).is_file() and ckpt not in ("best", "last", "hpc") and "registry" not in ckpt:
            # Said here, before the model is built from the config instead (whose error would mislead).
            raise CheckpointError(f"--ckpt_path {ckpt} is not a file: give a checkpoint of `{self.parser.prog} "
                                  f"fit` (runs/<name>/version_<n>/checkpoints/*.ckpt)")
        if not ckpt or not Path(ckpt).is_file():
            return
        hparams = read_checkpoint(ckpt).get("hyper_parameters", {})
        given = self._given("model")
        fixed = getattr(self.model_class, "fixed_by_checkpoint", ())
        for key in sorted(given & set(fixed) & set(hparams)):
            value = self.config[sub]["model"].get(key)
            if plain(value) != plain(hparams[key]):
                raise CheckpointError(f"--model.{key}={plain(value)!r} differs from the checkpoint's {key}="
                                      f"{plain(hparams[key])!r} ({ckpt}): the weights fit that network; drop "
                                      f"--model.{key} or give a checkpoint trained with it")
        hparams = {k: v for k, v in hparams.items()
                   if k not in self.linked and not k.startswith("_") and k not in given}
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
            if (Path(args.save_dir) / args.name).resolve() != run.parent.resolve():
                args.save_dir, args.name = str(run.parent.parent), run.parent.name
            # else keep save_dir as written: the checkpoint callbacks compare their folder by its spelling
            args.version = run.name


    def instantiate_trainer(self, **kwargs):
        if not on_terminal():
            kwargs = self._line_progress(kwargs)
        trainer = super().instantiate_trainer(**kwargs)
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:  # a user's own plugin stays
            trainer.strategy.checkpoint_io = AtomicCheckpointIO()
        return trainer

    def _line_progress(self, kwargs: dict) -> dict:
        # Output to a file: a line per N steps and per epoch instead of a bar's redraws, unless the config names a
        # progress bar of its own or none (enable_progress_bar: false).
        config = self._get(self.config_init, "trainer", default={})
        callbacks = kwargs.get("callbacks", config.get("callbacks")) or []
        callbacks = list(callbacks) if isinstance(callbacks, (list, tuple)) else [callbacks]
        if config.get("enable_progress_bar") is False or any(isinstance(c, ProgressBar) for c in callbacks):
            return kwargs
        return {**kwargs, "callbacks": [*callbacks, LineProgressBar()]}

    def after_fit(self) -> None:
        """Say which checkpoint is the best, and what to do with it (:meth:`next_step`)."""
        best = getattr(self.trainer.checkpoint_callback, "best_model_path", "")
        if best and self.trainer.is_global_zero:
            print(f"\nbest checkpoint ({self.monitor}): {best}{self.next_step(Path(best))}", flush=True)

    def next_step(self, best: Path) -> str:
        """What to do with the best checkpoint, said after ``fit``."""
        return ""


class BEVCLI(BEV2PRCLI):
    """Stage I (``bev2pr bev``): checkpoints by ``val/miou``; ``predict`` writes PNGs (:class:`BEVPredictionWriter`)."""

    prediction_writer = BEVPredictionWriter

    def next_step(self, best: Path) -> str:
        run = best.parent.parent.parent  # <save_dir>/<name>/version_<n>/checkpoints/<file>
        return (f"\nStage II reads it as --model.stage1_checkpoint={best} (or the run folder {run}, which the "
                f"configs/vpr rows name as runs/bev_pretrain)")


class VPRCLI(BEV2PRCLI):
    """Stage II (``bev2pr vpr``): checkpoints by ``val/balanced/recall@1`` (the mean of the easy, semi-hard and
    hard R@1, so that the choice sees the hard queries); ``predict`` writes descriptors (:class:`DescriptorWriter`)."""

    monitor = "val/balanced/recall@1"
    prediction_writer = DescriptorWriter


def _names_data_class(argv: Sequence[str], configs: Sequence[str]) -> bool:
    """Whether a command picks its DataModule by class: ``--data.class_path`` on the command line, or a config
    whose ``data:`` (or the ``_*.yaml`` file it names, next to the config) holds a ``class_path``.

    Such a command (``configs/kitti/eval.yaml``: ``bev2pr.data.kitti.KITTIOdometryDataModule``) gets the
    LightningCLI's subclass mode for ``data``, any LightningDataModule by ``class_path`` / ``init_args``;
    every other keeps :class:`~bev2pr.data.VPRDataModule` as the fixed class, so that its plain ``data:``
    options, ``--help`` and ``--print_config`` stay as they are. A config that does not read is left to the
    LightningCLI to report.
    """
    import yaml

    if any(a.startswith("--data.class_path") for a in argv):
        return True
    for path in configs:
        try:
            data = (yaml.safe_load(Path(path).read_text()) or {}).get("data")
            if isinstance(data, str) and data.endswith((".yaml", ".yml")):
                data = yaml.safe_load((Path(path).parent / data).read_text())
        except (OSError, AttributeError, yaml.YAMLError):
            continue
        if isinstance(data, dict) and "class_path" in data:
            return True
    return False


def config_files(argv: Sequence[str]) -> list[str]:
    """The config files of a command line, in order: ``-c FILE``, ``-c=FILE``, ``--config FILE``, ``--config=FILE``
    (the LightningCLI's two spellings of one option)."""
    out = []
    for i, a in enumerate(argv):
        if a in ("-c", "--config") and i + 1 < len(argv):
            out.append(argv[i + 1])
        elif a.startswith(("-c=", "--config=")):
            out.append(a.split("=", 1)[1])
    return out


class RunConfigCallback(SaveConfigCallback):
    """Saves the CLI's config in the run folder as :func:`~bev2pr.runs.layout.stage_config_file` names it: a
    ``validate`` / ``test`` / ``predict`` in a folder that ``fit`` wrote goes to ``config_<stage>.yaml`` and leaves
    the fit's ``config.yaml`` (its seed, its checkpoint settings, its start time) as it is."""

    def setup(self, trainer, pl_module, stage: str) -> None:
        log_dir = trainer.log_dir
        name = str(getattr(stage, "value", stage))  # Lightning passes a TrainerFn ("fit", "validate", …)
        self.config_filename = stage_config_file(name, bool(log_dir) and (Path(log_dir) / CONFIG_FILE).is_file())
        super().setup(trainer, pl_module, stage)
        if name == "fit" and log_dir and trainer.is_global_zero:  # its seconds a step mean nothing without it
            write_machine_record(log_dir)


def run(stage: str, argv: Sequence[str]) -> None:
    """``bev2pr bev …`` (Stage I) or ``bev2pr vpr …`` (Stage II) through the LightningCLI.

    ``bev2pr vpr`` takes :class:`~bev2pr.data.VPRDataModule` options under ``data:``, or any DataModule named
    by ``data: {class_path: …, init_args: …}`` (:func:`_names_data_class`), e.g. KITTI for ``test``.
    """
    if stage == "bev":
        from bev2pr.bev.module import BEVPretrainModule as model
        from bev2pr.data.datamodules import BEVPretrainDataModule as data

        cli = BEVCLI
    else:
        from bev2pr.data.datamodules import VPRDataModule as data
        from bev2pr.vpr.module import BEV2PRModule as model

        cli = VPRCLI
    argv = list(argv)
    configs = config_files(argv)
    name = Path(configs[-1]).stem if configs else stage  # runs/<config name>/ unless the config names one
    mode = {}
    if stage == "vpr" and _names_data_class(argv, configs):
        import lightning as L

        data, mode = L.LightningDataModule, {"subclass_mode_data": True}
    logger = {"class_path": "lightning.pytorch.loggers.TensorBoardLogger", "init_args": {"save_dir": "runs",
                                                                                      "name": name}}
    sub = next((a for a in argv if not a.startswith("-")), "")
    with one_line_errors(f"{stage} {sub}".strip(), code=2), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter")  # we pass ours on purpose
        # torch's deprecation of what Lightning's own code calls, twice a run: nothing a user can act on.
        warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
        # auto_configure_optimizers=False: the modules build their own optimiser (the lr / new_lr groups) and
        # take --model.lr_schedule, so LightningCLI's --optimizer / --lr_scheduler would only be dead options.
        cli(model, data, args=argv, trainer_defaults={"logger": logger}, save_config_callback=RunConfigCallback,
            save_config_kwargs={"overwrite": True},
            parser_kwargs={"prog": f"bev2pr {stage}"}, auto_configure_optimizers=False, **mode)
