"""The example aggregator plugin (``examples/aggregator_plugin``), installed the way a user installs one.

The package is pip-installed into a temporary site (no network: ``--no-index``), and everything that uses it
runs in a subprocess with that site on ``PYTHONPATH``, so this interpreter's registry never sees it. The
plugin's own tests run there, then one Stage II step through ``bev2pr vpr fit`` from a YAML file that names
the aggregator only by its registry name.
"""
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from helpers import ROOT, _cli_args

EXAMPLE = ROOT / "examples" / "aggregator_plugin"
NAME = "mac_whiten"  # the entry point's name in examples/aggregator_plugin/pyproject.toml

PLUGIN_CONFIG = f"""\
# Stage II with the example plugin: the aggregator is named only by its registry name.
trainer:
  max_epochs: 1
  limit_train_batches: 1
  limit_val_batches: 0    # one training step is the point; the tiny world's recall is not
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {{save_dir: runs, name: vpr_plugin}}
model:
  aggregator: {NAME}
  aggregator_kwargs: {{whiten: true}}
"""


def _env(site: Path) -> dict[str, str]:
    env = dict(os.environ, HF_HUB_OFFLINE="1", PYTHONDONTWRITEBYTECODE="1")
    env["PYTHONPATH"] = os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])])
    return env


def _run(cmd: list[str], site: Path, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=_env(site), capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory) -> Path:
    """A folder holding the example package as ``pip install --target`` leaves it (metadata included)."""
    if importlib.util.find_spec("pip") is None:
        pytest.skip("pip is not available in this interpreter")
    work = tmp_path_factory.mktemp("plugin")
    src = work / "aggregator_plugin"  # a copy, so that the build leaves nothing in the source tree
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".*"))
    site = work / "site"
    _run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
          "--disable-pip-version-check", "--target", str(site), str(src)], site, work)
    assert (site / "bev2pr_example_plugin" / "__init__.py").is_file()
    return site


def test_the_plugin_authors_tests_pass_against_the_installed_package(plugin_site, tmp_path):
    """examples/aggregator_plugin/tests/test_plugin.py as it stands in the repository: the contract, and that
    the registry lists and builds ``mac_whiten`` from the package's metadata."""
    code = ("import sys, pytest, bev2pr_example_plugin as p\n"
            "print('PLUGIN AT', p.__file__)\n"
            "sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', sys.argv[1]]))\n")
    out = _run([sys.executable, "-c", code, str(EXAMPLE / "tests" / "test_plugin.py")], plugin_site, tmp_path,
               timeout=120)
    where = Path(out.stdout.split("PLUGIN AT ", 1)[1].splitlines()[0])
    assert where.is_relative_to(plugin_site), where  # the installed copy, not the source tree
    assert " passed" in out.stdout and "failed" not in out.stdout and "skipped" not in out.stdout, out.stdout


@pytest.mark.slow
def test_cli_fit_step_with_the_plugin(tiny_root, vpr_data, stage1_ckpt, plugin_site, tmp_path):
    config = tmp_path / "vpr_plugin.yaml"
    config.write_text(PLUGIN_CONFIG)
    args = [a for a in _cli_args(tiny_root, vpr_data, stage1_ckpt) if not a.startswith("--model.aggregator_kwargs")]
    _run([sys.executable, "-m", "bev2pr", "vpr", "fit", *args, "--config", str(config)], plugin_site, tmp_path)
    ckpt = torch.load(tmp_path / "runs" / "vpr_plugin" / "version_0" / "checkpoints" / "last.ckpt",
                      map_location="cpu", weights_only=True)
    hp = ckpt["hyper_parameters"]
    assert hp["aggregator"] == NAME and hp["aggregator_kwargs"] == {"whiten": True}
    assert ckpt["global_step"] == 1
    # descriptor_dim 48 − structural_dim 16 = a 32-d visual descriptor from the 1280-channel conv_head map
    assert ckpt["state_dict"]["net.aggregator.whiten.weight"].shape == (32, 1280)
