"""Bad input to the synthetic world generator (bev2pr.synth).

Bad input, the contract (tests/conftest.py): every class of it gets one clear error and leaves the user's
files as they were. Each case goes through the real CLI or the public API and asserts on the message and on
what is left on disk. Every new command adds its cases to the test_bad_input_*.py of its area.
"""
import json

from bev2pr.synth import WorldConfig, generate_world
from helpers import VERSION


def test_many_scenes_get_valid_dates(tmp_path):
    """More than a month of logs: dates roll over instead of failing."""
    cfg = WorldConfig(scenes=130, seed=1, image_size=(64, 36), frames_per_scene=2, grid=(2, 2))
    root = generate_world(tmp_path / "w", cfg, progress=False, workers=2)
    logs = json.loads((root / VERSION / "log.json").read_text())
    assert len(logs) > 31 and len({r["date_captured"] for r in logs}) == len(logs)
