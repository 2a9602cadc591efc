"""The notebooks under notebooks/: committed stripped, and each one runs top to bottom on the tiny world.

Every ``notebooks/*.ipynb`` is picked up. A notebook keeps all its sizes in one cell tagged ``parameters``;
the test inserts a cell right after it that sets the names of :data:`TINY_PARAMETERS` which that cell
defines (papermill's convention, without papermill), and runs the notebook in a fresh ``python3`` kernel
of this interpreter, in a temporary working directory, offline. A notebook with new parameters adds its
tiny values to :data:`TINY_PARAMETERS`.
"""
from __future__ import annotations

import ast
import os
import re
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError  # noqa: E402

from helpers import TINY, _cli_args  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 240

#: Tiny values of the parameters notebooks take (paths are filled in by the test). A notebook gets those
#: of its ``parameters`` cell.
TINY_PARAMETERS = {
    "SCENES": TINY.scenes, "FRAMES": TINY.frames_per_scene, "SEED": TINY.seed, "IMAGE_SIZE": tuple(TINY.image_size),
    "INPUT_SIZE": (176, 64), "TINY": True, "STAGE1_CHECKPOINT": None, "BEV_EPOCHS": 1, "VPR_EPOCHS": 1,
    "LIMIT_TRAIN_BATCHES": 2, "BATCH_SIZE": 2, "N_NEGATIVES": 3, "VAL_FRACTION": 0.0, "NUM_WORKERS": 0,
    "SPLIT": "test", "MAX_POSITIVES": 3, "BEV_SAMPLES": 2, "NAMES": None, "N_QUERIES": 2, "TOP_K": 3, "N_BEV": 2,
}

_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _parameters_cell(nb) -> int:
    tagged = [k for k, c in enumerate(nb.cells) if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1, f"need exactly one cell tagged 'parameters', found {len(tagged)}"
    assert nb.cells[tagged[0]].cell_type == "code", "the 'parameters' cell must be a code cell"
    return tagged[0]


def _assigned_names(source: str) -> set[str]:
    names = set()
    for node in ast.parse(source).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign) else []
        for t in targets:
            names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
    return names


def _inject(nb, values: dict) -> int:
    """Insert the tiny parameters after the ``parameters`` cell (and a check of the kernel first); return the
    index of the injected parameters cell."""
    at = _parameters_cell(nb)
    defined = _assigned_names(nb.cells[at].source)
    lines = [f"{k} = {values[k]!r}" for k in sorted(defined & values.keys())]
    injected = nbformat.v4.new_code_cell("# Parameters injected by tests/test_notebooks.py\n" + "\n".join(lines))
    injected.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(at + 1, injected)
    check = nbformat.v4.new_code_cell(
        "import os, sys\n"
        f"assert os.path.realpath(sys.prefix) == {os.path.realpath(sys.prefix)!r}, "
        "f'the kernel runs {sys.executable}, not the test interpreter'")
    nb.cells.insert(0, check)
    return at + 2


def _failure(nb, path: Path, err: Exception) -> str:
    for k, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                tb = _ANSI.sub("", "\n".join(out.get("traceback", [])))
                return (f"{path.name}: cell {k} (counting the 2 injected cells) raised {out['ename']}: "
                        f"{out['evalue']}\n"
                        f"--- cell source ---\n{cell.source}\n--- traceback ---\n{tb}")
    return f"{path.name}: {type(err).__name__}: {_ANSI.sub('', str(err))}"


def test_notebooks_found():
    assert NOTEBOOKS, f"no notebooks under {ROOT / 'notebooks'}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_committed_stripped(path):
    """Committed without outputs or execution counts, valid, with one ``parameters`` cell."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    _parameters_cell(nb)
    dirty = [k for k, c in enumerate(nb.cells)
             if c.cell_type == "code" and (c.outputs or c.execution_count is not None)]
    assert not dirty, f"{path.name}: cells {dirty} hold outputs or execution counts; strip them before committing"
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"


@pytest.fixture(scope="module")
def shared_index(tmp_path_factory) -> Path:
    """One index folder for all notebooks (the first one to run builds it)."""
    return tmp_path_factory.mktemp("nb-index") / "index"


@pytest.fixture(scope="module")
def trained_runs(tiny_root, vpr_data, tmp_path_factory) -> dict:
    """What ``make demo`` leaves, on the tiny world through the same CLI: a Stage I run with its test-split maps
    and Conv-AP without / with BEV, each trained for a step and with its test-split descriptors."""
    from bev2pr.app.cli import main as cli_main

    work = tmp_path_factory.mktemp("nb-runs")
    cwd = os.getcwd()
    os.chdir(work)  # the runs' relative save_dir, as a user's folder
    try:
        cli_main(["bev", "fit", "--config", str(ROOT / "configs/synthetic/bev_pretrain.yaml"),
                  f"--data.dataroot={tiny_root}", f"--data.index_dir={vpr_data.index_dir}",
                  "--data.transform.size=[176, 64]", "--data.num_workers=0", "--data.batch_size=2",
                  "--data.cache_dir=null", "--data.val_fraction=0",
                  "--model.context_channels=8", "--model.encoder_channels=[8, 8, 16]",
                  "--model.pictures=0", "--trainer.max_epochs=1", "--trainer.limit_train_batches=2",
                  "--trainer.limit_val_batches=1", "--trainer.num_sanity_val_steps=0", "--trainer.max_time=null",
                  "--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false"])
        stage1 = work / "runs" / "bev_synthetic" / "version_0"
        cli_main(["bev", "predict", "--config", str(stage1 / "config.yaml"),
                  f"--ckpt_path={stage1 / 'checkpoints' / 'last.ckpt'}", "--trainer.limit_predict_batches=2",
                  "--trainer.logger.init_args.version=0"])
        runs = []
        for structural in (False, True):
            name = f"vpr_convap{'_bev' if structural else ''}"
            args = [*_cli_args(tiny_root, vpr_data, stage1 / "checkpoints" / "last.ckpt", structural),
                    f"--trainer.logger.init_args.name={name}", "--trainer.logger.init_args.version=0"]
            cli_main(["vpr", "fit", *args, "--trainer.max_epochs=1", "--trainer.limit_train_batches=1",
                      "--trainer.limit_val_batches=0"])
            run = work / "runs" / name / "version_0"
            cli_main(["vpr", "predict", *args, f"--ckpt_path={run / 'checkpoints' / 'last.ckpt'}",
                      "--data.predict_split=test"])
            runs.append(str(run))
    finally:
        os.chdir(cwd)
    return {"RUNS": runs, "STAGE1_RUN": str(stage1)}


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tiny_root, shared_index, tmp_path, request):
    nb = nbformat.read(path, as_version=4)
    work = tmp_path / "cwd"
    work.mkdir()
    needs_runs = "RUNS" in _assigned_names(nb.cells[_parameters_cell(nb)].source)
    _inject(nb, {**TINY_PARAMETERS, "WORKDIR": str(tmp_path / "work"), "DATAROOT": str(tiny_root),
                 "INDEX_DIR": str(shared_index), **(request.getfixturevalue("trained_runs") if needs_runs else {})})
    # One thread: tiny tensors gain nothing from more, and lose much on cores that other processes share.
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S, startup_timeout=120,
                                     resources={"metadata": {"path": str(work)}})
    try:
        client.execute(env=env)
    except (CellExecutionError, CellTimeoutError, DeadKernelError) as err:
        pytest.fail(_failure(nb, path, err), pytrace=False)
    stray = sorted(p.name for p in work.iterdir())
    assert not stray, f"{path.name} wrote outside WORKDIR, into its working directory: {stray}"
