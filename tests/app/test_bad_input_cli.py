"""Bad command-line flags (bev2pr.app): each is refused with the flag's name, and nothing is written.

Bad input, the contract (tests/conftest.py): every class of it gets one clear error and leaves the user's
files as they were. Each case goes through the real CLI or the public API and asserts on the message and on
what is left on disk. Every new command adds its cases to the test_bad_input_*.py of its area.
"""
import pytest

from helpers import listing, run_cli

SYNTH_FLAGS = [
    (["--scenes", "0"], "argument --scenes: must lie in [1, 10000], got 0"),
    (["--scenes", "99999999999999999999"], "argument --scenes: must lie in [1, 10000], got 99999999999999999999"),
    (["--scenes", "10000", "--frames", "2000"], "10000 scenes × 2000 frames = 20,000,000 images is more than "
                                                "500,000"),
    (["--scenes", "many"], "argument --scenes: must be an integer, got 'many'"),
    (["--seed", "-1"], "argument --seed: must be ≥ 0, got -1"),
    (["--frames", "1"], "argument --frames: must lie in [2, 2000], got 1"),
    (["--workers", "0"], "argument --workers: must lie in [1, 256], got 0"),
    (["--workers", "100000"], "argument --workers: must lie in [1, 256], got 100000"),
    (["--image-size", "0x270"], "argument --image-size: must be WIDTHxHEIGHT with positive sides"),
    (["--image-size", "big"], "argument --image-size: must be WIDTHxHEIGHT in pixels"),
    (["--image-size", "20000x9000"], "image size 20000x9000 is out of range; use 64x36 up to 4096x4096"),
    (["--preview-width", "10"], "argument --preview-width: must lie in [64, 2048], got 10"),
    (["--location", "paris"], "unknown location 'paris'; nuScenes maps are: singapore-onenorth"),
    (["--version", "../v1.0-trainval"], "version '../v1.0-trainval' is not a table folder name"),
    (["--version", "maps"], "version 'maps' is not a table folder name"),
    (["--version", "/tmp/elsewhere"], "version '/tmp/elsewhere' is not a table folder name"),
    (["--version", ""], "version '' is not a table folder name"),
    # --conditions: each bad value gets its own line
    (["--conditions", "day=0.5,dusk=0.5"], "unknown condition 'dusk' in --conditions; valid: day, night, day_rain, "
                                            "night_rain"),
    (["--conditions", "day=30,night=-6"], "--conditions night=-6: a share or a scene count is ≥ 0"),
    (["--conditions", "day=0.5,night=0.4"], "--conditions shares sum to 0.9, not 1 (day=0.5, night=0.4)"),
    (["--scenes", "24", "--conditions", "day=12,night=6,night_rain=3"],
     "--conditions counts add up to 21 scenes, not --scenes 24; give --scenes 21 or change the counts"),
    (["--conditions", "day=0.5,night=12"], "--conditions mixes shares (day=0.5) and scene counts (night=12)"),
    (["--conditions", "day=20,night=2"], "--conditions night=2: an asked condition needs at least 3 scenes (train, "
                                         "the validation carve and test); give it 3 or more, or 0"),
    (["--scenes", "10", "--conditions", "day=0.25,night=0.25,day_rain=0.25,night_rain=0.25"],
     "--conditions asks for 4 conditions (day, night, day_rain, night_rain): that needs at least 12 scenes (3 of "
     "each: train, the validation carve and test), not --scenes 10"),
    (["--conditions", "day=0,night=0"], "--conditions asks for no scene"),
    (["--conditions", "day"], "--conditions takes NAME=VALUE pairs joined by commas"),
    (["--conditions", "day=lots"], "--conditions day=lots: not a number"),
    (["--conditions", "day=nan"], "--conditions day=nan: not a finite number"),
    (["--conditions", "day=0.5,day=0.5"], "--conditions names day twice"),
    (["--format", "kitti", "--conditions", "day=1.0"], "--conditions belong to the nuScenes town"),
]


INDEX_FLAGS = [
    (["--dist", "-1"], "argument --dist: must be > 0, got -1"),
    (["--dist", "inf"], "argument --dist: must be a finite number, got 'inf'"),
    (["--dist", "nan"], "argument --dist: must be a finite number, got 'nan'"),
    (["--angle", "0"], "argument --angle: must lie in (0, 180], got 0"),
    (["--angle", "400"], "argument --angle: must lie in (0, 180], got 400"),
    (["--ahead", "-5"], "argument --ahead: must be ≥ 0, got -5"),
    (["--test-fraction", "1.5"], "argument --test-fraction: must lie in (0, 1), got 1.5"),
    (["--test-fraction", "1"], "argument --test-fraction: must lie in (0, 1), got 1"),
    (["--seed", "-1"], "argument --seed: must be ≥ 0, got -1"),
    (["--angle", "180.0001"], "argument --angle: must lie in (0, 180], got 180.0001"),
    (["--version", ""], "version '' is not a table folder name"),
    (["--version", "../tiny/v1.0-trainval"], "version '../tiny/v1.0-trainval' is not a table folder name"),
]


@pytest.mark.parametrize("flags,message", SYNTH_FLAGS, ids=[" ".join(f) for f, _ in SYNTH_FLAGS])
def test_synth_flags(flags, message, tmp_path, capsys):
    msg = run_cli(["synth", "--out", str(tmp_path / "w"), "--no-progress", *flags], capsys)
    assert message in msg, msg
    if "--conditions" in flags:  # one line, not argparse's usage
        assert msg.startswith("bev2pr synth") and "\n" not in msg.strip(), msg
    assert listing(tmp_path) == []


@pytest.mark.parametrize("flags,message", INDEX_FLAGS, ids=[" ".join(f) for f, _ in INDEX_FLAGS])
def test_index_flags(flags, message, tiny_root, tmp_path, capsys):
    msg = run_cli(["index", "--dataroot", str(tiny_root), "--out", str(tmp_path / "idx"), *flags], capsys)
    assert message in msg
    assert listing(tmp_path) == []


#: Each command of a --device flag, with what else it needs to parse (none of it exists: the device is checked first).
DEVICE_COMMANDS = {
    "eval": ["eval", "--ckpt", "{tmp}/no.ckpt", "--database", "{tmp}/db", "--queries", "{tmp}/q", "--out",
             "{tmp}/results.json"],
    "place build": ["place", "build", "--ckpt", "{tmp}/no.ckpt", "--out", "{tmp}/places", "--images", "{tmp}/img"],
    "place add": ["place", "add", "--db", "{tmp}/places", "--images", "{tmp}/img"],
    "query": ["query", "{tmp}/a.jpg", "--db", "{tmp}/places"],
}


@pytest.mark.parametrize("device,why", [("gpu", "is not a torch device; give cpu, cuda, cuda:N or mps"),
                                        ("cuda:99", "this machine has")])
@pytest.mark.parametrize("command", list(DEVICE_COMMANDS))
def test_device_flag_is_named(command, device, why, tmp_path, capsys):
    args = [a.format(tmp=tmp_path) for a in DEVICE_COMMANDS[command]]
    msg = run_cli([*args, "--device", device], capsys)
    assert msg.startswith(f"bev2pr {command}: --device {device!r}") and why in msg and "\n" not in msg, msg
    assert listing(tmp_path) == []
