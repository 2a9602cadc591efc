import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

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
