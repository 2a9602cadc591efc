"""`bev2pr export`: TorchScript and ONNX equal to eager at other batches, export.json, the CLI, bad input."""
import hashlib
import importlib.util
import json
import re
import sys

import numpy as np
import pytest
import torch

from bev2pr.app.cli import main as cli_main
from bev2pr.bev import BEVPretrainModule
from bev2pr.data import ResizeCrop
from bev2pr.export import (
    CHECK_CAMERAS,
    INPUT_NAMES,
    TOLERANCE,
    TRACE_BATCH,
    ExportError,
    example_inputs,
    export_descriptor_model,
    load_descriptor_model,
    parse_formats,
    run_export,
)
from bev2pr.geometry import BEVGrid
from bev2pr.utils.io import OUTPUT_MARKER
from bev2pr.vpr import BEV2PRModule, CheckpointError, read_stage2_checkpoint
from helpers import SIZE, TINY_MODEL, write_tiny_stage2

HAVE_ONNX = all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime", "onnxscript"))
STAGE2_HINT = "export takes a Stage II checkpoint of bev2pr vpr fit"


@pytest.fixture(scope="module")
def stage1_file(tmp_path_factory):
    """A (randomly initialised) tiny Stage I checkpoint, as `bev2pr bev fit` saves one."""
    torch.manual_seed(0)
    module = BEVPretrainModule(BEVGrid(), **TINY_MODEL, pictures=0)
    path = tmp_path_factory.mktemp("stage1") / "stage1.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"val_fraction": 0.0}}, path)
    return path


@pytest.fixture(scope="module")
def stage2(stage1_file, tmp_path_factory):
    """``{structural: (checkpoint, module)}``: tiny Stage II checkpoints; the structural one records the
    DataModule's transform (input size), the other one does not."""
    folder = tmp_path_factory.mktemp("stage2")
    out = {}
    for structural in (True, False):
        path = folder / f"stage2_{'bev' if structural else 'visual'}.ckpt"
        out[structural] = (path, write_tiny_stage2(path, stage1_file, structural, SIZE if structural else None))
    return out


@pytest.fixture(scope="module")
def structural_export(stage2, tmp_path_factory):
    """The structural checkpoint exported through the Python API (both formats where onnx is installed)."""
    out = tmp_path_factory.mktemp("export") / "bev"
    result = export_descriptor_model(stage2[True][0], out, "both" if HAVE_ONNX else "torchscript", progress=False)
    return result


def _eager(module: BEV2PRModule, inputs) -> torch.Tensor:
    """The reference: the trained module's own network, eager, ``embed``."""
    with torch.no_grad():
        return module.net.eval().embed(*inputs)


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# --- loading ------------------------------------------------------------------------------------------------

def test_loaded_network_is_the_trained_one(stage2):
    for structural, (path, module) in stage2.items():
        net = load_descriptor_model(path)
        assert net.structural == structural and not net.training
        x = example_inputs(structural, 3, SIZE, seed=4)
        with torch.no_grad():
            assert torch.equal(net.embed(*x), _eager(module, x))
    info = read_stage2_checkpoint(stage2[True][0], reader="export")
    assert info.input_size == SIZE and info.crop_bottom == 0
    assert info.file_sha256 == hashlib.sha256(stage2[True][0].read_bytes()).hexdigest()
    assert read_stage2_checkpoint(stage2[False][0], reader="export").input_size is None


