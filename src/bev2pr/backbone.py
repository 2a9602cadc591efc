"""The EfficientNet-B0 trunk of both stages, split where DESIGN.md says (timm ``efficientnet_b0``).

``efficientnet_b0`` has 16 MBConv blocks in 7 stages of 1, 2, 2, 3, 3, 4, 1. Counting blocks from 1:

==============  ===============================  =======================================
part            timm modules                     output at a 256 × 704 input
==============  ===============================  =======================================
``bottom``      ``conv_stem, bn1, blocks[0:5]``  block 11: ``(B, 112, 16, 44)``, stride 16
``top``         ``blocks[5:]``                   block 16: ``(B, 320, 8, 22)``, stride 32
``head``        ``conv_head, bn2``               ``(B, 1280, 8, 22)``
==============  ===============================  =======================================

Stage II shares ``bottom`` between its two streams and copies ``top`` (and optionally ``head``) into
the visual stream. Weights: ``"none"`` (random init), a local file of timm ``efficientnet_b0``
ImageNet weights (``.pth``, ``.bin`` or ``.safetensors``), or ``"imagenet"`` (timm's own download and
cache; one line naming ``--model.weights=/path/to/file`` when they cannot be had). Images come in as ``uint8`` (or float
in ``[0, 255]``) and are normalised with the mean and std of the model's own pretrained config.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import Tensor, nn

from bev2pr.errors import Bev2prError

MODEL_NAME = "efficientnet_b0"
SPLIT_STAGE = 5  # blocks[0:5] = blocks 1–11 | blocks[5:] = blocks 12–16
BOTTOM_CHANNELS, TOP_CHANNELS, HEAD_CHANNELS = 112, 320, 1280
BOTTOM_STRIDE, TOP_STRIDE = 16, 32
HUB_REPO = f"timm/{MODEL_NAME}.ra_in1k"  # the weights timm's efficientnet_b0 loads


class WeightsError(Bev2prError):
    """Backbone weights that cannot be had: the message says what was asked and what would work."""


#: Seconds huggingface_hub may wait for the hub before it gives up, where the user has not set their own.
HUB_TIMEOUTS = {"HF_HUB_ETAG_TIMEOUT": "10", "HF_HUB_DOWNLOAD_TIMEOUT": "20"}


def _imagenet_model(timm) -> nn.Module:
    """timm's own pretrained ``efficientnet_b0``: its hub handling (the huggingface_hub cache, ``HF_ENDPOINT``,
    proxies, ``HF_HUB_OFFLINE`` with a warm cache), with bounded waits; one :class:`WeightsError` otherwise."""
    for key, value in HUB_TIMEOUTS.items():
        os.environ.setdefault(key, value)
    try:
        return timm.create_model(MODEL_NAME, pretrained=True)
    except Exception as err:  # noqa: BLE001 - offline, DNS, HTTP, proxy and cache errors all mean "not had"
        why = next((line.strip() for line in str(err).splitlines() if line.strip()), type(err).__name__)
        raise WeightsError(f"weights='imagenet': timm could not get {HUB_REPO} ({type(err).__name__}: {why[:200]}); "
                           f"download it once where there is a network (it stays in the huggingface_hub cache, "
                           f"which HF_HUB_OFFLINE=1 then reads), or give the file: --model.weights=/path/to/"
                           f"{MODEL_NAME}.safetensors (or weights='none')") from None


def create_timm_model(weights: str = "none") -> nn.Module:
    """timm ``efficientnet_b0`` with ``weights`` = ``"none"``, ``"imagenet"`` or a path to a weights file.

    Raises:
        WeightsError: an unknown name, a missing or unreadable file, or ``"imagenet"`` neither in the
            huggingface_hub cache nor downloadable.
    """
    import timm

    if not isinstance(weights, (str, os.PathLike)):
        raise WeightsError(f"weights must be 'none', 'imagenet' or a path to a file, got {weights!r}")
    text = str(weights)
    if text == "none":
        return timm.create_model(MODEL_NAME, pretrained=False)
    if text == "imagenet":
        return _imagenet_model(timm)
    path = Path(text).expanduser()
    if not path.is_file():
        raise WeightsError(f"weights {text!r} is neither 'none', 'imagenet' nor an existing file"
                           + (f" ({path} is a folder)" if path.is_dir() else ""))
    try:
        return timm.create_model(MODEL_NAME, pretrained=True, pretrained_cfg_overlay={"file": str(path)})
    except Exception as err:  # noqa: BLE001 - torch.load and load_state_dict raise many kinds
        raise WeightsError(f"could not load {MODEL_NAME} weights from {path}: {type(err).__name__}: "
                           f"{str(err).splitlines()[0][:300]}; it must be a timm {MODEL_NAME} state dict") from None


def normalize_images(images: Tensor, mean: Tensor, std: Tensor, weight: Tensor) -> Tensor:
    """``(B, 3, H, W)`` images in ``[0, 255]`` → ``(images − mean) / std`` in the dtype and memory format
    (channels-last after ``.to(memory_format=torch.channels_last)``) of the first convolution's ``weight``."""
    x = (images.to(weight.dtype) - mean.to(weight.dtype)) / std.to(weight.dtype)
    if weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous():
        x = x.contiguous(memory_format=torch.channels_last)
    return x


class EfficientNetTrunk(nn.Module):
    """timm ``efficientnet_b0`` without its classifier, in the three parts of the module doc.

    Args:
        weights: ``"none"``, ``"imagenet"`` or a path to a timm ``efficientnet_b0`` weights file.
        with_head: keep ``conv_head`` / ``bn2`` (1280 channels).

    ``normalize`` maps ``(B, 3, H, W)`` images in ``[0, 255]`` (uint8 or float) to the model's input.
    """

    def __init__(self, weights: str = "none", with_head: bool = True) -> None:
        super().__init__()
        model = create_timm_model(weights)
        cfg = model.pretrained_cfg
        self.register_buffer("mean", torch.tensor(cfg["mean"]).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("std", torch.tensor(cfg["std"]).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.bottom = nn.Sequential(model.conv_stem, model.bn1, *model.blocks[:SPLIT_STAGE])
        self.top = nn.Sequential(*model.blocks[SPLIT_STAGE:])
        self.head = nn.Sequential(model.conv_head, model.bn2) if with_head else None

    def normalize(self, images: Tensor) -> Tensor:
        """``(B, 3, H, W)`` in ``[0, 255]`` → the trunk's input (see :func:`normalize_images`)."""
        return normalize_images(images, self.mean, self.std, self.bottom[0].weight)

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """``(B, 3, H, W)`` images in ``[0, 255]`` → ``block11`` (B, 112, H/16, W/16), ``block16``
        (B, 320, H/32, W/32) and, with the head, ``head`` (B, 1280, H/32, W/32)."""
        f11 = self.bottom(self.normalize(images))
        f16 = self.top(f11)
        out = {"block11": f11, "block16": f16}
        if self.head is not None:
            out["head"] = self.head(f16)
        return out
