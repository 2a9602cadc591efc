import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import textwrap  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from bev2pr.synth import WorldConfig, generate_world  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))

TINY = WorldConfig(scenes=8, seed=3, image_size=(480, 270), frames_per_scene=6)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    """8 scenes × 6 frames at 480×270: every condition, quick to load."""
    return generate_world(tmp_path_factory.mktemp("tiny") / "root", TINY, progress=False)


@pytest.fixture(scope="session")
def default_poses_root(tmp_path_factory) -> Path:
    """The default world (scenes, seed, frames) with tiny images: poses do not depend on image size."""
    return generate_world(tmp_path_factory.mktemp("default") / "root", WorldConfig(image_size=(96, 54)),
                          progress=False)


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
