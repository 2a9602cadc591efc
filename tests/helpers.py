"""Constants and helpers that tests in several folders share: ``from helpers import ...``.

``tests/`` is on ``sys.path`` (``pythonpath = ["tests"]`` in pyproject.toml's pytest section; pytest's default
``prepend`` import mode also puts ``tests/conftest.py``'s folder there), so this module imports the same from every
folder below ``tests/``. Fixtures live in ``tests/conftest.py``, not here.
"""
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import torch

from bev2pr.app.cli import main as cli_main
from bev2pr.bev import DepthBins
from bev2pr.synth import WorldConfig

ROOT = Path(__file__).resolve().parents[1]  # the checkout
VERSION = "v1.0-trainval"

# --- the tiny worlds ------------------------------------------------------------------------------------

TINY = WorldConfig(scenes=8, seed=3, image_size=(480, 270), frames_per_scene=6)
SMALL = WorldConfig(scenes=1, seed=1, image_size=(96, 54), frames_per_scene=2, grid=(2, 2))

# --- tiny models ----------------------------------------------------------------------------------------

TINY_MODEL = dict(context_channels=8, encoder_channels=(8, 8, 16), depth=DepthBins(4.0, 45.0, 4.0))
SIZE = (176, 64)
TINY_VPR = dict(aggregator="convap", aggregator_kwargs={"s1": 1, "s2": 2}, descriptor_dim=48, structural_dim=16)


# --- make -n ---------------------------------------------------------------------------------------------

def make_n(target: str, *variables: str) -> list[str]:
    """The lines ``make -n -B TARGET VARIABLE=…`` prints in the checkout, continuation lines joined."""
    run = subprocess.run(["make", "-n", "-B", target, *variables], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    return [" ".join(line.split()) for line in run.stdout.replace("\\\n", " ").splitlines()]


def bev2pr_commands(lines: list[str]) -> list[list[str]]:
    """The ``bev2pr`` commands of ``make -n`` lines (inside the timing wrapper), as argv after ``bev2pr``."""
    out = []
    for line in lines:
        for part in re.findall(r"\.venv/bin/bev2pr (.+?)(?: && printf| > /dev/null|$)", line):
            out.append(shlex.split(re.sub(r"\$\(test -f .*?\)", "", part)))
    return out


def _timm_name(name: str) -> str:
    """Our trunk's parameter name → timm efficientnet_b0's."""
    part, k, rest = name.split(".", 2)
    if part == "bottom":
        return {"0": "conv_stem", "1": "bn1"}.get(k, f"blocks.{int(k) - 2}") + f".{rest}"
    if part == "top":
        return f"blocks.{int(k) + 5}.{rest}"
    return {"0": "conv_head", "1": "bn2"}[k] + f".{rest}"


def _cli_args(tiny_root, vpr_data, stage1_ckpt, structural=True, cache=None):
    """The synthetic config on the tiny world; with ``cache``, both caches on, as the config has them."""
    caches = ([f"--data.cache_dir={cache / 'images'}", f"--model.feature_cache_dir={cache / 'features'}",
               "--data.load_images=false"] if cache else
              ["--data.cache_dir=null", "--model.feature_cache_dir=null", "--data.load_images=true"])
    return ["--config", str(ROOT / "configs/synthetic/vpr_convap_bev.yaml"), f"--data.dataroot={tiny_root}",
            f"--data.index_dir={vpr_data.index_dir}", f"--data.transform.size=[{SIZE[0]}, {SIZE[1]}]",
            "--data.num_workers=0", "--data.batch_size=2", "--data.n_negatives=3", *caches,
            "--data.val_fraction=0",
            f"--model.stage1_checkpoint={stage1_ckpt}", "--model.descriptor_dim=48", "--model.structural_dim=16",
            # the paper's structural stream and learned fusion (the config's layout stream needs 3 × 10² dims)
            "--model.bev_tap=bottleneck", "--model.structural_layout=null", "--model.fusion_weights=null",
            "--model.aggregator_kwargs={s1: 1, s2: 2}", f"--model.structural={str(structural).lower()}",
            "--trainer.limit_train_batches=2", "--trainer.num_sanity_val_steps=0",
            "--trainer.max_time=null", "--trainer.enable_model_summary=false", "--trainer.enable_progress_bar=false"]


def _calibrate_batch_norm(net, inputs) -> None:
    """Give every batch norm the statistics of one batch. With random weights and unit running variances the
    activations shrink layer by layer (the BEV bottleneck to ~1e-4, the refinement's output to ~1e-9, under
    GeM's floor), and the structural descriptor would be a constant that no export error could change."""
    bns = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average: one batch gives its own statistics
        bn.train()
    with torch.no_grad():
        net(*inputs)
    for bn in bns:
        bn.momentum = 0.1
    net.eval()


def write_tiny_stage2(path, stage1_path, structural: bool = True, input_size=SIZE, **options):
    """Save a tiny Stage II checkpoint at ``path`` in Lightning's layout (on the Stage I checkpoint
    ``stage1_path``, with BEV2PRModule ``options``), its batch norms calibrated, recording the DataModule's
    ``transform.size`` = ``input_size`` unless that is ``None``; returns the module (eval mode)."""
    from bev2pr.export import example_inputs
    from bev2pr.vpr import BEV2PRModule

    torch.manual_seed(1)
    module = BEV2PRModule(str(stage1_path), structural=structural, **{**TINY_VPR, **options}, pictures=0).eval()
    _calibrate_batch_norm(module.net, example_inputs(structural, 4, input_size or SIZE, seed=99))
    if structural:
        with torch.no_grad():
            module.net.w_s.fill_(0.6)  # unequal stream weights: a swapped or dropped stream would show
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}
    if input_size is not None:
        ckpt["datamodule_hyper_parameters"] = {"transform": {"size": list(input_size), "crop_bottom": 0}}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, path)
    return module


