"""One reader of Stage II checkpoints (``bev2pr vpr fit``), and the network rebuilt from one.

:func:`read_stage2_checkpoint` reads the file (``torch.load(..., weights_only=True)``) into a
:class:`Stage2Checkpoint`, refusing with one :class:`~bev2pr.vpr.CheckpointError` a missing file, a folder, an
unreadable file, a file that is not a Lightning checkpoint, a Stage I checkpoint and anything else.
:meth:`Stage2Checkpoint.network` rebuilds the :class:`~bev2pr.vpr.BEV2PRNet` (what ``bev2pr export`` exports),
:meth:`Stage2Checkpoint.module` the whole :class:`~bev2pr.vpr.BEV2PRModule` (what ``bev2pr place`` and
``bev2pr query`` run): both from the stored hyper-parameters alone — Stage I's shape from ``stage1_hparams``, so
the Stage I file is not needed, and no ImageNet file, since the state dict brings every weight.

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

import torch
from torch import nn

from bev2pr.bev.model import CameraToBEV
from bev2pr.utils.config import init_args
from bev2pr.utils.io import file_sha256
from bev2pr.vpr.cache import state_dict_sha256
from bev2pr.vpr.module import BEV2PRModule, CheckpointError, load_stage1, stage1_from_hparams
from bev2pr.vpr.net import BEV2PRNet

#: What would do, in the messages about a file that is not a usable checkpoint.
STAGE2_FIX = "give a Stage II checkpoint of `bev2pr vpr fit` (runs/<name>/version_<n>/checkpoints/*.ckpt)"


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[0][:300]}" if text else type(err).__name__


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
        self._check_stage1_recorded()
        kwargs = {k: self.hparams[k] for k in init_args(BEV2PRNet) if k in self.hparams and k != "stage1"}
        kwargs["visual_weights"] = "none"  # the state dict holds the weights: no ImageNet file needed
        with self._rebuilding():
            net = BEV2PRNet(self._stage1(), **kwargs)
        self._load(net, {k.removeprefix("net."): v for k, v in self.state_dict.items() if k.startswith("net.")})
        return net.eval()

    def module(self) -> BEV2PRModule:
        """The :class:`BEV2PRModule` with the checkpoint's weights, in eval mode on the CPU, without a feature
        cache (``feature_cache_dir=None``) or pictures (``pictures=0``).

        Raises:
            CheckpointError: as :meth:`network`.
        """
        self._check_stage1_recorded()
        names = init_args(BEV2PRModule)
        hp = {k: v for k, v in self.hparams.items() if k in names}
        hp |= {"feature_cache_dir": None, "pictures": 0, "visual_weights": "none"}
        if hp.get("stage1_hparams") is not None:  # Stage I's trunk weights come from our state dict too
            hp["stage1_hparams"] = {**hp["stage1_hparams"], "weights": "none"}
        with self._rebuilding():
            module = BEV2PRModule(**hp)
        self._load(module, self.state_dict)
        return module.eval()

    # --- rebuilding -------------------------------------------------------------------------------------------
    def _needs_stage1(self) -> bool:
        return bool(self.hparams.get("structural", True) or self.hparams.get("share_bottom", True))

    def _check_stage1_recorded(self) -> None:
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
            return stage1_from_hparams({**self.hparams["stage1_hparams"], "weights": "none"})
        return load_stage1(self.hparams["stage1_checkpoint"])[0]

    @contextmanager
    def _rebuilding(self) -> Iterator[None]:
        try:
            yield
        except (CheckpointError, ValueError, TypeError, KeyError) as err:  # e.g. a plugin aggregator not installed
            raise CheckpointError(f"cannot rebuild the network of {self.path}: {_first_line(err)}") from None

    def _load(self, model: nn.Module, state: dict) -> None:
        try:
            model.load_state_dict(state)
        except RuntimeError as err:  # its first line names no key: the missing and unexpected ones follow
            what = " ".join(str(err).split())
            raise CheckpointError(f"the weights of {self.path} do not fit the network its hyper-parameters "
                                  f"describe ({what[:300] + ' …' if len(what) > 300 else what})") from None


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
    if not p.exists():
        raise CheckpointError(f"checkpoint {p} does not exist; {STAGE2_FIX}")
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p} is a folder; give a Stage II checkpoint file of `bev2pr vpr fit`, "
                              f"e.g. {p / 'checkpoints' / 'last.ckpt'}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - unpickling, zip and weights_only errors all mean "not ours"
        raise CheckpointError(f"{p} is not a readable torch checkpoint ({_first_line(err)}); {STAGE2_FIX}") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise CheckpointError(f"{p} is not a Lightning checkpoint (no state_dict); {STAGE2_FIX}")
    state, hparams = ckpt["state_dict"], dict(ckpt.get("hyper_parameters") or {})
    if "aggregator" not in hparams or not any(k.startswith("net.") for k in state):
        if any(k.startswith("model.") for k in state):
            raise CheckpointError(f"{p} is a Stage I checkpoint (bev2pr bev fit); {want}")
        raise CheckpointError(f"{p} is not a bev2pr Stage II checkpoint (no aggregator hyper-parameter or no net.* "
                              f"weights); {want}")
    data = ckpt.get("datamodule_hyper_parameters")
    return Stage2Checkpoint(p, hparams, dict(data) if isinstance(data, dict) else {}, state)

