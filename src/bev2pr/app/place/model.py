"""The model of a place database: its Stage II checkpoint, the module rebuilt from it, and embedding images
(see :mod:`bev2pr.app.place`)."""
from __future__ import annotations

import os
from collections.abc import Iterable, Sized
from itertools import islice

import numpy as np
import torch
from tqdm.auto import tqdm

from bev2pr.data.transforms import ResizeCrop
from bev2pr.geometry import CAMERA_KEYS
from bev2pr.utils.config import as_config, plain
from bev2pr.vpr.checkpoint import Stage2Checkpoint, read_stage2_checkpoint
from bev2pr.vpr.module import BEV2PRModule


def transform_of(ck: Stage2Checkpoint) -> ResizeCrop:
    """The image transform the model was trained with (the DataModule's; default ``ResizeCrop()``)."""
    raw = ck.transform_params()
    return as_config(ResizeCrop, raw, "transform") if raw is not None else ResizeCrop()


def model_record(ck: Stage2Checkpoint) -> dict:
    """The database manifest's ``model``: ``sha256`` (of the weights), ``checkpoint`` (absolute), ``aggregator``,
    ``structural``, ``descriptor_dim``, ``transform``."""
    return {"sha256": ck.sha256, "checkpoint": str(ck.path.absolute()), "aggregator": ck.hparams.get("aggregator"),
            "structural": ck.structural, "descriptor_dim": ck.descriptor_dim, "transform": plain(transform_of(ck))}


def read_stage2(path: str | os.PathLike) -> Stage2Checkpoint:
    """Read a Stage II checkpoint of ``bev2pr vpr fit`` (:func:`bev2pr.vpr.read_stage2_checkpoint`,
    ``weights_only``).

    Raises:
        CheckpointError: a missing or unreadable file, a Stage I or foreign checkpoint.
    """
    return read_stage2_checkpoint(path, "a place database")


def load_model(ck: Stage2Checkpoint, device: str = "cpu") -> BEV2PRModule:
    """The :class:`~bev2pr.vpr.BEV2PRModule` of a checkpoint, its weights loaded, in eval mode on ``device``
    (:meth:`bev2pr.vpr.BEV2PRModule.from_checkpoint`: built from the hyper-parameters alone, no Stage I file, no
    ImageNet file, no feature cache).

    Raises:
        CheckpointError: a module that cannot be rebuilt, or weights that do not fit it.
    """
    return BEV2PRModule.from_checkpoint(ck).to(device)


def default_device() -> str:
    """``cuda`` when a GPU is there, else ``cpu``."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def embed(model: BEV2PRModule, items: Iterable[dict], batch_size: int = 16, progress: bool = False,
          desc: str = "bev2pr: describing images", total: int | None = None) -> np.ndarray:
    """``(N, D)`` float32 fused descriptors of items holding ``image`` ``(3, H, W)`` uint8 and the cameras.

    ``items`` may be a generator: it is read ``batch_size`` at a time, so a folder of any size needs the memory of
    one batch. ``total``: the number of items, for the bar (default ``len(items)`` where it has one)."""
    device = next(model.parameters()).device
    total = total if total is not None else len(items) if isinstance(items, Sized) else None
    bar = tqdm(total=total, desc=desc, unit="image", disable=not progress)
    out = []
    it = iter(items)
    with torch.no_grad(), bar:
        while chunk := list(islice(it, batch_size)):
            batch = {k: torch.stack([c[k] for c in chunk]).to(device) for k in ("image", *CAMERA_KEYS)
                     if k in chunk[0]}
            cams = [batch[k] for k in CAMERA_KEYS] if model.net.structural else []
            out.append(model.net(batch["image"], *cams).fused.float().cpu().numpy())
            bar.update(len(chunk))
    return np.concatenate(out) if out else np.zeros((0, model.hparams.descriptor_dim), np.float32)


def embed_loader(model: BEV2PRModule, loader, progress: bool) -> np.ndarray:
    """``(N, D)`` float32 fused descriptors of the batches of a DataModule's image ``loader``."""

    device = next(model.parameters()).device
    out = []
    with torch.no_grad():
        for batch in tqdm(loader, desc="bev2pr place: describing images", unit="batch", disable=not progress):
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            out.append(model(batch).fused.float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.hparams.descriptor_dim), np.float32)
