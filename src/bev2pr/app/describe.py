"""Descriptors of your own images in three lines::

    import bev2pr
    model = bev2pr.load("runs/vpr_convap_bev/version_0/checkpoints/last.ckpt")
    d = model.describe(images, cameras="camera.json")   # (N, D) float32, nearest by L2 = the same place

:func:`load` reads a Stage II checkpoint of ``bev2pr vpr fit`` (``weights_only``; no Stage I file, no ImageNet
file needed) and gives an :class:`ImageDescriber`. It applies the checkpoint's own image transform
(:class:`~bev2pr.data.ResizeCrop`), batches, and runs on the GPU when there is one. Images are RGB of any size:
``(H, W, 3)`` uint8 numpy arrays, PIL images or image files. A model with the structural (BEV) stream needs each
image's camera in the ``camera.json`` form (:class:`~bev2pr.app.images.VehicleCamera`); a visual-only model
needs none.
"""
from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence, Sized
from itertools import islice

import numpy as np
import torch
from tqdm.auto import tqdm

from bev2pr.app.images import (
    CAMERA_JSON,
    IMAGE_FORMS,
    CameraLike,
    ImageBytes,
    ImageInputError,
    ImageLike,
    VehicleCamera,
    a_type,
    as_camera,
    model_items,
)
from bev2pr.data.transforms import ResizeCrop
from bev2pr.errors import Bev2prError
from bev2pr.geometry import CAMERA_KEYS
from bev2pr.utils.config import as_config, plain
from bev2pr.vpr.checkpoint import CheckpointError, Stage2Checkpoint, read_stage2_checkpoint
from bev2pr.vpr.module import BEV2PRModule


class DeviceError(Bev2prError):
    """A torch device that does not name one this machine has (``--device``, ``load(device=...)``)."""


def resolve_device(device: str | torch.device | None, what: str = "device") -> torch.device:
    """The torch device ``device`` names, checked against this machine (default: ``cuda`` when a GPU is there,
    else ``cpu``); messages name it ``what`` (``--device`` for a command).

    Raises:
        DeviceError: a name torch does not know (``gpu``), a CUDA device without CUDA, or an index past the last GPU.
    """
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise DeviceError(f"{what} {device!r} is not a torch device; give cpu, cuda, cuda:N or mps") from None
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise DeviceError(f"{what} {device!r}: this machine has no CUDA GPU; give cpu (or leave it out)")
        if dev.index is not None and dev.index >= n:
            raise DeviceError(f"{what} {device!r}: this machine has {n} CUDA GPU(s), cuda:0 … cuda:{n - 1}")
    elif dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise DeviceError(f"{what} {device!r}: MPS is not available here; give cpu")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise DeviceError(f"{what} {device!r}: bev2pr runs on cpu, cuda, cuda:N or mps")
    return dev


def default_device() -> str:
    """``cuda`` when a GPU is there, else ``cpu``."""
    return str(resolve_device(None))


def transform_of(ck: Stage2Checkpoint) -> ResizeCrop:
    """The image transform the model was trained with (the DataModule's; default ``ResizeCrop()``)."""
    raw = ck.transform_params()
    return as_config(ResizeCrop, raw, "transform") if raw is not None else ResizeCrop()


def model_record(ck: Stage2Checkpoint) -> dict:
    """What a place database's manifest and a results file record of the model: ``sha256`` (of the weights),
    ``checkpoint`` (absolute), ``aggregator``, ``structural``, ``descriptor_dim``, ``transform``."""
    return {"sha256": ck.sha256, "checkpoint": str(ck.path.absolute()), "aggregator": ck.hparams.get("aggregator"),
            "structural": ck.structural, "descriptor_dim": ck.descriptor_dim, "transform": plain(transform_of(ck))}


def load_model(ck: Stage2Checkpoint, device: str | torch.device | None = None) -> BEV2PRModule:
    """The :class:`~bev2pr.vpr.BEV2PRModule` of a checkpoint, its weights loaded, in eval mode on ``device``
    (:func:`resolve_device`; :meth:`bev2pr.vpr.BEV2PRModule.from_checkpoint`: built from the hyper-parameters
    alone, no Stage I file, no ImageNet file, no feature cache).

    Raises:
        DeviceError: a device this machine lacks (checked before the model is built).
        CheckpointError: a module that cannot be rebuilt, or weights that do not fit it.
    """
    dev = resolve_device(device)
    return BEV2PRModule.from_checkpoint(ck).to(dev).eval()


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


