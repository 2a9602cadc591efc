"""The one reader of bev2pr checkpoints: Stage I (``bev2pr bev fit``) and Stage II (``bev2pr vpr fit``).

:func:`read_stage1_checkpoint` and :func:`read_stage2_checkpoint` read a file (``torch.load(...,
weights_only=True)``, on the CPU) into a :class:`Stage1Checkpoint` / :class:`Stage2Checkpoint`, refusing with one
:class:`CheckpointError` a missing file, a folder, an unreadable file, a file that is not a Lightning checkpoint,
a checkpoint of the other stage and anything else. The networks are rebuilt from the stored hyper-parameters by
their own classes (:meth:`bev2pr.bev.CameraToBEV.from_hparams`, :class:`~bev2pr.vpr.BEV2PRNet`), never through a
training LightningModule: :meth:`Stage1Checkpoint.network` is the trained ``CameraToBEV``,
:meth:`Stage2Checkpoint.network` the ``BEV2PRNet`` (what ``bev2pr export`` exports), and
:meth:`Stage2Checkpoint.module`, by :meth:`bev2pr.vpr.BEV2PRModule.from_checkpoint`, the whole module (what
``bev2pr place`` and ``bev2pr query`` run). A Stage II checkpoint holds Stage I's shape (``stage1_hparams``)
and every weight, so neither the Stage I file nor an ImageNet file is needed.

Stage II's Stage I: :func:`stage1_for_stage2` gives ``BEV2PRModule`` its Stage I model (from the checkpoint, or
shaped from the hyper-parameters a Stage II checkpoint stores), and :func:`check_stage1_carve` refuses a Stage I
that trained on the DataModule's validation scenes.

Models know no ``bev2pr.data``: the DataModule's image transform comes back as the plain values the checkpoint
stores (:meth:`Stage2Checkpoint.transform_params`); the caller makes its ``ResizeCrop``.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

from bev2pr.bev.model import CameraToBEV
from bev2pr.errors import Bev2prError, first_line
from bev2pr.runs.layout import RunFolderError, best_checkpoint
from bev2pr.utils.config import init_args
from bev2pr.utils.io import file_sha256
from bev2pr.vpr.cache import state_dict_sha256
from bev2pr.vpr.net import BEV2PRNet


class CheckpointError(Bev2prError):
    """A checkpoint that is not what was asked for; the message says what it is and what would do."""


#: What would do, in the messages about a file that is not a usable checkpoint.
STAGE1_FIX = "give a checkpoint of `bev2pr bev fit` (runs/<name>/version_<n>/checkpoints/*.ckpt)"
STAGE2_FIX = "give a Stage II checkpoint of `bev2pr vpr fit` (runs/<name>/version_<n>/checkpoints/*.ckpt)"

_M = TypeVar("_M", bound=nn.Module)


@dataclass
class Stage2Checkpoint:
    """A Stage II checkpoint as :func:`read_stage2_checkpoint` read it.

    Attributes:
        path: the file.
        hparams: ``BEV2PRModule``'s hyper-parameters (its ``__init__`` arguments, ``stage1_hparams`` included).
        data_hparams: its DataModule's hyper-parameters (empty when the checkpoint holds none).
        state_dict: the module's weights (``net.*`` and the module's own buffers), CPU tensors.
    """

    path: Path
    hparams: dict
    data_hparams: dict
    state_dict: dict = field(repr=False)

    @cached_property
    def sha256(self) -> str:
        """:func:`state_dict_sha256` of the weights: the model's identity, the same in any file that holds them."""
        return state_dict_sha256(self.state_dict)

    @cached_property
    def file_sha256(self) -> str:
        """sha256 of the checkpoint file's bytes (another file of the same weights has another one)."""
        return file_sha256(self.path)

    @property
    def descriptor_dim(self) -> int:
        """Length of the fused descriptor."""
        return int(self.hparams.get("descriptor_dim", 640))

    @property
    def structural(self) -> bool:
        """Whether the model has the structural (BEV) stream, which needs each image's camera."""
        return bool(self.hparams.get("structural", True))

    def transform_params(self) -> dict | None:
        """The DataModule's image transform as the checkpoint stores it, the fields of a
        :class:`bev2pr.data.ResizeCrop` (``{"size": [W, H], "crop_bottom": c}``); ``None`` when not recorded.

        Raises:
            CheckpointError: a recorded transform that is not such a mapping.
        """
        raw = self.data_hparams.get("transform")
        if raw is not None and not isinstance(raw, dict):
            raise CheckpointError(f"{self.path} records the DataModule's transform as {raw!r}, not a mapping of "
                                  f"ResizeCrop's fields (size, crop_bottom); give a checkpoint of `bev2pr vpr fit`")
        return None if raw is None else dict(raw)

    @property
    def input_size(self) -> tuple[int, int] | None:
        """``(width, height)`` of the training input (the transform's ``size``); ``None`` when not recorded as two
        positive integers."""
        raw = self.data_hparams.get("transform")
        size = raw.get("size") if isinstance(raw, dict) else None
        ok = isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)
        return (int(size[0]), int(size[1])) if ok else None

    @property
    def crop_bottom(self) -> int:
        """The transform's ``crop_bottom``, rows dropped at the bottom of the resized image; ``0`` when not
        recorded."""
        raw = self.data_hparams.get("transform")
        crop = raw.get("crop_bottom", 0) if isinstance(raw, dict) else 0
        return int(crop) if isinstance(crop, int) else 0

    def network(self) -> BEV2PRNet:
        """The :class:`BEV2PRNet` with the checkpoint's weights, in eval mode on the CPU.

        Raises:
            CheckpointError: a network that cannot be rebuilt (no record of Stage I, an aggregator that is not
                installed, …) or weights that do not fit it.
        """
        self.check_rebuildable()
        kwargs = {k: self.hparams[k] for k in init_args(BEV2PRNet) if k in self.hparams and k != "stage1"}
        kwargs["visual_weights"] = "none"  # the state dict holds the weights: no ImageNet file needed
        with rebuilding(self.path):
            net = BEV2PRNet(self._stage1(), **kwargs)
        load_weights(net, {k.removeprefix("net."): v for k, v in self.state_dict.items() if k.startswith("net.")},
                     self.path)
        return net.eval()

    def module(self, cls: type[_M], **overrides: Any) -> _M:
        """``cls`` (``BEV2PRModule``: :meth:`bev2pr.vpr.BEV2PRModule.from_checkpoint`) built from the stored
        hyper-parameters it takes, with ``overrides``, and the checkpoint's weights, in eval mode on the CPU:
        Stage I's trunk weights come from the state dict too (``stage1_hparams`` with ``weights="none"``).

        Raises:
            CheckpointError: a module that cannot be rebuilt (no record of Stage I, an aggregator that is not
                installed, …) or weights that do not fit it.
        """
        self.check_rebuildable()
        hp = {k: v for k, v in self.hparams.items() if k in init_args(cls)}
        hp |= overrides
        if hp.get("stage1_hparams") is not None:  # Stage I's trunk weights come from our state dict too
            hp["stage1_hparams"] = {**hp["stage1_hparams"], "weights": "none"}
        with rebuilding(self.path):
            module = cls(**hp)
        load_weights(module, self.state_dict, self.path)
        return module.eval()

    # --- rebuilding -------------------------------------------------------------------------------------------
    def _needs_stage1(self) -> bool:
        return bool(self.hparams.get("structural", True) or self.hparams.get("share_bottom", True))

    def check_rebuildable(self) -> None:
        """Raise :class:`CheckpointError` unless the checkpoint records what rebuilding its network needs."""
        if self._needs_stage1() and self.hparams.get("stage1_hparams") is None \
                and not self.hparams.get("stage1_checkpoint"):
            raise CheckpointError(f"{self.path} records neither Stage I's hyper-parameters nor its checkpoint; it "
                                  f"cannot be rebuilt: give a checkpoint of `bev2pr vpr fit` of this bev2pr")

    def _stage1(self) -> CameraToBEV | None:
        """Stage I's model, shaped from ``stage1_hparams`` (its weights come from ours); from the recorded Stage I
        file only for a checkpoint without them."""
        if not self._needs_stage1():
            return None
        if self.hparams.get("stage1_hparams") is not None:
            return CameraToBEV.from_hparams(self.hparams["stage1_hparams"], weights="none")
        return read_stage1_checkpoint(self.hparams["stage1_checkpoint"]).network()



