"""``bev2pr export``: the Stage II descriptor network as TorchScript and ONNX, checked against the eager model.

What is exported is :meth:`bev2pr.vpr.BEV2PRNet.embed` — uint8 image (and, with the structural stream, its
camera) → the fused place descriptor ``(B, D)`` — wrapped in :class:`DescriptorExport`:

* with the structural stream: ``(image, intrinsics, post_rot, post_tran, bev_from_camera) → descriptor``;
* without it: ``image → descriptor``.

Inputs, frames and units (the training pipeline's, :mod:`bev2pr.data.transforms` and :mod:`bev2pr.bev.lift`):

* ``image`` ``(B, 3, H, W)`` uint8 RGB in ``0..255``, the camera image after ``ResizeCrop(size=(W, H))``: scaled
  to cover ``W × H`` keeping its aspect ratio, then the bottom ``H`` rows kept (less ``crop_bottom``),
  centred horizontally. The network normalises it itself, ``(image − mean) / std`` with the ImageNet mean
  and std on ``0..255`` (:mod:`bev2pr.backbone`); give it no other normalisation.
* ``intrinsics`` ``(B, 3, 3)`` float32: the pinhole ``K`` of the *original* image (before the resize and crop),
  pixels.
* ``post_rot`` ``(B, 3, 3)``, ``post_tran`` ``(B, 3)`` float32: the resize and crop as a map of original pixel
  coordinates with depth, ``(u', v', d) = post_rot · (u, v, d) + post_tran``; for ``ResizeCrop`` (scale
  ``sx, sy``, crop offsets ``crop_x, crop_y``) ``post_rot = diag(sx, sy, 1)`` and ``post_tran = (sx/2 − ½ −
  crop_x, sy/2 − ½ − crop_y, 0)`` (cv2's pixel centres); ``ResizeCrop(size, crop_bottom).matrices(w, h)``
  computes both.
* ``bev_from_camera`` ``(B, 4, 4)`` float32: the rigid transform from the camera frame (OpenCV: x right,
  y down, z forward) to the BEV frame (x forward along the camera heading, y left, z up, origin at the
  camera's ground point), metres (:func:`bev2pr.geometry.bev_from_camera`).

The batch is dynamic in both formats (traced at :data:`TRACE_BATCH`, checked at another batch); ``H`` and
``W`` are fixed at the training input size, read from the checkpoint (the DataModule's ``transform.size``),
else given, else the paper's 704 × 256.

Export decisions:

* TorchScript by ``torch.jit.trace`` (the network has no data-dependent Python control flow; the splat's
  boolean mask traces as an op, so points in and out of the grid are found at run time).
* ONNX by the ``torch.export``-based exporter (``dynamo=True``, opset :data:`ONNX_OPSET`, needs onnxscript and
  torch ≥ 2.6). The TorchScript-based one (``dynamo=False``) is about 20 times faster here but deprecated since
  torch 2.9, and it is *wrong* for this model: it exports the splat's ``index_add`` as a ``ScatterElements``
  without reduction, so of several frustum points in one BEV cell only one survives (descriptors off by ~0.5).
  Neither exporter has ``linalg_inv`` / ``inverse``, which the lift uses on the 3 × 3 intrinsics and
  ``post_rot``: here those two ops are translated to a closed-form 3 × 3 inverse (adjugate over determinant,
  from cross products of the rows); every other op, the splat's boolean mask and ``index_add`` (a
  ``ScatterND`` with ``add``) included, exports as it is. It takes ~10–40 s on two CPU cores.
* The check: the exported model and the eager ``BEV2PRNet.embed`` (float32, CPU, eval mode) on one batch of
  ``batch`` images with plausible cameras (:func:`example_inputs`: a front camera 1.5 m above a flat road,
  whose frustum falls in the BEV grid); ONNX runs in onnxruntime on the CPU. It passes when the largest
  absolute difference is at most :data:`TOLERANCE` (1e-4) times the largest descriptor row norm (1 for the
  default L2-normalised descriptors): float32 kernels differ in summation order, and the closed-form
  inverse moves frustum points by ~1e-6 m, which can carry a point across a splat-cell edge; measured
  differences are far below it. A failed check writes nothing.

``export.json`` beside the models holds the inputs (names, shapes, dtypes, meanings), the input size and
where it came from, the normalisation, the descriptor size, the source checkpoint's path and sha256 (of the
file's bytes), the measured differences and the tolerance, and the torch / onnx / opset versions.
"""
from __future__ import annotations

