"""``bev2pr export`` as a whole: read the checkpoint, write each format, check it, write ``export.json``, all in one
atomic folder (see :mod:`bev2pr.app.export`)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from bev2pr.app.export.check import ExportCheck, check_export, tolerance_for
from bev2pr.app.export.constants import (
    DEFAULT_INPUT_SIZE,
    EXPORT_FORMATS,
    EXPORT_JSON_VERSION,
    FILES,
    ONNX_OPSET,
    OUTPUT_NAME,
    TOLERANCE,
    TRACE_BATCH,
    ExportCheckError,
    ExportError,
)
from bev2pr.app.export.formats import export_onnx, export_torchscript, require_onnx
from bev2pr.app.export.inputs import CHECK_CAMERAS, DescriptorExport, example_inputs
from bev2pr.errors import first_line
from bev2pr.utils.io import atomic_output_dir, write_text_atomic
from bev2pr.utils.warn import warn
from bev2pr.vpr.checkpoint import Stage2Checkpoint, read_stage2_checkpoint
from bev2pr.vpr.net import BEV2PRNet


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


def _input_size(ckpt: Stage2Checkpoint, asked: tuple[int, int] | None) -> tuple[tuple[int, int], str]:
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


def export_metadata(ckpt: Stage2Checkpoint, net: BEV2PRNet, input_size: tuple[int, int], size_source: str,
                    files: dict[str, str], checks: list[ExportCheck]) -> dict:
    """The contents of ``export.json`` (module doc) for an export of ``ckpt``, whose network is ``net``."""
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
                                         "structural_layout", "normalize_fused")},
        "source_checkpoint": {"path": str(ckpt.path.absolute()), "sha256": ckpt.file_sha256},
        "check": {"reference": "BEV2PRNet.embed, eager, float32, CPU; onnx in onnxruntime (CPU)",
                  "inputs": "example_inputs: random uint8 images; front cameras unlike the traced ones (turned up "
                            "to 10 deg, pitched up to 5, rolled up to 3, 1.1-1.9 m above a flat road, focal "
                            "0.65 x width)",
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
            export differs from the eager model by more than the tolerance. CheckpointError: a checkpoint that
            is not a readable Stage II checkpoint of ``bev2pr vpr fit``.
    """
    from bev2pr.utils.io import check_output_dir
    from bev2pr.utils.progress import progress_bar

    formats = parse_formats(fmt)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ExportError(f"the check batch must be an integer ≥ 1, got {batch!r}")
    if "onnx" in formats:
        require_onnx()
    check_output_dir(out, "export", overwrite)  # before loading anything
    bar = progress_bar(total=1 + 2 * len(formats), desc="bev2pr export", unit="step", disable=not progress)
    try:
        bar.set_postfix_str("loading the checkpoint")
        ckpt = read_stage2_checkpoint(checkpoint, reader="export")
        net = ckpt.network()
        size, size_source = _input_size(ckpt, input_size)
        model = DescriptorExport(net)
        trace_inputs = example_inputs(model.structural, TRACE_BATCH, size, seed=0)
        check_inputs = example_inputs(model.structural, batch, size, seed=1, **CHECK_CAMERAS)  # not as traced
        try:
            with torch.no_grad():
                reference = model(*check_inputs)
        except Exception as err:  # noqa: BLE001 - e.g. MixVPR's fixed map size at another input size
            raise ExportError(f"the network of {ckpt.path} does not run on a {size[0]}x{size[1]} input "
                              f"({first_line(err)}); export at its training input size") from None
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
            meta = export_metadata(ckpt, net, size, size_source, {f: FILES[f] for f in formats}, checks)
            write_text_atomic(tmp / "export.json", json.dumps(meta, indent=1) + "\n")
    finally:
        bar.close()
    return ExportResult(Path(out), {f: Path(out) / FILES[f] for f in formats}, checks, meta)
