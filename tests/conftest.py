"""Shared fixtures of the suite; constants and helpers are in ``tests/helpers.py`` (``from helpers import ...``).

The layout: ``tests/<room>/`` holds the tests of ``src/bev2pr/<room>/`` (aggregators, bev, vpr, data, eval, synth,
place, app, utils); the project-wide checks (layout, docstrings, packaging, README, notebooks) sit in ``tests/``
itself. Test file names are unique across the folders (there are no ``__init__.py`` files).

Bad input, the contract: every class of it gets one clear error and leaves the user's files as they were. Each
case goes through the real CLI or the public API and asserts on the message and on what is left on disk. The
cases live next to their area, in ``tests/<room>/test_bad_input_<room>.py`` (``tests/app/test_bad_input_cli.py``
for the command-line flags, ``tests/utils/test_bad_input_io.py`` for output folders and interruptions); every
new command adds its cases to the file of its area, and a new area starts its own.
"""
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
# `make test` runs two pytest-xdist workers on 2 cores: one thread each (and for the commands they start), not two
# threads each fighting over the same two cores.
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if WORKERS > 1:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")

import fcntl  # noqa: E402
import textwrap  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from bev2pr.synth import WorldConfig, generate_world  # noqa: E402
from helpers import SIZE, TINY, TINY_MODEL  # noqa: E402

torch.set_num_threads(1 if WORKERS > 1 else min(2, torch.get_num_threads()))


def _world_once(tmp_path_factory, name: str, config: WorldConfig) -> Path:
    """``config``'s world, generated once a session: the pytest-xdist workers share the first one's (a world is
    byte for byte the same however often it is generated, and the tests only read it)."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return generate_world(tmp_path_factory.mktemp(name) / "root", config, progress=False)
    shared = tmp_path_factory.getbasetemp().parent / f"world-{name}"  # the session's folder, above each worker's
    shared.mkdir(exist_ok=True)
    with open(shared / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the others wait for the first
        if not (shared / "root").is_dir():  # generate_world renames a finished world into place
            generate_world(shared / "root", config, progress=False)
    return shared / "root"


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    """8 scenes × 6 frames at 480×270: every condition, quick to load."""
    return _world_once(tmp_path_factory, "tiny", TINY)


@pytest.fixture(scope="session")
def default_poses_root(tmp_path_factory) -> Path:
    """The default world (scenes, seed, frames) with tiny images: poses do not depend on image size."""
    return _world_once(tmp_path_factory, "default", WorldConfig(image_size=(96, 54)))


@pytest.fixture(scope="session")
def default_scenes_root(tmp_path_factory) -> Path:
    """The default world's town and 24 scenes (their conditions too) with 12 frames each and tiny images: a third
    of its samples, for the tests that train or evaluate on a town whole. Its routes are shorter, so the index
    splits its scenes otherwise than the default town's."""
    return _world_once(tmp_path_factory, "default-12", WorldConfig(frames_per_scene=12, image_size=(96, 54)))


@pytest.fixture
def fake_plugins(tmp_path, monkeypatch):
    """``make(entries, modules)``: a fake installed distribution ``badplugins`` on sys.path, i.e. modules plus a
    ``*.dist-info/entry_points.txt`` declaring ``entries`` in the ``bev2pr.aggregators`` group."""
    import bev2pr.aggregators as aggs

    def make(entries: dict[str, str], modules: dict[str, str]) -> Path:
        for name, src in modules.items():
            (tmp_path / f"{name}.py").write_text(textwrap.dedent(src))
        info = tmp_path / "badplugins-1.0.dist-info"
        info.mkdir(exist_ok=True)
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: badplugins\nVersion: 1.0\n")
        lines = "\n".join(f"{k} = {v}" for k, v in entries.items())
        (info / "entry_points.txt").write_text(f"[bev2pr.aggregators]\n{lines}\n")
        monkeypatch.syspath_prepend(str(tmp_path))
        return tmp_path

    yield make
    monkeypatch.undo()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        aggs.load_plugins(reload=True)


@pytest.fixture(scope="module")
def vpr_data(tiny_root, tmp_path_factory):
    """The tiny world's VPRDataModule, set up for fit (no validation scenes); one per test module."""
    from bev2pr.data import ResizeCrop, VPRDataModule

    dm = VPRDataModule(str(tiny_root), index_dir=str(tmp_path_factory.mktemp("vpr") / "index"),
                       transform=ResizeCrop(SIZE), batch_size=2, n_negatives=3, num_workers=0, pin_memory=False,
                       val_fraction=0.0)
    dm.setup("fit")
    return dm


@pytest.fixture(scope="module")
def stage1_ckpt(vpr_data, tmp_path_factory):
    """A (randomly initialised) tiny Stage I checkpoint in Lightning's format, on the synthetic recipe's trunk
    (Lite0, whose ImageNet weights the configs' ``visual_weights: imagenet`` read from the lite0 extra)."""
    from bev2pr.bev import BEVPretrainModule
    from bev2pr.data import RasterConfig

    torch.manual_seed(0)
    module = BEVPretrainModule(RasterConfig().grid(vpr_data.index.config.ahead_m), **TINY_MODEL, pictures=0,
                               trunk="efficientnet_lite0")
    path = tmp_path_factory.mktemp("stage1") / "stage1.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"val_fraction": 0.0}}, path)
    return path