import inspect
import io
import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from bev2pr.utils.io import atomic_output_dir, write_bytes_atomic, write_text_atomic
from bev2pr.utils.warn import warn
from bev2pr.vpr.checkpoint import read_stage2_checkpoint
from bev2pr.vpr.module import CheckpointError
from bev2pr.vpr.net import BEV2PRNet

#: ``--format`` choices; ``both`` writes TorchScript and ONNX.
EXPORT_FORMATS = ("torchscript", "onnx", "both")
#: File names inside the export folder.
FILES = {"torchscript": "model.pt", "onnx": "model.onnx"}
#: Network input ``(width, height)`` when the checkpoint does not record one (paper: 704 × 256).
DEFAULT_INPUT_SIZE = (704, 256)
#: Largest allowed ``max |exported − eager|``, times the largest descriptor row norm when it exceeds 1.
TOLERANCE = 1e-4
#: ONNX opset of the export.
ONNX_OPSET = 18
#: Batch of the example inputs the models are traced with; the check runs at another batch.
TRACE_BATCH = 2
#: Input names, in order (without the structural stream only the first).
INPUT_NAMES = ("image", "intrinsics", "post_rot", "post_tran", "bev_from_camera")
#: Output name.
OUTPUT_NAME = "descriptor"
#: ``pip install`` extra that brings the ONNX packages.
ONNX_EXTRA = "bev2pr[export]"
# torch 2.14 marks TorchScript deprecated (in favour of torch.export); the format still loads in C++ and Python.
_JIT_DEPRECATED = r".*torch\.jit\.\w+.* is deprecated"
#: Version of the layout of ``export.json``.
EXPORT_JSON_VERSION = 1


class ExportError(ValueError):
    """An export that cannot be made as asked; the message says what is wrong and what would do."""


class ExportCheckError(ExportError):
    """An exported model that differs from the eager one by more than the tolerance (nothing was written)."""

    def __init__(self, message: str, checks: list[ExportCheck]) -> None:
        super().__init__(message)
        self.checks = checks


# --- the checkpoint -----------------------------------------------------------------------------------------

@dataclass
class DescriptorCheckpoint:
    """A Stage II checkpoint read for export.

    Attributes:
        net: the :class:`BEV2PRNet` with the checkpoint's weights, in eval mode on the CPU.
        path: the checkpoint file.
        sha256: hex digest of the file's bytes (:attr:`bev2pr.vpr.Stage2Checkpoint.file_sha256`; the weights'
            own hash, the place database's model identity, is ``Stage2Checkpoint.sha256``).
        hparams: ``BEV2PRModule``'s hyper-parameters stored in it.
        input_size: ``(width, height)`` of the training input (the DataModule's ``transform.size``), or
            ``None`` when the checkpoint does not record it.
        crop_bottom: the transform's ``crop_bottom`` (``0`` when not recorded).
    """

    net: BEV2PRNet
    path: Path
    sha256: str
    hparams: dict
    input_size: tuple[int, int] | None
    crop_bottom: int = 0


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[0][:300]}" if text else type(err).__name__


