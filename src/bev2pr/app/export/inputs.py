"""What is exported: the descriptor network as a module of positional tensors, and inputs to trace and check it
with (see :mod:`bev2pr.app.export`)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from bev2pr.app.export.constants import INPUT_NAMES
from bev2pr.geometry import CAMERA_KEYS, camera_tensors
from bev2pr.vpr.checkpoint import read_stage2_checkpoint
from bev2pr.vpr.net import BEV2PRNet


def load_descriptor_model(path: str | Path) -> BEV2PRNet:
    """The :class:`BEV2PRNet` of a Stage II checkpoint, in eval mode on the CPU
    (:meth:`bev2pr.vpr.Stage2Checkpoint.network`: rebuilt from the stored hyper-parameters, Stage I's included,
    with the checkpoint's weights; no Stage I or ImageNet file is read).

    Raises:
        CheckpointError: a missing file or folder, an unreadable file, a Stage I checkpoint, a checkpoint of
            something else, an aggregator that is not installed, weights that do not fit.
    """
    return read_stage2_checkpoint(path, reader="export").network()


class DescriptorExport(nn.Module):
    """``BEV2PRNet.embed`` as a module with positional tensor inputs, what TorchScript and ONNX export.

    ``forward(image, intrinsics, post_rot, post_tran, bev_from_camera)`` with the structural stream,
    ``forward(image)`` without: ``image`` ``(B, 3, H, W)`` uint8 RGB; the cameras as in the module doc
    (``(B, 3, 3)``, ``(B, 3, 3)``, ``(B, 3)``, ``(B, 4, 4)`` float32); returns the fused descriptor
    ``(B, descriptor_dim)`` float32.

    Args:
        net: the network (put in eval mode).
    """

    def __init__(self, net: BEV2PRNet) -> None:
        super().__init__()
        self.net = net.eval()
        self.structural = bool(net.structural)

    @property
    def input_names(self) -> tuple[str, ...]:
        """The inputs' names, in order: all five with the structural stream, else ``("image",)``."""
        return INPUT_NAMES if self.structural else INPUT_NAMES[:1]

    def forward(self, image: Tensor, intrinsics: Tensor | None = None, post_rot: Tensor | None = None,
                post_tran: Tensor | None = None, bev_from_camera: Tensor | None = None) -> Tensor:
        if not self.structural:
            return self.net.embed(image)
        return self.net.embed(image, intrinsics, post_rot, post_tran, bev_from_camera)


def _camera_rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera (OpenCV: x right, y down, z forward) → ground frame (x forward, y left, z up) of a front camera
    turned by ``yaw``, tilted down by ``pitch`` and rolled by ``roll`` about its optical axis (radians)."""
    cy, sy, cp, sp, cr, sr = (f(a) for a in (yaw, pitch, roll) for f in (math.cos, math.sin))
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])  # positive pitch looks down
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ground_from_cv = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return rz @ ry @ rx @ ground_from_cv


#: The cameras of the export's check, unlike the traced ones (:func:`example_inputs`' defaults): turned by up to
#: ± 10°, pitched by up to ± 5°, rolled by up to ± 3°, 1.1–1.9 m high, a focal length 0.65 × the image width.
CHECK_CAMERAS = {"yaw_deg": 10.0, "pitch_deg": 5.0, "roll_deg": 3.0, "height_m": (1.1, 1.9), "focal": 0.65}


def example_inputs(structural: bool, batch: int, input_size: tuple[int, int], seed: int = 0, *,
                   yaw_deg: float = 5.0, pitch_deg: float = 2.0, roll_deg: float = 0.0,
                   height_m: tuple[float, float] = (1.3, 1.7), focal: float = 0.8) -> tuple[Tensor, ...]:
    """Inputs to trace and check with: random uint8 images ``(batch, 3, H, W)`` and, with ``structural``,
    plausible cameras.

    Each camera is a front camera of a 16:9 image twice the input's width (by default a focal length 0.8 × its
    width, like nuScenes' CAM_FRONT), resized by ½ and cropped to the bottom ``H`` rows as ``ResizeCrop`` does,
    above a flat road; its tensors are those of :func:`bev2pr.geometry.camera_tensors`, the pipeline's own
    builder, so its frustum falls in the BEV grid and the splat gets points. Different in every row (each angle
    and the height drawn uniformly), deterministic for ``seed``; :data:`CHECK_CAMERAS` are the check's.

    Args:
        structural: also return ``intrinsics, post_rot, post_tran, bev_from_camera``.
        batch: the batch size.
        input_size: ``(width, height)`` of the network input.
        seed: the random seed.
        yaw_deg, pitch_deg, roll_deg: the largest turn, downward tilt (either way) and roll, degrees.
        height_m: the range of the camera's height above the road, m.
        focal: the focal length over the original image's width.
    """
    w, h = input_size
    gen = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (batch, 3, h, w), generator=gen, dtype=torch.uint8)
    if not structural:
        return (image,)
    rng = np.random.default_rng(seed)
    resized_h = max(h, int(round(w * 9 / 16)))
    ow, oh = 2 * w, 2 * resized_h  # the original image; ½ gives (w, resized_h), the crop keeps the bottom h rows
    crop_y = resized_h - h
    K = np.array([[focal * ow, 0.0, ow / 2], [0.0, focal * ow, oh / 2], [0.0, 0.0, 1.0]])
    post_rot = np.diag([0.5, 0.5, 1.0])
    post_tran = np.array([0.25 - 0.5, 0.25 - 0.5 - crop_y, 0.0])
    cams = []
    for _ in range(batch):
        yaw, pitch = rng.uniform(-1, 1) * math.radians(yaw_deg), rng.uniform(-1, 1) * math.radians(pitch_deg)
        # No draw without a roll: the default cameras keep the random stream, and the values, they always had.
        rotation = _camera_rotation(yaw, pitch, rng.uniform(-1, 1) * math.radians(roll_deg) if roll_deg else 0.0)
        translation = np.array([0.0, 0.0, rng.uniform(*height_m)])
        cams.append(camera_tensors(K, rotation, translation, post_rot, post_tran))
    return (image, *(torch.stack([c[k] for c in cams]) for k in CAMERA_KEYS))