@contextmanager
def rebuilding(path: Path) -> Iterator[None]:
    """Rebuilding the network of the checkpoint ``path``: a bev2pr error (e.g. a plugin aggregator that is not
    installed) is raised with the checkpoint named; hyper-parameters its class does not take are a
    :class:`CheckpointError`."""
    try:
        yield
    except Bev2prError as err:
        raise err.within(f"cannot rebuild the network of {path}") from None
    except (TypeError, KeyError) as err:
        raise CheckpointError(f"cannot rebuild the network of {path}: {first_line(err)}") from None


def load_weights(model: nn.Module, state: dict, path: Path) -> None:
    """``model.load_state_dict(state)``; weights that do not fit are one :class:`CheckpointError` naming them."""
    try:
        model.load_state_dict(state)
    except RuntimeError as err:  # its first line names no key: the missing and unexpected ones follow
        what = " ".join(str(err).split())
        raise CheckpointError(f"the weights of {path} do not fit the network its hyper-parameters "
                              f"describe ({what[:300] + ' …' if len(what) > 300 else what})") from None


def load_failure(err: BaseException) -> str:
    """What ``torch.load(..., weights_only=True)``'s error says is wrong, in a few words, without torch's advice
    to load with ``weights_only=False`` (which runs any code an untrusted file holds): ``truncated, or not a
    .ckpt: <torch's reason>``, or for a file that holds Python objects, which of them ``weights_only`` refused."""
    text = " ".join(str(err).split())
    reason = text.split("WeightsUnpickler error:", 1)[1].strip() if "WeightsUnpickler error:" in text else text
    for end in (" Please use ", " Check the documentation", ". This is an internal", " If you are seeing"):
        reason = reason.split(end, 1)[0]
    reason = reason.strip().rstrip(".")
    if "weights_only" in reason or "arbitrary code" in reason:  # advice we must not pass on
        reason = ""
    if reason.startswith("Unsupported global"):
        return (f"it holds a Python object that bev2pr does not unpickle: {reason}; bev2pr reads checkpoints with "
                f"weights_only, tensors and plain values only")
    if not reason:
        reason = type(err).__name__ if not isinstance(err, EOFError) else "it ends early"
    return f"truncated, or not a .ckpt: {reason[:200]}"