def read_descriptor_checkpoint(path: str | Path) -> DescriptorCheckpoint:
    """Read a Stage II checkpoint (``bev2pr vpr fit``) into a :class:`DescriptorCheckpoint`.

    Read by :func:`bev2pr.vpr.read_stage2_checkpoint` (``weights_only=True``), the network rebuilt by
    :meth:`bev2pr.vpr.Stage2Checkpoint.network`: from the stored hyper-parameters (Stage I's included, so the
    Stage I file is not needed) with the checkpoint's weights; trunk weights named in the hyper-parameters
    (ImageNet files) are not read, since the state dict holds every weight.

    Raises:
        ExportError: a missing file or folder, an unreadable file, a Stage I checkpoint, a checkpoint of
            something else, an aggregator that is not installed, weights that do not fit.
    """
    try:
        ck = read_stage2_checkpoint(path, reader="export")
        net = ck.network()
    except CheckpointError as err:
        raise ExportError(str(err)) from None
    return DescriptorCheckpoint(net, ck.path, ck.file_sha256, ck.hparams, ck.input_size, ck.crop_bottom)


def load_descriptor_model(path: str | Path) -> BEV2PRNet:
    """The :class:`BEV2PRNet` of a Stage II checkpoint, in eval mode on the CPU (see
    :func:`read_descriptor_checkpoint`)."""
    return read_descriptor_checkpoint(path).net


# --- the exported module ------------------------------------------------------------------------------------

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


def _rotation(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])  # positive pitch looks down
    return rz @ ry


