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
from collections.abc import Mapping, Sequence

import numpy as np

from bev2pr.app.images import (
    CAMERA_JSON,
    CameraLike,
    ImageInputError,
    ImageLike,
    VehicleCamera,
    as_camera,
    model_items,
)
from bev2pr.app.place.model import default_device, embed, load_model, model_record, transform_of
from bev2pr.vpr.checkpoint import read_stage2_checkpoint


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

    def __init__(self, checkpoint: str | os.PathLike, device: str | None = None, batch_size: int = 16,
                 reader: str = "bev2pr.load") -> None:
        ck = read_stage2_checkpoint(checkpoint, reader)
        self.checkpoint = ck.path
        self.sha256 = ck.sha256
        self.descriptor_dim = ck.descriptor_dim
        self.structural = ck.structural
        self.transform = transform_of(ck)
        self.module = load_model(ck, device or default_device()).eval()
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ImageInputError(f"batch_size must be a positive integer, got {batch_size!r}")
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
                size: each goes through the checkpoint's ``ResizeCrop``. Read one batch at a time.
            cameras: required only when :attr:`structural`: one camera for all images or one per image
                (:data:`CameraLike`; the ``camera.json`` form of ``bev2pr place build``, intrinsics in pixels of
                the image as given). Ignored by a visual-only model.
            batch_size: images per forward pass (default: the one given to :func:`load`).
            progress: show a bar.

        Raises:
            ImageInputError: an image that is not RGB uint8, a missing or mismatched camera, a wrong count of cameras.
        """
        single = isinstance(images, (str, os.PathLike)) or hasattr(images, "convert") or (
            isinstance(images, np.ndarray) and images.ndim in (2, 3))
        seq = [images] if single else images if isinstance(images, np.ndarray) else list(images)
        n = len(seq)
        cams = None
        if self.structural:
            if cameras is None:
                raise ImageInputError(f"{self.checkpoint} has the structural (BEV) stream, which needs each image's "
                                    f"camera: describe(images, cameras=...) with one camera for all or one per "
                                    f"image, {CAMERA_JSON}")
            one = isinstance(cameras, (VehicleCamera, Mapping, str, os.PathLike))
            cams = [as_camera(cameras)] * n if one else [as_camera(c, f"camera {i}") for i, c in enumerate(cameras)]
            if len(cams) != n:
                raise ImageInputError(f"{len(cams)} cameras for {n} images: give one camera for all, or one per image")
        bs = self.batch_size if batch_size is None else batch_size
        if isinstance(bs, bool) or not isinstance(bs, int) or bs < 1:
            raise ImageInputError(f"batch_size must be a positive integer, got {bs!r}")
        return embed(self.module, model_items(seq, cams, self.transform), bs, progress, total=n)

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
    """
    return ImageDescriber(checkpoint, device, batch_size)
