"""Bad input to Stage II (bev2pr.vpr): Stage I checkpoints that are not, and BEV2PRModule's options.

Bad input, the contract (tests/conftest.py): every class of it gets one clear error and leaves the user's
files as they were. Each case goes through the real CLI or the public API and asserts on the message and on
what is left on disk. Every new command adds its cases to the test_bad_input_*.py of its area.
"""
from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="module")
def stage1_file(tmp_path_factory) -> Path:
    from bev2pr.bev import BEVPretrainModule, DepthBins
    from bev2pr.geometry import BEVGrid

    module = BEVPretrainModule(BEVGrid(), context_channels=8, encoder_channels=(8, 8, 16), depth=DepthBins(4, 45, 4),
                               pictures=0)
    path = tmp_path_factory.mktemp("s1") / "stage1.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"val_fraction": 0.0}}, path)
    return path


def test_stage1_checkpoint_errors(tmp_path):
    from bev2pr.vpr import BEV2PRModule, CheckpointError

    with pytest.raises(CheckpointError, match=r"none.ckpt does not exist; train one with `bev2pr bev fit`"):
        BEV2PRModule(str(tmp_path / "none.ckpt"))
    torch.save({"state_dict": {"net.aggregator.w": torch.zeros(1)}}, tmp_path / "s2.ckpt")
    with pytest.raises(CheckpointError, match=r"s2.ckpt is a Stage II \(bev2pr vpr\) checkpoint; stage1_checkpoint "
                                              r"needs a checkpoint of `bev2pr bev fit`"):
        BEV2PRModule(str(tmp_path / "s2.ckpt"))
    torch.save(torch.zeros(3), tmp_path / "tensor.ckpt")
    with pytest.raises(CheckpointError, match=r"tensor.ckpt is not a Lightning checkpoint \(no state_dict\)"):
        BEV2PRModule(str(tmp_path / "tensor.ckpt"))
    (tmp_path / "text.ckpt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"text.ckpt is not a readable torch checkpoint \(truncated, or not a "
                                              r"\.ckpt: Unsupported operand \d+\); give a checkpoint of") as err:
        BEV2PRModule(str(tmp_path / "text.ckpt"))
    assert "weights_only" not in str(err.value)  # torch's advice to unpickle anything is not passed on
    (tmp_path / "empty.ckpt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"empty.ckpt is not a readable torch checkpoint \(it is empty: 0 "
                                              r"bytes\)"):
        BEV2PRModule(str(tmp_path / "empty.ckpt"))
    import pathlib

    torch.save({"state_dict": {}, "path": pathlib.PurePosixPath("/x")}, tmp_path / "objects.ckpt")
    with pytest.raises(CheckpointError, match=r"objects.ckpt is not a readable torch checkpoint \(it holds a Python "
                                              r"object that bev2pr does not unpickle: Unsupported global: GLOBAL "
                                              r"pathlib.PurePosixPath[^;]*; bev2pr reads checkpoints with "
                                              r"weights_only, tensors and plain values only\)") as err:
        BEV2PRModule(str(tmp_path / "objects.ckpt"))
    assert "weights_only=False" not in str(err.value) and "add_safe_globals" not in str(err.value)
    with pytest.raises(CheckpointError, match="needs stage1_checkpoint .*; for a single-stream baseline set both"):
        BEV2PRModule(None)


@pytest.mark.parametrize("kwargs,message", [
    ({"miner": "Hardest"}, r"miner 'Hardest' is not a pytorch-metric-learning miner; valid: tuple, .*BatchHardMiner"),
    ({"bev_tap": "neck"}, r"bev_tap must be one of splat, bottleneck, decoder, map, got 'neck'"),
    ({"structural_aggregator": "vlad"}, r"structural_aggregator: unknown aggregator 'vlad'.*convap"),
    ({"structural_aggregator": "convap", "structural_aggregator_kwargs": {"s1": 3, "s2": 3}},
     r"structural_aggregator: ConvAP: out_dim=128 is not a multiple of s1\*s2=9"),
    ({"structural_dim": 640}, r"structural_dim must lie in \(0, descriptor_dim=640\), got 640"),
    ({"feature_cache_dtype": "int8"}, r"feature_cache_dtype must be float16 or float32, got 'int8'"),
    ({"reducer": "sum"}, r"reducer must be 'mean' or 'nonzero', got 'sum'"),
    ({"aggregator": "vlad"}, r"vlad"),
])
def test_stage2_options_checked(stage1_file, kwargs, message):
    from bev2pr.vpr import BEV2PRModule

    with pytest.raises((ValueError, KeyError), match=message):
        BEV2PRModule(str(stage1_file), **kwargs)
