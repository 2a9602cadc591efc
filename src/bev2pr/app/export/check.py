"""The check of an export against the eager network (see :mod:`bev2pr.app.export`)."""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from bev2pr.app.export import formats
from bev2pr.app.export.constants import TOLERANCE
from bev2pr.app.export.inputs import DescriptorExport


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
    out = formats.run_export(path, inputs).float()
    if out.shape != ref.shape:
        return math.inf
    return float((out - ref).abs().max()) if ref.numel() else 0.0


def tolerance_for(reference: Tensor, tolerance: float = TOLERANCE) -> float:
    """The allowed difference for eager descriptors ``reference`` ``(B, D)``: ``tolerance`` times the largest row
    norm when it exceeds 1 (``normalize_fused=False``), else ``tolerance``."""
    return tolerance * max(1.0, float(reference.float().norm(dim=1).max()) if reference.numel() else 1.0)
