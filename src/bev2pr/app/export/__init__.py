"""``bev2pr export``: the Stage II descriptor network as TorchScript and ONNX, checked against the eager model
(``bev2pr.app.export``, also imported as ``bev2pr.export``).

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
  from cross products of the rows); every other op, the splat's boolean mask included, exports as it is. The
  splat's sums do not export as ``index_add`` (a ``ScatterND`` with ``add``): onnxruntime runs that over
  duplicate indices in threads that race, and one session in a few gave other descriptors (issue 54). Under
  ONNX export :class:`~bev2pr.bev.VoxelPooling` sums by sorting, a float64 running sum and a scatter to
  distinct cells (:func:`bev2pr.bev.lift.segment_sum`), which gives the same bits on every run and any
  number of threads. It takes ~10–40 s on two CPU cores.
* The check: the exported model and the eager ``BEV2PRNet.embed`` (float32, CPU, eval mode) on one batch of
  ``batch`` images with cameras unlike the traced ones (:func:`example_inputs` with :data:`CHECK_CAMERAS`:
  other turns, pitches, rolls, heights and focal length, whose frustum still falls in the BEV grid); ONNX
  runs in onnxruntime on the CPU, on its default threads. It passes when the largest
  absolute difference is at most :data:`TOLERANCE` (1e-4) times the largest descriptor row norm (1 for the
  default L2-normalised descriptors): float32 kernels differ in summation order, and the closed-form
  inverse moves frustum points by ~1e-6 m, which can carry a point across a splat-cell edge; measured
  differences are far below it. A failed check writes nothing.

``export.json`` beside the models holds the inputs (names, shapes, dtypes, meanings), the input size and
where it came from, the normalisation, the descriptor size, the source checkpoint's path and sha256 (of the
file's bytes), the measured differences and the tolerance, and the torch / onnx / opset versions.
"""
from bev2pr.app.export.check import ExportCheck, check_export, tolerance_for
from bev2pr.app.export.command import ExportResult, export_descriptor_model, export_metadata, parse_formats
from bev2pr.app.export.constants import (
    DEFAULT_INPUT_SIZE,
    EXPORT_FORMATS,
    EXPORT_JSON_VERSION,
    FILES,
    INPUT_NAMES,
    ONNX_EXTRA,
    ONNX_OPSET,
    OUTPUT_NAME,
    TOLERANCE,
    TRACE_BATCH,
    ExportCheckError,
    ExportError,
)
from bev2pr.app.export.formats import export_onnx, export_torchscript, require_onnx, run_export
from bev2pr.app.export.inputs import (
    CHECK_CAMERAS,
    DescriptorExport,
    example_inputs,
    load_descriptor_model,
)

__all__ = ["CHECK_CAMERAS", "DEFAULT_INPUT_SIZE", "DescriptorExport", "EXPORT_FORMATS", "EXPORT_JSON_VERSION",
           "ExportCheck", "ExportCheckError", "ExportError", "ExportResult", "FILES", "INPUT_NAMES", "ONNX_EXTRA",
           "ONNX_OPSET", "OUTPUT_NAME", "TOLERANCE", "TRACE_BATCH", "check_export", "example_inputs",
           "export_descriptor_model", "export_metadata", "export_onnx", "export_torchscript", "load_descriptor_model",
           "parse_formats", "require_onnx", "run_export", "tolerance_for"]
