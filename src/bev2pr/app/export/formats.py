"""TorchScript and ONNX: writing an export, and running one (see :mod:`bev2pr.app.export`)."""
from __future__ import annotations

import inspect
import io
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from bev2pr.app.export.constants import _JIT_DEPRECATED, ONNX_EXTRA, ONNX_OPSET, OUTPUT_NAME, ExportError
from bev2pr.app.export.inputs import DescriptorExport
from bev2pr.errors import first_line
from bev2pr.utils.io import write_bytes_atomic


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
        raise ExportError(f"the ONNX export failed ({first_line(err)}); --format torchscript may still "
                          f"work") from None
    write_bytes_atomic(path, program.model_proto.SerializeToString(), strict=True)
    return path


def run_export(path: str | Path, inputs: Sequence[Tensor], threads: int | None = None) -> Tensor:
    """Run an exported model on ``inputs``: ``.pt`` with ``torch.jit.load``, ``.onnx`` with onnxruntime (CPU, on
    ``threads`` intra-op threads; its default when ``None``). Returns its ``(B, D)`` float32 descriptors."""
    path = Path(path)
    if path.suffix == ".onnx":
        require_onnx(exporting=False)
        import onnxruntime as ort

        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]
        return torch.from_numpy(session.run(None, {n: t.numpy() for n, t in zip(names, inputs)})[0])
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_JIT_DEPRECATED, category=FutureWarning)
        return torch.jit.load(str(path), map_location="cpu")(*inputs)