def embed_loader(model: BEV2PRModule, loader, progress: bool,
                 desc: str = "bev2pr place: describing images") -> np.ndarray:
    """``(N, D)`` float32 fused descriptors of the batches of a DataModule's image ``loader``."""
    device = next(model.parameters()).device
    out = []
    with torch.no_grad():
        for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress):
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            out.append(model(batch).fused.float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.hparams.descriptor_dim), np.float32)


class ImageDescriber:
    """A Stage II model that describes images (:func:`bev2pr.load` makes one).

    Attributes:
        checkpoint: the checkpoint file. sha256: the sha256 of its weights (what a place database records).
        descriptor_dim: ``D``, the fused descriptor's size. structural: whether the model has the BEV stream (then
            :meth:`describe` needs cameras). transform: the checkpoint's image transform. device: where it runs.
        module: the :class:`~bev2pr.vpr.BEV2PRModule` (eval mode), for anything more.
        record: what a results file records of the model: ``sha256`` (weights), ``checkpoint``, ``aggregator``,
            ``structural``, ``descriptor_dim``, ``transform``, ``file_sha256`` (the file's).

    Args:
        checkpoint, device, batch_size: as :func:`load`. reader: who asks, named when the file is no Stage II
            checkpoint.
    """

    def __init__(self, checkpoint: str | os.PathLike | Stage2Checkpoint, device: str | None = None,
                 batch_size: int = 16, reader: str = "bev2pr.load") -> None:
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ImageInputError(f"batch_size must be a positive integer, got {batch_size!r}")
        dev = resolve_device(device)  # before the file is read: a wrong device is the cheaper mistake to report
        if not isinstance(checkpoint, (str, os.PathLike, Stage2Checkpoint)):
            raise CheckpointError(f"checkpoint is {a_type(checkpoint)}; give the path of a Stage II checkpoint file "
                                  f"of bev2pr vpr fit (a str or a Path)")
        ck = checkpoint if isinstance(checkpoint, Stage2Checkpoint) else read_stage2_checkpoint(checkpoint, reader)
        self.checkpoint = ck.path
        self.sha256 = ck.sha256
        self.descriptor_dim = ck.descriptor_dim
        self.structural = ck.structural
        self.transform = transform_of(ck)
        self.module = load_model(ck, dev)
        self.batch_size = batch_size
        self.record = {**model_record(ck), "file_sha256": ck.file_sha256}

    @property
    def device(self) -> str:
        """The torch device the model is on (``"cpu"``, ``"cuda:0"`` …)."""
        return str(next(self.module.parameters()).device)

    def to(self, device: str) -> ImageDescriber:
        """Move the model to ``device`` (``"cuda"``, ``"cpu"`` …); returns ``self``."""
        self.module.to(device)
        return self

    def describe(self, images: ImageLike | Sequence[ImageLike] | np.ndarray,
                 cameras: CameraLike | Sequence[CameraLike] | None = None, batch_size: int | None = None,
                 progress: bool = False) -> np.ndarray:
        """``(N, D)`` float32 descriptors of ``images``, in their order (the fused descriptor of ``bev2pr vpr
        predict``; nearest by L2 = the same place).

        Args:
            images: one image or a sequence of images (:data:`ImageLike`), or an ``(N, H, W, 3)`` uint8 array; any
                size: each goes through the checkpoint's ``ResizeCrop`` (scaled to cover its input, the rest cropped).
                Read one batch at a time. A file is read as ``cv2.imread`` reads it (16 bits scaled by 1/256); the
                bytes of one (``bytes``, ``bytearray``, ``memoryview``: ``open(path, "rb").read()``, an HTTP
                response's body) are decoded as that file would be. A PIL
                image may be of any mode PIL converts to RGB, or 16-bit grey (``I;16``), scaled by 1/256 as cv2
                reads the same file; modes ``I`` and ``F`` are refused (no one range to scale from).
            cameras: required only when :attr:`structural`: one camera for all images or one per image
                (:data:`CameraLike`; the ``camera.json`` form of ``bev2pr place build``, intrinsics in pixels of
                the image as given, ``fx, fy > 0``). Ignored by a visual-only model.
            batch_size: images per forward pass (default: the one given to :func:`load`).
            progress: show a bar.

        Raises:
            ImageInputError: an image that is not RGB uint8, an image file (or its bytes) that is missing,
                unreadable or a JPEG cut short, a PIL image of mode ``I`` or ``F``, an aspect ratio 64 times the
                checkpoint input's or more, a missing, malformed or mismatched camera (focal lengths not positive,
                a last row not ``[0, 0, 1]``), a wrong count of cameras, something that is no image nor sequence.

        Warns:
            UserWarning: an image with a side under 32 pixels, or an aspect ratio 8 times the input's or more (the
                crop keeps 1/8 of it or less): its descriptor says little (:func:`bev2pr.app.images.check_size`).
        """
        single = isinstance(images, (str, os.PathLike, ImageBytes)) or hasattr(images, "convert") or (
            isinstance(images, np.ndarray) and images.ndim in (2, 3))
        if not single and not isinstance(images, Iterable):
            raise ImageInputError(f"images is {a_type(images)}; give one image ({IMAGE_FORMS}) or a sequence of them")
        seq = [images] if single else images if isinstance(images, np.ndarray) else list(images)
        n = len(seq)
        cams = None
        if self.structural:
            if cameras is None:
                raise ImageInputError(f"{self.checkpoint} has the structural (BEV) stream, which needs each image's "
                                    f"camera: describe(images, cameras=...) with one camera for all or one per "
                                    f"image, {CAMERA_JSON}")
            one = isinstance(cameras, (VehicleCamera, Mapping, str, os.PathLike, ImageBytes)) or not isinstance(
                cameras, Iterable)  # bytes and non-sequences too: as_camera names what they are
            cams = [as_camera(cameras)] * n if one else [as_camera(c, f"camera {i}") for i, c in enumerate(cameras)]
            if len(cams) != n:
                raise ImageInputError(f"{len(cams)} cameras for {n} images: give one camera for all, or one per image")
        bs = self.batch_size if batch_size is None else batch_size
        if isinstance(bs, bool) or not isinstance(bs, int) or bs < 1:
            raise ImageInputError(f"batch_size must be a positive integer, got {bs!r}")
        return self.embed(model_items(seq, cams, self.transform), n, bs, progress)

    def embed(self, items: Iterable[dict], total: int | None = None, batch_size: int | None = None,
              progress: bool = False, desc: str = "bev2pr: describing images") -> np.ndarray:
        """``(N, D)`` float32 descriptors of model inputs (:func:`bev2pr.app.images.model_items`: images after
        :attr:`transform`, with their cameras), read ``batch_size`` at a time (:func:`embed`)."""
        return embed(self.module, items, self.batch_size if batch_size is None else batch_size, progress, desc, total)

    def __repr__(self) -> str:
        return (f"ImageDescriber({str(self.checkpoint)!r}, aggregator={self.record['aggregator']!r}, "
                f"D={self.descriptor_dim}, structural={self.structural}, input={self.transform.size}, "
                f"device={self.device!r})")


def load(checkpoint: str | os.PathLike, device: str | None = None, batch_size: int = 16) -> ImageDescriber:
    """The :class:`ImageDescriber` of a Stage II checkpoint of ``bev2pr vpr fit`` (module doc).

    Args:
        checkpoint: the ``.ckpt`` file (e.g. ``runs/<name>/version_0/checkpoints/last.ckpt``).
        device: torch device (default: ``cuda`` when there is one, else ``cpu``).
        batch_size: images per forward pass.

    Raises:
        CheckpointError: a missing or unreadable file, a Stage I or foreign checkpoint.
        DeviceError: a device this machine lacks (``"gpu"``, ``"cuda:9"``).
    """
    return ImageDescriber(checkpoint, device, batch_size)