def test_example_cameras_follow_resizecrop_and_reach_the_grid(stage2):
    """The check's cameras are ResizeCrop's matrices for a 16:9 image twice the input's width, and most of their
    frustum points land in the BEV grid (so the check exercises the splat)."""
    w, h = SIZE
    image, K, post_rot, post_tran, bev_from_camera = example_inputs(True, 4, SIZE, seed=2)
    assert image.shape == (4, 3, h, w) and image.dtype == torch.uint8
    resized_h = max(h, round(w * 9 / 16))
    rot, tran = ResizeCrop(SIZE).matrices(2 * w, 2 * resized_h)
    assert np.allclose(post_rot[0].numpy(), rot) and np.allclose(post_tran[0].numpy(), tran)
    assert torch.allclose(K[:, 0, 2], torch.full((4,), float(w)))
    assert torch.allclose(K[:, 1, 2], torch.full((4,), float(resized_h)))
    R = bev_from_camera[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(4, 3, 3), atol=1e-6)
    assert (R[:, 0, 2] > 0.99).all()  # the optical axis (camera z) looks along BEV x
    assert not torch.equal(bev_from_camera[0], bev_from_camera[1])
    stage1 = load_descriptor_model(stage2[True][0]).stage1
    points = stage1.lift_points((h // 8, w // 8), K, post_rot, post_tran, bev_from_camera)
    _, keep = stage1.splat.cells(points.reshape(4, -1, 3))
    assert keep.reshape(4, -1).float().mean(dim=1).min() > 0.3
    with torch.no_grad():
        structural = load_descriptor_model(stage2[True][0])(image, K, post_rot, post_tran, bev_from_camera).structural
    assert structural.std(dim=1).min() > 0.05  # a structural descriptor that is no constant


# --- the export ---------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_structural_export_equals_eager_at_other_batches(structural_export, stage2, fmt):
    if fmt == "onnx":
        pytest.importorskip("onnxruntime")
    module = stage2[True][1]
    path = structural_export.files[fmt]
    for batch in (1, 5):  # traced at TRACE_BATCH = 2, checked at 3
        x = example_inputs(True, batch, SIZE, seed=10 + batch)
        out = run_export(path, x)
        assert out.shape == (batch, 48) and out.dtype == torch.float32
        assert (out - _eager(module, x)).abs().max() <= TOLERANCE
    # the cameras are inputs, not constants of the trace: another camera gives another descriptor
    x = example_inputs(True, 2, SIZE, seed=3)
    moved = list(x)
    moved[4] = moved[4].clone()
    moved[4][:, 2, 3] += 0.5  # the camera 0.5 m higher
    assert (run_export(path, moved) - run_export(path, x)).abs().max() > 1e-3
    assert (run_export(path, moved) - _eager(module, moved)).abs().max() <= TOLERANCE


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_equals_eager_on_every_run(structural_export, stage2, fmt):
    """Exported once, run 20 times (ONNX: each a fresh onnxruntime session on 2 threads; TorchScript: one load) on
    batches 5 and 1 with cameras unlike the traced ones: within TOLERANCE of eager every time, and the same bits
    every time (issue 54: the splat's ScatterND add raced on onnxruntime's threads, one session in a few gave other
    descriptors)."""
    if fmt == "onnx":
        pytest.importorskip("onnxruntime")
    module = stage2[True][1]
    path = structural_export.files[fmt]
    inputs = [example_inputs(True, batch, SIZE, seed=30 + batch, **CHECK_CAMERAS) for batch in (5, 1)]
    refs = [_eager(module, x) for x in inputs]
    if fmt == "torchscript":  # loaded once (a load is most of a run's time), run 20 times
        loaded = torch.jit.load(str(path), map_location="cpu")

        def run(x):
            with torch.no_grad():
                return loaded(*x)
    else:
        def run(x):
            return run_export(path, x, threads=2)  # a fresh session each time
    first = None
    for _ in range(20):
        outs = [run(x) for x in inputs]
        assert max(float((o - r).abs().max()) for o, r in zip(outs, refs)) <= TOLERANCE
        first = first or outs
        assert all(torch.equal(o, f) for o, f in zip(outs, first))


@pytest.mark.slow
def test_onnx_graph_has_no_scatter_that_adds(structural_export):
    """The ONNX splat is a sort, a running sum and a scatter to distinct cells: no Scatter node reduces (the
    onnx file itself, its functions included)."""
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(structural_export.files["onnx"]))

    def nodes(graph_nodes):
        for node in graph_nodes:
            yield node
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.GRAPH:
                    yield from nodes(attr.g.node)

    every = list(nodes(model.graph.node)) + [n for f in model.functions for n in nodes(f.node)]
    scatters = [(n.op_type, {a.name: a.s.decode() for a in n.attribute if a.name == "reduction"}) for n in every
                if n.op_type.startswith("Scatter")]
    assert scatters and all(r.get("reduction", "none") == "none" for _, r in scatters), scatters
    assert any(n.op_type == "CumSum" for n in every)


@pytest.mark.slow
def test_map_tap_with_conv_ap_pooling_exports(stage1_file, tmp_path):
    """The structural stream of the synthetic config (predicted map, normalised, layout-keeping pooling) exports like
    the default one (ONNX, the stricter of the two formats: sigmoid, area pooling, the map's normalisation and
    Conv-AP through torch.export)."""
    pytest.importorskip("onnxruntime")
    fmt = "onnx"
    path = tmp_path / "map.ckpt"
    module = write_tiny_stage2(path, stage1_file, bev_tap="map", structural_aggregator="convap",
                               structural_aggregator_kwargs={"s1": 2, "s2": 2}, normalize_bev=True)
    result = export_descriptor_model(path, tmp_path / "out", fmt, progress=False)
    assert all(c.passed for c in result.checks)
    assert json.loads((tmp_path / "out" / "export.json").read_text())["model"]["normalize_bev"] is True
    x = example_inputs(True, 3, SIZE, seed=7)
    assert (run_export(result.files[fmt], x) - _eager(module, x)).abs().max() <= TOLERANCE


@pytest.mark.slow
def test_layout_stream_exports(stage1_file, tmp_path):
    """The synthetic configs' structural stream (predicted map → MapLayout: residual, area pooling, blur) exports and
    matches eager (ONNX, the stricter format)."""
    pytest.importorskip("onnxruntime")
    path = tmp_path / "layout.ckpt"
    module = write_tiny_stage2(path, stage1_file, input_size=SIZE, bev_tap="map", structural_dim=12,
                               structural_layout={"grid": 2, "hidden": 4})
    with torch.no_grad():  # a residual that is not zero, so that the export must carry it
        module.net.layout.residual[-1].weight.normal_(0, 0.1)
    ckpt = torch.load(path, weights_only=True)
    torch.save({**ckpt, "state_dict": module.state_dict()}, path)
    result = export_descriptor_model(path, tmp_path / "out", "onnx", progress=False)
    assert all(c.passed for c in result.checks)
    x = example_inputs(True, 3, SIZE, seed=7)
    assert (run_export(result.files["onnx"], x) - _eager(module, x)).abs().max() <= TOLERANCE


@pytest.mark.slow
def test_export_json(structural_export, stage2):
    out = structural_export.out
    meta = json.loads((out / "export.json").read_text())
    assert meta == structural_export.meta
    formats = ["torchscript", "onnx"] if HAVE_ONNX else ["torchscript"]
    assert set(meta["files"]) == set(formats) and all((out / f).is_file() for f in meta["files"].values())
    assert json.loads((out / OUTPUT_MARKER).read_text())["command"] == "export"
    w, h = SIZE
    assert [i["name"] for i in meta["inputs"]] == list(INPUT_NAMES)
    assert [i["shape"] for i in meta["inputs"]] == [["batch", 3, h, w], ["batch", 3, 3], ["batch", 3, 3],
                                                    ["batch", 3], ["batch", 4, 4]]
    assert [i["dtype"] for i in meta["inputs"]] == ["uint8"] + ["float32"] * 4
    assert meta["outputs"] == [{"name": "descriptor", "shape": ["batch", 48], "dtype": "float32",
                                "meaning": meta["outputs"][0]["meaning"]}]
    assert meta["input_size"]["width"] == w and meta["input_size"]["height"] == h
    assert meta["input_size"]["source"].startswith("checkpoint")
    assert meta["transform"] == {"size": [w, h], "crop_bottom": 0}
    import timm

    cfg = timm.create_model("efficientnet_b0", pretrained=False).pretrained_cfg
    assert np.allclose(meta["normalisation"]["mean"], np.array(cfg["mean"]) * 255, atol=1e-4)
    assert np.allclose(meta["normalisation"]["std"], np.array(cfg["std"]) * 255, atol=1e-4)
    assert meta["descriptor"] == {"dim": 48, "visual_dim": 32, "structural_dim": 16, "structural_stream": True,
                                  "normalized": True}
    path = stage2[True][0]
    assert meta["source_checkpoint"] == {"path": str(path.absolute()),
                                         "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    check = meta["check"]
    assert check["tolerance"] == TOLERANCE and check["batch"] == 3 and check["passed"] is True
    assert set(check["max_abs_diff"]) == set(formats)
    assert all(0 <= d <= TOLERANCE for d in check["max_abs_diff"].values())
    assert meta["batch"].startswith(f"dynamic (traced at {TRACE_BATCH}")
    assert meta["versions"]["torch"] == torch.__version__
    if HAVE_ONNX:
        import onnxruntime as ort

        assert meta["versions"]["onnx_opset"] == 18
        session = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
        assert [(i.name, i.shape, i.type) for i in session.get_inputs()] == [
            ("image", ["batch", 3, h, w], "tensor(uint8)"), ("intrinsics", ["batch", 3, 3], "tensor(float)"),
            ("post_rot", ["batch", 3, 3], "tensor(float)"), ("post_tran", ["batch", 3], "tensor(float)"),
            ("bev_from_camera", ["batch", 4, 4], "tensor(float)")]
        assert [(o.name, o.shape) for o in session.get_outputs()] == [("descriptor", ["batch", 48])]


@pytest.mark.slow
def test_cli_exports_the_visual_only_network(stage2, tmp_path, capsys):
    """Without the structural stream the export takes the image only; --input-size gives the size the checkpoint
    does not record; --overwrite replaces an earlier export, and nothing else does."""
    pytest.importorskip("onnxruntime")
    path, module = stage2[False]
    out = tmp_path / "visual"
    w, h = SIZE
    assert cli_main(["export", str(path), "--out", str(out), "--input-size", f"{w}x{h}", "--batch", "4",
                     "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "torchscript " in printed and "onnx " in printed and printed.count(" pass") == 2 and "FAIL" not in printed
    assert "tolerance 1.0e-04, batch 4" in printed and f"wrote {out}/model.pt, model.onnx, export.json" in printed
    meta = json.loads((out / "export.json").read_text())
    assert [i["name"] for i in meta["inputs"]] == ["image"] and meta["input_size"]["source"] == "--input-size"
    assert meta["descriptor"]["dim"] == 48 and meta["descriptor"]["structural_stream"] is False
    for batch in (1, 3):
        x = example_inputs(False, batch, SIZE, seed=20 + batch)
        for name in ("model.pt", "model.onnx"):
            got = run_export(out / name, x)
            assert got.shape == (batch, 48) and (got - _eager(module, x)).abs().max() <= TOLERANCE
    with pytest.raises(SystemExit, match="already holds an output of `bev2pr export`; pass --overwrite"):
        cli_main(["export", str(path), "--out", str(out), "--input-size", f"{w}x{h}", "--no-progress"])
    assert cli_main(["export", str(path), "--out", str(out), "--input-size", f"{w}x{h}", "--format", "torchscript",
                     "--overwrite", "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted([OUTPUT_MARKER, "export.json", "model.pt"])
    assert _leftovers(tmp_path) == []


def test_failed_check_exits_nonzero_and_writes_nothing(stage2, tmp_path, capsys, monkeypatch):
    import bev2pr.app.export.formats as export  # where the check runs an export

    real = export.run_export
    monkeypatch.setattr(export, "run_export", lambda path, inputs: real(path, inputs) + 1e-3)
    out = tmp_path / "bad"
    with pytest.raises(SystemExit) as err:
        cli_main(["export", str(stage2[True][0]), "--out", str(out), "--format", "torchscript", "--no-progress"])
    assert err.value.code != 0
    assert "the check failed: torchscript differs from the eager model by 1.00e-03 > 1.0e-04" in str(err.value.code)
    assert "nothing was written" in str(err.value.code)
    assert "FAIL" in capsys.readouterr().out
    assert not out.exists() and _leftovers(tmp_path) == []


# --- bad input ----------------------------------------------------------------------------------------------

def test_bad_input_gets_one_clear_error(stage1_file, stage2, tmp_path, capsys):
    out = tmp_path / "out"
    cases = [
        (stage1_file, f"{stage1_file} is a Stage I checkpoint (bev2pr bev fit); {STAGE2_HINT}"),
        (tmp_path / "no.ckpt", f"checkpoint {tmp_path / 'no.ckpt'} does not exist; give a Stage II checkpoint"),
        (tmp_path, f"checkpoint {tmp_path} is a folder"),
    ]
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    cases.append((junk, f"{junk} is not a readable torch checkpoint"))
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}, "hyper_parameters": {}}, other)
    cases.append((other, f"{other} is not a bev2pr Stage II checkpoint"))
    for path, message in cases:  # the reader's own error, not re-wrapped
        with pytest.raises(CheckpointError, match="^" + re.escape(message)):
            export_descriptor_model(path, out, "torchscript", progress=False)
        with pytest.raises(SystemExit, match="^bev2pr export: " + re.escape(message)):
            cli_main(["export", str(path), "--out", str(out), "--format", "torchscript", "--no-progress"])
    with pytest.raises(ExportError, match="unknown export format 'tflite'; valid: torchscript, onnx, both"):
        parse_formats("tflite")
    with pytest.raises(SystemExit) as err:
        cli_main(["export", str(stage2[True][0]), "--out", str(out), "--format", "tflite"])
    assert err.value.code == 2
    assert re.search(r"--format: invalid choice: 'tflite' \(choose from '?torchscript'?, '?onnx'?, '?both'?\)",
                     capsys.readouterr().err)
    with pytest.raises(ExportError, match="input size must be WIDTHxHEIGHT of at least 32x32"):
        export_descriptor_model(stage2[True][0], out, "torchscript", input_size=(16, 16), progress=False)
    with pytest.raises(ExportError, match="the check batch must be an integer ≥ 1"):
        export_descriptor_model(stage2[True][0], out, "torchscript", batch=0, progress=False)
    assert not out.exists() and _leftovers(tmp_path) == []


def test_onnx_without_the_extra_names_it(stage2, tmp_path, monkeypatch):
    """Without onnx installed, an ONNX export names the pip extra before any work; TorchScript still exports."""
    monkeypatch.setitem(sys.modules, "onnxscript", None)  # `import onnxscript` now raises ImportError
    out = tmp_path / "ts"
    for fmt in ("onnx", "both"):
        with pytest.raises(ExportError, match=r"needs onnxscript, which is not installed: pip install "
                                              r"'bev2pr\[export\]'.*--format torchscript"):
            export_descriptor_model(stage2[True][0], out, fmt, progress=False)
    assert not out.exists()
    result = export_descriptor_model(stage2[True][0], out, "torchscript", batch=2, progress=False)
    assert sorted(p.name for p in out.iterdir()) == sorted([OUTPUT_MARKER, "export.json", "model.pt"])
    assert "onnx_opset" not in result.meta["versions"] and result.checks[0].passed