def warm_hub_cache(hf_home: Path, seed: int = 7) -> torch.nn.Module:
    """Make ``hf_home`` a huggingface_hub cache (``HF_HOME``) holding timm's ``efficientnet_b0.ra_in1k`` in
    timm's layout, with the weights of a random ``efficientnet_b0`` (returned): what ``weights: imagenet``
    finds offline (``HF_HUB_OFFLINE=1``) after one download."""
    import safetensors.torch
    import timm

    torch.manual_seed(seed)
    model = timm.create_model("efficientnet_b0", pretrained=False)
    repo = Path(hf_home) / "hub" / "models--timm--efficientnet_b0.ra_in1k"
    commit = "0123456789abcdef0123456789abcdef01234567"
    (repo / "snapshots" / commit).mkdir(parents=True, exist_ok=True)
    safetensors.torch.save_file(model.state_dict(), repo / "snapshots" / commit / "model.safetensors")
    (repo / "refs").mkdir(exist_ok=True)
    (repo / "refs" / "main").write_text(commit)
    return model


# --- bad input (the contract: tests/conftest.py) ----------------------------------------------------------

def run_cli(args, capsys) -> str:
    """Run ``bev2pr ARGS`` expecting failure; return its one-line message (stderr or SystemExit text)."""
    with pytest.raises(SystemExit) as err:
        cli_main(args)
    code = err.value.code
    msg = code if isinstance(code, str) else capsys.readouterr().err
    assert "Traceback" not in msg
    return msg


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def re_search(pattern: str, text: str) -> bool:
    import re

    return re.search(pattern, text) is not None


def unprivileged(args: list[str]) -> list[str]:
    """``args`` run as an ordinary user would: root drops the capabilities that bypass permission bits (skips the
    test where root has no ``setpriv``)."""
    import os
    import shutil

    if os.geteuid() != 0:
        return list(args)
    if shutil.which("setpriv") is None:
        pytest.skip("root without setpriv writes into read-only folders")
    caps = "-dac_override,-dac_read_search,-fowner"
    return ["setpriv", f"--inh-caps={caps}", f"--bounding-set={caps}", *args]
