"""Every script a user is told to run does something: each ``benchmarks/*.py`` and each documented example script,
run as ``python <script> --help``, prints its usage and exits 0 (issue 54: ``vpr_quality.py`` had lost its
``if __name__ == "__main__"`` and printed nothing for any call)."""
import json
import re
import runpy
import sys
import tempfile
import warnings

import pytest
import torch

from helpers import ROOT

BENCHMARKS = sorted(p for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "examples").rglob("*.md"))]


def _documented_scripts() -> set[str]:
    """The ``python <path>.py`` commands of the README and docs, as paths in the checkout."""
    found = set()
    for doc in DOCS:
        found |= set(re.findall(r"python ((?:benchmarks|examples)/[\w/]+\.py)", doc.read_text(encoding="utf-8")))
    return found


def test_every_documented_script_exists_and_is_tested():
    documented = _documented_scripts()
    assert documented, "the docs name no script"
    assert all((ROOT / s).is_file() for s in documented), sorted(s for s in documented if not (ROOT / s).is_file())
    tested = {str(p.relative_to(ROOT)) for p in SCRIPTS}
    assert documented <= tested, sorted(documented - tested)


SCRIPTS = BENCHMARKS + sorted({ROOT / s for s in _documented_scripts() if s.startswith("examples/")})


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: str(p.relative_to(ROOT)))
def test_help_prints_usage_and_exits_0(script, monkeypatch, capsys):
    """``python <script> --help`` as a user runs it: the script as ``__main__`` with its folder first on
    ``sys.path`` (run in this process, which has torch imported already, so the whole set takes seconds)."""
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    monkeypatch.syspath_prepend(str(script.parent))
    with warnings.catch_warnings(), pytest.raises(SystemExit) as stop:
        warnings.filterwarnings("ignore", "huggingface_hub was imported before", RuntimeWarning)
        runpy.run_path(str(script), run_name="__main__")
    out = capsys.readouterr().out
    assert stop.value.code in (0, None)
    assert out.startswith("usage: ") and len(out.splitlines()) > 2, out[:200]


# --- each benchmark the docs name, one tiny step --------------------------------------------------------------

def _run(script: str, *args: str, monkeypatch, capsys) -> str:
    """``python benchmarks/<script> ARGS`` in this process; its stdout. The threads a script sets for its process
    (``--threads``: torch's and faiss's) are put back, so the tests after it run as before; grad mode it must
    leave as it found it."""
    import faiss

    path = ROOT / "benchmarks" / script
    monkeypatch.setattr(sys, "argv", [str(path), *args])
    monkeypatch.syspath_prepend(str(path.parent))
    threads, faiss_threads = torch.get_num_threads(), faiss.omp_get_max_threads()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "huggingface_hub was imported before", RuntimeWarning)
        try:
            runpy.run_path(str(path), run_name="__main__")
        except SystemExit as stop:
            assert stop.code in (0, None), stop.code
        finally:
            torch.set_num_threads(threads)
            faiss.omp_set_num_threads(faiss_threads)
    assert torch.is_grad_enabled()
    return capsys.readouterr().out


@pytest.fixture(scope="module")
def tiny_runs(vpr_data, stage1_ckpt, tmp_path_factory):
    """``make table3``'s layout of Table 6's Conv-AP pair, seed 41: tiny Stage II checkpoints on one Stage I."""
    from helpers import write_tiny_stage2

    runs = tmp_path_factory.mktemp("runs")
    paths = {s: runs / row / "version_41" / "checkpoints" / "best.ckpt"
             for row, s in (("table3_convap", False), ("table3_convap_bev", True))}
    for structural, path in paths.items():
        write_tiny_stage2(path, stage1_ckpt, structural, bev_tap="map", structural_dim=12,
                          structural_layout={"grid": 2, "hidden": 4})
    # One Stage I for both, as make table3's: the batch norms the helper calibrated on the two-stream forward.
    bev, visual = (torch.load(paths[s], weights_only=True) for s in (True, False))
    visual["state_dict"].update({k: v for k, v in bev["state_dict"].items() if k.startswith("net.stage1.")})
    torch.save(visual, paths[False])
    return runs