def example_inputs(structural: bool, batch: int, input_size: tuple[int, int], seed: int = 0) -> tuple[Tensor, ...]:
    """Inputs to trace and check with: random uint8 images ``(batch, 3, H, W)`` and, with ``structural``,
    plausible cameras.

    Each camera is a front camera of a 16:9 image twice the input's width (focal length 0.8 × its width, like
    nuScenes' CAM_FRONT), resized by ½ and cropped to the bottom ``H`` rows as ``ResizeCrop`` does, 1.5 m
    (± 0.2) above a flat road, looking along the BEV x axis (yaw ± 5°, pitch ± 2°): its frustum falls in the
    BEV grid, so the splat gets points. Different in every row, deterministic for ``seed``.

    Args:
        structural: also return ``intrinsics, post_rot, post_tran, bev_from_camera``.
        batch: the batch size.
        input_size: ``(width, height)`` of the network input.
        seed: the random seed.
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
    K = np.array([[0.8 * ow, 0.0, ow / 2], [0.0, 0.8 * ow, oh / 2], [0.0, 0.0, 1.0]])
    post_rot = np.diag([0.5, 0.5, 1.0])
    post_tran = np.array([0.25 - 0.5, 0.25 - 0.5 - crop_y, 0.0])
    bev_from_cv = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera (x right, y down, z fwd)
    cams = []
    for _ in range(batch):
        T = np.eye(4)
        T[:3, :3] = _rotation(rng.uniform(-1, 1) * math.radians(5), rng.uniform(-1, 1) * math.radians(2)) @ bev_from_cv
        T[2, 3] = 1.5 + rng.uniform(-0.2, 0.2)
        cams.append(T)
    rows = [np.stack([K] * batch), np.stack([post_rot] * batch), np.stack([post_tran] * batch), np.stack(cams)]
    return (image, *(torch.tensor(r, dtype=torch.float32) for r in rows))


# --- TorchScript and ONNX -----------------------------------------------------------------------------------

def export_torchscript(model: DescriptorExport, inputs: Sequence[Tensor], path: str | Path) -> Path:
    """Trace ``model`` on ``inputs`` (batch ≥ 2: a batch of 1 would be baked in) and save it to ``path``
    (written to a temporary sibling and renamed). Returns ``path``."""
    path = Path(path)
    model.eval()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)  # shape checks, constant lengths
        warnings.filterwarnings("ignore", message=_JIT_DEPRECATED, category=FutureWarning)
        traced = torch.jit.trace(model, tuple(inputs), check_trace=False)  # our own check follows
        buf = io.BytesIO()
        torch.jit.save(traced, buf)
    write_bytes_atomic(path, buf.getvalue(), strict=True)
    return path


def require_onnx(exporting: bool = True) -> None:
    """Raise :class:`ExportError` naming the pip extra unless onnx, onnxruntime and onnxscript import (and, when
    ``exporting``, unless torch's ONNX exporter takes a custom translation table: torch ≥ 2.6)."""
    missing = []
    for name in ("onnx", "onnxruntime", "onnxscript"):
        try:
            __import__(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise ExportError(f"the ONNX export needs {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} "
                          f"not installed: pip install '{ONNX_EXTRA}' (or pip install onnx onnxruntime onnxscript), "
                          f"or export with --format torchscript")
    if exporting and "custom_translation_table" not in inspect.signature(torch.onnx.export).parameters:
        raise ExportError(f"the ONNX export needs torch ≥ 2.6 (torch.onnx.export with custom_translation_table); "
                          f"this is torch {torch.__version__}: upgrade torch, or export with --format torchscript")


def _inverse_3x3_table() -> dict:
    """Translations of ``aten.linalg_inv`` and ``aten.inverse`` for ``(..., 3, 3)`` matrices (module doc)."""
    from onnxscript import opset18 as op

    def cross(u, v):
        i120, i201 = op.Constant(value_ints=[1, 2, 0]), op.Constant(value_ints=[2, 0, 1])
        return op.Sub(op.Mul(op.Gather(u, i120, axis=-1), op.Gather(v, i201, axis=-1)),
                      op.Mul(op.Gather(u, i201, axis=-1), op.Gather(v, i120, axis=-1)))

    def inverse_3x3(m):
        a, b, c = (op.Gather(m, op.Constant(value_int=i), axis=-2) for i in range(3))  # the rows
        r0, r1, r2 = cross(b, c), cross(c, a), cross(a, b)  # adjugate columns
        last = op.Constant(value_ints=[-1])
        det = op.Unsqueeze(op.ReduceSum(op.Mul(a, r0), last, keepdims=1), last)
        return op.Div(op.Concat(op.Unsqueeze(r0, last), op.Unsqueeze(r1, last), op.Unsqueeze(r2, last), axis=-1), det)

    aten = torch.ops.aten
    return {aten.linalg_inv.default: inverse_3x3, aten.inverse.default: inverse_3x3}


def export_onnx(model: DescriptorExport, inputs: Sequence[Tensor], path: str | Path,
                opset: int = ONNX_OPSET) -> Path:
    """Export ``model`` to ONNX at ``path`` (temporary sibling, renamed) with ``torch.onnx.export(dynamo=True)``:
    inputs named :data:`INPUT_NAMES`, output :data:`OUTPUT_NAME`, batch dimension ``batch`` dynamic
    (``inputs``' batch must be ≥ 2). Returns ``path``.

    Raises:
        ExportError: the ONNX packages are missing, or an operator does not export (the message names it).
    """
    require_onnx()
    if opset != ONNX_OPSET:
        raise ExportError(f"opset must be {ONNX_OPSET} (the inverse translation is written for it), got {opset}")
    path = Path(path)
    model.eval()
    batch = torch.export.Dim("batch", min=1)
    dynamic = tuple({0: batch} for _ in inputs)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.filterwarnings("ignore", message=r".*axis name.*will not be used")  # all inputs share "batch"
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            program = torch.onnx.export(model, tuple(inputs), input_names=list(model.input_names),
                                        output_names=[OUTPUT_NAME], dynamic_shapes=dynamic, opset_version=opset,
                                        dynamo=True, verbose=False, custom_translation_table=_inverse_3x3_table())
    except Exception as err:  # noqa: BLE001 - torch.export and the translation raise many kinds
        raise ExportError(f"the ONNX export failed ({_first_line(err)}); --format torchscript may still "
                          f"work") from None
    write_bytes_atomic(path, program.model_proto.SerializeToString(), strict=True)
    return path


def run_export(path: str | Path, inputs: Sequence[Tensor]) -> Tensor:
    """Run an exported model on ``inputs``: ``.pt`` with ``torch.jit.load``, ``.onnx`` with onnxruntime (CPU).
    Returns its ``(B, D)`` float32 descriptors."""
    path = Path(path)
    if path.suffix == ".onnx":
        require_onnx(exporting=False)
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]
        return torch.from_numpy(session.run(None, {n: t.numpy() for n, t in zip(names, inputs)})[0])
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_JIT_DEPRECATED, category=FutureWarning)
        return torch.jit.load(str(path), map_location="cpu")(*inputs)


