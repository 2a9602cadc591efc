"""``bev2pr export``'s constants and errors (see :mod:`bev2pr.app.export`)."""
from __future__ import annotations

from bev2pr.errors import Bev2prError
from bev2pr.geometry import CAMERA_KEYS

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
INPUT_NAMES = ("image", *CAMERA_KEYS)
#: Output name.
OUTPUT_NAME = "descriptor"
#: ``pip install`` extra that brings the ONNX packages.
ONNX_EXTRA = "bev2pr[export]"
# torch 2.14 marks TorchScript deprecated (in favour of torch.export); the format still loads in C++ and Python.
_JIT_DEPRECATED = r".*torch\.jit\.\w+.* is deprecated"
#: Version of the layout of ``export.json``.
EXPORT_JSON_VERSION = 1


class ExportError(Bev2prError):
    """An export that cannot be made as asked; the message says what is wrong and what would do."""


class ExportCheckError(ExportError):
    """An exported model that differs from the eager one by more than the tolerance (nothing was written)."""

    def __init__(self, message: str, checks: list) -> None:
        super().__init__(message)
        self.checks = checks