@pytest.mark.slow
def test_small_benchmarks_run_one_tiny_step(monkeypatch, capsys):
    """The benchmarks of synthetic data, at their smallest: each prints its table and, where it has one, its own
    check (the fast path equal to the brute force)."""
    out = _run("aggregators.py", "--batch", "2", "--repeats", "1", monkeypatch=monkeypatch, capsys=capsys)
    assert "netvlad" in out and "NetVLAD K" in out
    out = _run("recall.py", "--samples", "120", "--dim", "8", monkeypatch=monkeypatch, capsys=capsys)
    assert "identical: True" in out
    out = _run("index.py", "--samples", "400", monkeypatch=monkeypatch, capsys=capsys)
    assert "identical pairs: True" in out
    out = _run("synth.py", "--frames", "1", "--sizes", "64x36", monkeypatch=monkeypatch, capsys=capsys)
    assert "64x36" in out and "mean img/s" in out
    out = _run("place_db.py", "--n", "2000", "--dim", "16", "--queries", "20", "--nlist", "8", "--nprobe", "2",
               "--pq-m", "4", "--rerank", "20", "--ef-search", "16", "--hnsw-m", "8", "--hnsw-probe", "500",
               "--latency-queries", "5", "--flat-latency-queries", "5", "--batch-repeats", "1", "--threads", "1",
               monkeypatch=monkeypatch, capsys=capsys)
    assert all(m in out for m in ("flat", "ivf8,flat", "ivf8,pq4", "hnsw8")) and "peak RSS" in out


@pytest.mark.slow
def test_model_benchmarks_run_one_tiny_step(monkeypatch, capsys):
    """bev.py and vpr.py at a tiny input and batch 1, every table once; their fresh-process memory probe is the
    script's own ``--mode`` run, here in this process."""
    common = ["--batch", "1", "--size", "128x64", "--device", "cpu", "--threads", "1"]
    out = _run("bev.py", *common, "--no-memory", monkeypatch=monkeypatch, capsys=capsys)
    assert "forward + backward" in out and "VoxelPooling" in out and "peak memory" not in out
    out = _run("bev.py", *common, "--recipes", monkeypatch=monkeypatch, capsys=capsys)
    assert "training step at 128x64" in out
    assert json.loads(_run("bev.py", *common, "--mode", "infer", monkeypatch=monkeypatch,
                           capsys=capsys).splitlines()[-1])["peak_mib"] >= 0
    out = _run("vpr.py", *common, "--tuples", "1", "--train-rows", "8", "--queries", "2", "--pool", "16",
               "--rounds", "1", "--no-memory", monkeypatch=monkeypatch, capsys=capsys)
    assert "two-stream ÷ single-stream" in out and "hard-negative mining" in out and "GeM" in out
    assert json.loads(_run("vpr.py", *common, "--tuples", "1", "--mode", "train", "--net", "two-stream",
                           monkeypatch=monkeypatch, capsys=capsys).splitlines()[-1])["peak_mib"] >= 0


@pytest.mark.slow
def test_town_benchmarks_run_one_tiny_step(tiny_root, vpr_data, tiny_runs, tmp_path, monkeypatch, capsys):
    """loading.py, bev_quality.py and table6.py on the tiny town: one epoch's worth of seconds, one seed."""
    index = str(vpr_data.index_dir)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where loading.py's own folder goes
    out = _run("loading.py", "--dataroot", str(tiny_root), "--limit", "3", "--workers", "0",
               monkeypatch=monkeypatch, capsys=capsys)
    assert "3 samples of 480x270" in out and "PNG / JPEG" in out
    assert not list(tmp_path.glob("bev2pr-loading-*")), "loading.py left its caches behind"
    out = _run("bev_quality.py", "--dataroot", str(tiny_root), "--index", index, "--cache", str(tmp_path / "cache"),
               "--minutes", "0.01", "--size", "176x64", "--batch", "2", "--context", "8", "--encoder", "8,8,16",
               "--upsample", "1", "--depth-step", "4", "--val-fraction", "0", "--threads", "1",
               monkeypatch=monkeypatch, capsys=capsys)
    assert "CameraToBEV" in out and "floor (mean training map)" in out
    out = _run("table6.py", "--runs", str(tiny_runs), "--seeds", "41", "--rows", "table3_convap", "table3_convap_bev",
               "--size", "176x64", "--towns", f"tiny={tiny_root},{index}", "--json", str(tmp_path / "t6.json"),
               monkeypatch=monkeypatch, capsys=capsys)
    res = json.loads((tmp_path / "t6.json").read_text())["towns"]["tiny"]
    assert "Conv-AP ④ BEV²PR — structural stream" in res and "thumbnail 32×18 (no training)" in res
    assert "## The town's test split, tiny" in out