@dataclass
class ExportCheck:
    """One exported model against the eager network.

    Attributes:
        format: ``torchscript`` or ``onnx``.
        path: the exported file.
        max_abs_diff: ``max |exported − eager|`` over the check batch.
        tolerance: the largest allowed (:data:`TOLERANCE` times the descriptors' scale).
        batch: images in the check batch.
    """

    format: str
    path: Path
    max_abs_diff: float
    tolerance: float
    batch: int

    @property
    def passed(self) -> bool:
        """Whether ``max_abs_diff ≤ tolerance`` (and finite)."""
        return math.isfinite(self.max_abs_diff) and self.max_abs_diff <= self.tolerance

    def line(self) -> str:
        """One line for the terminal: format, difference, tolerance, pass or FAIL."""
        return (f"{self.format:<12} max |exported - eager| = {self.max_abs_diff:.2e}  (tolerance {self.tolerance:.1e}, "
                f"batch {self.batch})  {'pass' if self.passed else 'FAIL'}")


def check_export(model: DescriptorExport, path: str | Path, inputs: Sequence[Tensor]) -> float:
    """``max |exported − eager|`` of the exported model at ``path`` and ``model`` (eager ``BEV2PRNet.embed``,
    float32, CPU) on ``inputs``; ``inf`` when the shapes differ."""
    model.eval()
    with torch.no_grad():
        ref = model(*inputs).float()
    out = run_export(path, inputs).float()
    if out.shape != ref.shape:
        return math.inf
    return float((out - ref).abs().max()) if ref.numel() else 0.0


def tolerance_for(reference: Tensor, tolerance: float = TOLERANCE) -> float:
    """The allowed difference for eager descriptors ``reference`` ``(B, D)``: ``tolerance`` times the largest row
    norm when it exceeds 1 (``normalize_fused=False``), else ``tolerance``."""
    return tolerance * max(1.0, float(reference.float().norm(dim=1).max()) if reference.numel() else 1.0)


# --- the whole export ---------------------------------------------------------------------------------------

@dataclass
class ExportResult:
    """What :func:`export_descriptor_model` wrote.

    Attributes:
        out: the export folder.
        files: format → file written.
        checks: one :class:`ExportCheck` per format.
        meta: the contents of ``export.json``.
    """

    out: Path
    files: dict[str, Path]
    checks: list[ExportCheck] = field(default_factory=list)
    meta: dict = field(default_factory=dict)


def parse_formats(fmt: str) -> list[str]:
    """``torchscript``, ``onnx`` or ``both`` → the formats to write; anything else is an :class:`ExportError`."""
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; valid: {', '.join(EXPORT_FORMATS)}")
    return ["torchscript", "onnx"] if fmt == "both" else [fmt]


def _input_size(ckpt: DescriptorCheckpoint, asked: tuple[int, int] | None) -> tuple[tuple[int, int], str]:
    if asked is not None:
        w, h = asked
        if not all(isinstance(v, int) and v >= 32 for v in (w, h)):
            raise ExportError(f"input size must be WIDTHxHEIGHT of at least 32x32 pixels (the trunk's stride), got "
                              f"{asked!r}")
        if ckpt.input_size is not None and tuple(asked) != ckpt.input_size:
            warn(f"{ckpt.path} was trained at {ckpt.input_size[0]}x{ckpt.input_size[1]}; exporting at {w}x{h} as "
                 f"--input-size asks")
        return (w, h), "--input-size"
    if ckpt.input_size is not None:
        return ckpt.input_size, "checkpoint (the DataModule's transform.size)"
    return DEFAULT_INPUT_SIZE, "default (the paper's 704x256; the checkpoint records no input size)"