def _torch_load(p: Path, fix: str) -> dict:
    """The Lightning checkpoint dict of ``p`` (``weights_only``), or one :class:`CheckpointError`."""
    if not p.exists():
        raise CheckpointError(f"checkpoint {p} does not exist; {fix}")
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p} is a folder; {fix}, e.g. "
                              f"{p / 'checkpoints' / 'last.ckpt'}")
    if p.stat().st_size == 0:
        raise CheckpointError(f"{p} is not a readable torch checkpoint (it is empty: 0 bytes); {fix}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - unpickling, zip and weights_only errors all mean "not ours"
        raise CheckpointError(f"{p} is not a readable torch checkpoint ({load_failure(err)}); {fix}") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise CheckpointError(f"{p} is not a Lightning checkpoint (no state_dict); {fix}")
    return ckpt


def read_checkpoint(path: str | os.PathLike, fix: str = "give a checkpoint of `bev2pr bev|vpr fit` "
                    "(runs/<name>/version_<n>/checkpoints/*.ckpt)") -> dict:
    """The Lightning checkpoint dict of any bev2pr checkpoint (``weights_only``, on the CPU).

    Raises:
        CheckpointError: a missing, truncated or unreadable file, a folder, or no ``state_dict``; the message
            names the file and ends with ``fix``.
    """
    return _torch_load(Path(path), fix)


# --- Stage I --------------------------------------------------------------------------------------------------

@dataclass
class Stage1Checkpoint:
    """A Stage I checkpoint as :func:`read_stage1_checkpoint` read it.

    Attributes:
        path: the file.
        hparams: ``BEVPretrainModule``'s hyper-parameters (:meth:`CameraToBEV.from_hparams` takes them).
        carve: the validation carve it left out of its training, ``{val_fraction, val_scenes, tables_sha256}`` as
            its DataModule recorded it (``{val_fraction}`` alone from a checkpoint that saved only the
            DataModule's hyper-parameters; ``None`` when it records neither: trained by a bev2pr that validated
            Stage I on test, or without a :class:`bev2pr.data.BEVPretrainDataModule`).
        state_dict: the module's weights (``model.*``), CPU tensors.
    """

    path: Path
    hparams: dict
    carve: dict | None
    state_dict: dict = field(repr=False)

    def network(self) -> CameraToBEV:
        """The trained :class:`CameraToBEV` (trunk weights from the state dict, no ImageNet file read)."""
        with rebuilding(self.path):
            model = CameraToBEV.from_hparams(self.hparams, weights="none")
        load_weights(model, {k.removeprefix("model."): v for k, v in self.state_dict.items()
                             if k.startswith("model.")}, self.path)
        return model


def recorded_carve(ckpt: dict) -> dict | None:
    """The validation carve a Lightning checkpoint's DataModule recorded (see :class:`Stage1Checkpoint`)."""
    for value in ckpt.values():  # Lightning saves a DataModule's state_dict under its class name
        if isinstance(value, dict) and isinstance(value.get("carve"), dict):
            return dict(value["carve"])
    val_fraction = dict(ckpt.get("datamodule_hyper_parameters") or {}).get("val_fraction")
    return None if val_fraction is None else {"val_fraction": float(val_fraction)}


def read_stage1_checkpoint(path: str | os.PathLike) -> Stage1Checkpoint:
    """Read a Stage I checkpoint of ``bev2pr bev fit`` (``torch.load(..., weights_only=True)``, on the CPU):
    a file, or a run folder for its best checkpoint (:func:`bev2pr.runs.layout.best_checkpoint`; the
    returned :attr:`Stage1Checkpoint.path` is the file).

    Raises:
        CheckpointError: a missing file, a folder, an unreadable file, a file that is not a Lightning checkpoint,
            a Stage II checkpoint or one of something else; the message names the file and what would do.
    """
    try:
        p = best_checkpoint(path)
    except RunFolderError as err:
        raise CheckpointError(f"stage1_checkpoint: {err}") from None
    if not p.exists():
        raise CheckpointError(f"Stage I checkpoint {p} does not exist; train one with `bev2pr bev fit` (give its "
                              f"run folder runs/<name>/ or a file of runs/<name>/version_<n>/checkpoints/)")
    ckpt = _torch_load(p, STAGE1_FIX)
    keys = list(ckpt["state_dict"])
    if not any(k.startswith("model.trunk.") for k in keys):
        what = "a Stage II (bev2pr vpr) checkpoint" if any(k.startswith("net.") for k in keys) else "not Stage I"
        raise CheckpointError(f"{p} is {what}; stage1_checkpoint needs a checkpoint of `bev2pr bev fit`")
    return Stage1Checkpoint(p, dict(ckpt.get("hyper_parameters") or {}), recorded_carve(ckpt), ckpt["state_dict"])


def load_stage1(path: str | os.PathLike) -> tuple[CameraToBEV, dict]:
    """The trained :class:`CameraToBEV` of a Stage I checkpoint and its hyper-parameters."""
    ck = read_stage1_checkpoint(path)
    return ck.network(), ck.hparams


def stage1_for_stage2(stage1_checkpoint: str | None, stage1_hparams: dict | None,
                      stage1_carve: dict | None) -> tuple[CameraToBEV, str | None, dict, dict | None]:
    """Stage II's Stage I model and what ``BEV2PRModule`` records of it: ``(model, stage1_checkpoint,
    stage1_hparams, stage1_carve)``.

    Restoring a Stage II checkpoint (``stage1_hparams`` given), the model is only shaped from them
    (``weights="none"``: the Stage II state dict holds its weights) and the rest is returned as given. Otherwise
    it is read from ``stage1_checkpoint`` (:func:`read_stage1_checkpoint`), a run folder recorded as the file it
    meant today, and an unset ``stage1_carve`` becomes the checkpoint's (:attr:`Stage1Checkpoint.carve`).

    Raises:
        CheckpointError: no ``stage1_checkpoint`` to read, or one that is not a usable Stage I checkpoint.
    """
    if stage1_hparams is not None:
        stage1 = CameraToBEV.from_hparams(stage1_hparams, weights="none")
        return stage1, stage1_checkpoint, stage1_hparams, stage1_carve
    if stage1_checkpoint is None:
        raise CheckpointError("structural=True or share_bottom=True needs stage1_checkpoint (a checkpoint "
                              "of `bev2pr bev fit`); for a single-stream baseline set both to false")
    ck = read_stage1_checkpoint(stage1_checkpoint)
    stage1, stage1_hparams = ck.network(), ck.hparams
    if Path(stage1_checkpoint).is_dir():  # a run folder: record the file it meant today
        stage1_checkpoint = str(ck.path)
    return stage1, stage1_checkpoint, stage1_hparams, ck.carve if stage1_carve is None else stage1_carve


def check_stage1_carve(dm: Any, recorded: dict | None, stage1_checkpoint: str | None = None) -> None:
    """Stage I must have left out exactly the validation scenes of the DataModule ``dm``: else Stage II's
    validation would measure BEV maps of scenes Stage I trained on, and select checkpoints on them.

    Args:
        dm: the DataModule (its ``carve()``, ``{val_fraction, val_scenes, tables_sha256}``, and ``dataroot``;
            :class:`bev2pr.data.VPRDataModule`).
        recorded: the carve Stage I's checkpoint recorded (:attr:`Stage1Checkpoint.carve`, ``BEV2PRModule``'s
            ``stage1_carve``): only ``val_fraction`` is compared where it records no scenes.
        stage1_checkpoint: the Stage I checkpoint, as the messages name it (``None``: "the Stage I model").

    Raises:
        CheckpointError: no carve recorded, or another fraction, dataset or set of scenes than ``dm``'s; the
            message says which setting would make them one carve.
    """
    ours, theirs = dm.carve(), recorded
    name = stage1_checkpoint or "the Stage I model"
    ours_f = ours["val_fraction"]
    if theirs is None:
        raise CheckpointError(
            f"{name} records no validation carve (no data val_fraction): it comes from a bev2pr that validated "
            f"Stage I on the test split and trained it on the scenes Stage II validates on; retrain it (`bev2pr "
            f"bev fit`, data.val_fraction={ours_f:g}), or set model.stage1_carve={{val_fraction: {ours_f:g}}} "
            f"if it left those scenes out")
    theirs_f = float(theirs["val_fraction"])
    if "val_scenes" not in theirs:  # recorded by a bev2pr that saved the fraction alone
        if abs(theirs_f - ours_f) > 1e-12:
            raise CheckpointError(
                f"{name} left val_fraction={theirs_f:g} of the training scenes out, but this DataModule "
                f"validates on val_fraction={ours_f:g}: set data.val_fraction={theirs_f:g} (one carve for both "
                f"stages), or retrain Stage I with data.val_fraction={ours_f:g}")
        return
    sha_ours, sha_theirs = ours["tables_sha256"], theirs.get("tables_sha256")
    if sha_ours and sha_theirs and sha_ours != sha_theirs:
        raise CheckpointError(
            f"{name} was trained on another dataset (tables sha256 {sha_theirs[:12]}…, this DataModule's index "
            f"{sha_ours[:12]}…): train Stage I on {dm.dataroot} (`bev2pr bev fit`), or give Stage II the "
            f"dataroot and index Stage I used")
    scenes = sorted(theirs["val_scenes"])
    if scenes != ours["val_scenes"]:
        raise CheckpointError(
            f"{name} left the scenes {', '.join(scenes) or 'none'} out of its training "
            f"(val_fraction={theirs_f:g}), but this DataModule validates on "
            f"{', '.join(ours['val_scenes']) or 'none'} (val_fraction={ours_f:g}): set "
            f"data.val_fraction={theirs_f:g} and the index's seed Stage I used (one carve for both stages), "
            f"or retrain Stage I on this carve")


# --- Stage II -------------------------------------------------------------------------------------------------


def read_stage2_checkpoint(path: str | os.PathLike, reader: str | None = None) -> Stage2Checkpoint:
    """Read a Stage II checkpoint of ``bev2pr vpr fit`` (``torch.load(..., weights_only=True)``, on the CPU).

    Args:
        path: the checkpoint file.
        reader: who asks, named in the message about a checkpoint of the wrong kind (e.g. ``"export"``:
            "export takes a Stage II checkpoint of bev2pr vpr fit"); ``None``: "give a Stage II checkpoint …".

    Raises:
        CheckpointError: a missing file, a folder, an unreadable file, a file that is not a Lightning
            checkpoint, a Stage I checkpoint, a checkpoint of something else (no ``aggregator`` hyper-parameter
            or no ``net.*`` weights); the message names the file and what would do.
    """
    p = Path(path)
    want = f"{reader} takes a Stage II checkpoint of bev2pr vpr fit" if reader else STAGE2_FIX
    ckpt = _torch_load(p, STAGE2_FIX)
    state, hparams = ckpt["state_dict"], dict(ckpt.get("hyper_parameters") or {})
    if "aggregator" not in hparams or not any(k.startswith("net.") for k in state):
        if any(k.startswith("model.") for k in state):
            raise CheckpointError(f"{p} is a Stage I checkpoint (bev2pr bev fit); {want}")
        raise CheckpointError(f"{p} is not a bev2pr Stage II checkpoint (no aggregator hyper-parameter or no net.* "
                              f"weights); {want}")
    data = ckpt.get("datamodule_hyper_parameters")
    return Stage2Checkpoint(p, hparams, dict(data) if isinstance(data, dict) else {}, state)