def _versions(formats: list[str]) -> dict:
    from bev2pr import __version__

    out = {"bev2pr": __version__, "torch": torch.__version__}
    if "onnx" in formats:
        import onnx
        import onnxruntime

        out |= {"onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__, "onnx_opset": ONNX_OPSET}
    return out


def export_metadata(ckpt: DescriptorCheckpoint, input_size: tuple[int, int], size_source: str,
                    files: dict[str, str], checks: list[ExportCheck]) -> dict:
    """The contents of ``export.json`` (module doc) for an export of ``ckpt``."""
    net = ckpt.net
    w, h = input_size
    mean = net.stage1.trunk.mean if net.share_bottom else net.mean
    std = net.stage1.trunk.std if net.share_bottom else net.std
    inputs = [{"name": "image", "shape": ["batch", 3, h, w], "dtype": "uint8",
               "meaning": f"RGB camera image, 0..255, after ResizeCrop(size=({w}, {h}), crop_bottom="
                          f"{ckpt.crop_bottom}): scaled to cover {w}x{h} keeping its aspect ratio, the bottom rows "
                          f"kept, centred horizontally; not normalised (the model does it)"}]
    if net.structural:
        inputs += [
            {"name": "intrinsics", "shape": ["batch", 3, 3], "dtype": "float32",
             "meaning": "pinhole K of the original image (before the resize and crop), pixels"},
            {"name": "post_rot", "shape": ["batch", 3, 3], "dtype": "float32",
             "meaning": "the resize and crop: (u', v', d) = post_rot (u, v, d) + post_tran on original pixel "
                        "coordinates with depth; ResizeCrop: diag(sx, sy, 1)"},
            {"name": "post_tran", "shape": ["batch", 3], "dtype": "float32",
             "meaning": "ResizeCrop: (sx/2 - 1/2 - crop_x, sy/2 - 1/2 - crop_y, 0) (cv2 pixel centres); "
                        "bev2pr.data.ResizeCrop(size, crop_bottom).matrices(width, height) gives both"},
            {"name": "bev_from_camera", "shape": ["batch", 4, 4], "dtype": "float32",
             "meaning": "camera frame (OpenCV: x right, y down, z forward) -> BEV frame (x forward along the "
                        "camera heading, y left, z up, origin at the camera's ground point), metres"}]
    hp = ckpt.hparams
    return {
        "export_json_version": EXPORT_JSON_VERSION,
        "files": files,
        "inputs": inputs,
        "outputs": [{"name": OUTPUT_NAME, "shape": ["batch", net.descriptor_dim], "dtype": "float32",
                     "meaning": "fused place descriptor concat(w_v f_v, w_s f_s)"
                                + (", rows L2-normalised: rank by L2 distance or inner product"
                                   if net.normalize_fused or not net.structural else " (not normalised)")}],
        "batch": f"dynamic (traced at {TRACE_BATCH}, checked at {checks[0].batch if checks else TRACE_BATCH})",
        "input_size": {"width": w, "height": h, "source": size_source},
        "transform": {"size": [w, h], "crop_bottom": ckpt.crop_bottom},
        "normalisation": {"inside_model": True, "formula": "(image - mean) / std per RGB channel, image in 0..255",
                          "mean": [round(float(v), 6) for v in mean.flatten()],
                          "std": [round(float(v), 6) for v in std.flatten()]},
        "descriptor": {"dim": net.descriptor_dim, "visual_dim": net.visual_dim, "structural_dim": net.structural_dim,
                       "structural_stream": bool(net.structural), "normalized": bool(net.normalize_fused
                                                                                     or not net.structural)},
        "model": {k: hp.get(k) for k in ("aggregator", "aggregator_kwargs", "structural", "share_bottom",
                                         "visual_head", "bev_tap", "structural_aggregator",
                                         "structural_aggregator_kwargs", "normalize_bev", "structural_head",
                                         "normalize_fused")},
        "source_checkpoint": {"path": str(ckpt.path.absolute()), "sha256": ckpt.sha256},
        "check": {"reference": "BEV2PRNet.embed, eager, float32, CPU; onnx in onnxruntime (CPU)",
                  "inputs": "example_inputs: random uint8 images, front cameras 1.5 m above a flat road",
                  "batch": checks[0].batch if checks else None,
                  "tolerance": checks[0].tolerance if checks else TOLERANCE,
                  "tolerance_rule": f"max |exported - eager| <= {TOLERANCE:g} x max(1, largest descriptor row norm)",
                  "max_abs_diff": {c.format: c.max_abs_diff for c in checks},
                  "passed": all(c.passed for c in checks)},
        "versions": _versions(list(files)),
    }


def export_descriptor_model(checkpoint: str | Path, out: str | Path, fmt: str = "both",
                            input_size: tuple[int, int] | None = None, batch: int = 3, overwrite: bool = False,
                            progress: bool = True) -> ExportResult:
    """Export a Stage II checkpoint's descriptor network to the folder ``out`` and check it (module doc).

    Writes ``model.pt`` and/or ``model.onnx`` and ``export.json`` in one atomic folder
    (:func:`bev2pr.utils.io.atomic_output_dir`, command ``export``); a failed check or an error leaves nothing.

    Args:
        checkpoint: a checkpoint of ``bev2pr vpr fit``.
        out: the folder to write (new, empty, or an earlier ``bev2pr export`` output with ``overwrite``).
        fmt: ``torchscript``, ``onnx`` or ``both``.
        input_size: ``(width, height)``; ``None``: the checkpoint's training size, else 704 × 256.
        batch: images in the check batch (≥ 1; the models are traced at :data:`TRACE_BATCH`).
        overwrite: replace an earlier export at ``out``.
        progress: show a progress bar of the steps.

    Raises:
        ExportError: bad input (the message says what and what would do); :class:`ExportCheckError` when an
            export differs from the eager model by more than the tolerance.
    """
    from tqdm.auto import tqdm

    from bev2pr.utils.io import check_output_dir

    formats = parse_formats(fmt)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ExportError(f"the check batch must be an integer ≥ 1, got {batch!r}")
    if "onnx" in formats:
        require_onnx()
    check_output_dir(out, "export", overwrite)  # before loading anything
    bar = tqdm(total=1 + 2 * len(formats), desc="bev2pr export", unit="step", disable=not progress)
    try:
        bar.set_postfix_str("loading the checkpoint")
        ckpt = read_descriptor_checkpoint(checkpoint)
        size, size_source = _input_size(ckpt, input_size)
        model = DescriptorExport(ckpt.net)
        trace_inputs = example_inputs(model.structural, TRACE_BATCH, size, seed=0)
        check_inputs = example_inputs(model.structural, batch, size, seed=1)
        try:
            with torch.no_grad():
                reference = model(*check_inputs)
        except Exception as err:  # noqa: BLE001 - e.g. MixVPR's fixed map size at another input size
            raise ExportError(f"the network of {ckpt.path} does not run on a {size[0]}x{size[1]} input "
                              f"({_first_line(err)}); export at its training input size") from None
        tolerance = tolerance_for(reference)
        bar.update(1)
        files: dict[str, Path] = {}
        checks: list[ExportCheck] = []
        with atomic_output_dir(out, "export", overwrite) as tmp:
            for f in formats:
                bar.set_postfix_str(f"writing {FILES[f]}")
                writer = export_torchscript if f == "torchscript" else export_onnx
                files[f] = writer(model, trace_inputs, tmp / FILES[f])
                bar.update(1)
                bar.set_postfix_str(f"checking {FILES[f]}")
                checks.append(ExportCheck(f, Path(out) / FILES[f], check_export(model, files[f], check_inputs),
                                          tolerance, batch))
                bar.update(1)
            failed = [c for c in checks if not c.passed]
            if failed:
                raise ExportCheckError(
                    "the check failed: " + "; ".join(f"{c.format} differs from the eager model by "
                                                     f"{c.max_abs_diff:.2e} > {c.tolerance:.1e}" for c in failed)
                    + f"; nothing was written to {out}", checks)
            meta = export_metadata(ckpt, size, size_source, {f: FILES[f] for f in formats}, checks)
            write_text_atomic(tmp / "export.json", json.dumps(meta, indent=1) + "\n")
    finally:
        bar.close()
    return ExportResult(Path(out), {f: Path(out) / FILES[f] for f in formats}, checks, meta)
