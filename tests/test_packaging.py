"""The wheel is the real thing: configs ship inside it, metadata passes twine, `bev2pr configs` hands them out,
and `bev2pr --help` does not import the heavy modules."""
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from bev2pr.app.cli import main as cli_main
from bev2pr.app.config_files import list_configs

ROOT = Path(__file__).resolve().parents[1]
SOURCE_CONFIGS = sorted(p.relative_to(ROOT / "src/bev2pr").as_posix()
                        for p in (ROOT / "src/bev2pr/configs").rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def dist(tmp_path_factory):
    """sdist and wheel built from this tree (no isolation: setuptools and wheel are in the test venv)."""
    out = tmp_path_factory.mktemp("dist")
    run = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(ROOT)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return out


def test_wheel_holds_every_config_and_the_licence(dist):
    wheel = next(dist.glob("*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    shipped = sorted(n.removeprefix("bev2pr/") for n in names if n.startswith("bev2pr/configs/"))
    assert shipped == SOURCE_CONFIGS
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: Apache-2.0" in meta
    assert "bev2pr/py.typed" in names and "Requires-Python: <3.13,>=3.10" in meta
    # [dev] is [export] and the tools, not a second copy of [export]'s list.
    assert "Requires-Dist: bev2pr[export]; extra == \"dev\"" in meta
    assert "Apache License" in (ROOT / "LICENSE").read_text()[:200] and "Version 2.0" in (ROOT / "LICENSE").read_text()


def test_twine_check_passes(dist):
    run = subprocess.run([sys.executable, "-m", "twine", "check", "--strict", *map(str, dist.iterdir())],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr


def test_installed_wheel_lists_and_copies_configs_without_a_clone(dist, tmp_path):
    """Installed (not editable) into a bare folder, run from elsewhere: the packaged configs come out."""
    site = tmp_path / "site"
    wheel = next(dist.glob("*.whl"))
    run = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target",
                          str(site), str(wheel)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = ("import bev2pr, sys; from bev2pr.app.cli import main; print(bev2pr.__file__);"
            "sys.exit(main(['configs', 'copy', 'synthetic/vpr_convap_bev', 'vpr/table3_gem', 'out']))")
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines()[0].startswith(str(site))  # the wheel's copy, not the source tree
    copied = sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out").rglob("*.yaml"))
    assert copied == ["synthetic/vpr_convap_bev.yaml", "vpr/_data.yaml", "vpr/_trainer.yaml", "vpr/table3_gem.yaml"]
    for name in copied:
        assert (tmp_path / "out" / name).read_text() == (ROOT / "configs" / name).read_text()


def test_configs_list_names_every_config(capsys):
    assert cli_main(["configs", "list"]) == 0
    out = capsys.readouterr().out
    names = [line.split()[0] for line in out.splitlines()]
    assert names == sorted(p.relative_to(ROOT / "configs").with_suffix("").as_posix()
                           for p in (ROOT / "configs").rglob("*.yaml") if not p.name.startswith("_"))
    assert names == [c.name for c in list_configs()]


def test_configs_copy_refuses_to_replace_user_files(tmp_path, capsys):
    (tmp_path / "vpr").mkdir()
    (tmp_path / "vpr" / "table3_spoc.yaml").write_text("mine\n")
    with pytest.raises(SystemExit, match=r"table3_spoc.yaml.*already exist.*--overwrite"):
        cli_main(["configs", "copy", "vpr/table3_spoc", str(tmp_path)])
    assert (tmp_path / "vpr" / "table3_spoc.yaml").read_text() == "mine\n"
    assert not (tmp_path / "vpr" / "_trainer.yaml").exists()  # nothing written
    assert cli_main(["configs", "copy", "vpr/table3_spoc", str(tmp_path), "--overwrite"]) == 0
    assert (tmp_path / "vpr" / "table3_spoc.yaml").read_text() == (ROOT / "configs/vpr/table3_spoc.yaml").read_text()


def test_configs_copy_unknown_name_lists_the_valid_ones(tmp_path):
    with pytest.raises(SystemExit, match=r"no packaged config 'tabel3'; valid names: bev/pretrain, .*vpr/table3_gem"):
        cli_main(["configs", "copy", "tabel3", str(tmp_path)])
    assert not any(tmp_path.iterdir())


def test_configs_copy_a_folder(tmp_path):
    assert cli_main(["configs", "copy", "synthetic", str(tmp_path)]) == 0
    assert sorted(p.name for p in (tmp_path / "synthetic").iterdir()) == sorted(
        p.name for p in (ROOT / "configs/synthetic").glob("*.yaml"))
    assert [p.name for p in tmp_path.iterdir()] == ["synthetic"]


def test_help_does_not_import_the_heavy_modules():
    """`bev2pr --help` and `bev2pr synth --help` answer without torch, Lightning, cv2 or scipy (the cost of
    each import is what made the help take seconds)."""
    code = ("import sys, contextlib, io\nfrom bev2pr.app.cli import main\n"
            "for argv in (['--help'], ['synth', '--help'], ['index', '--help'], ['configs', '--help']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "        main(argv)\n"
            "heavy = ('torch', 'lightning', 'cv2', 'scipy', 'matplotlib', 'timm')\n"
            "print(sorted(m for m in heavy if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def test_the_version_is_the_changelogs_newest_release():
    """``bev2pr --version``, the package metadata (pyproject.toml reads ``bev2pr.__version__``) and the newest
    release of CHANGELOG.md agree."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    import bev2pr

    root = Path(__file__).resolve().parents[1]
    releases = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - \d{4}-\d{2}-\d{2}$", (root / "CHANGELOG.md").read_text(), re.M)
    assert releases and releases[0] == bev2pr.__version__
    assert 'version = { attr = "bev2pr.__version__" }' in (root / "pyproject.toml").read_text()
    out = subprocess.run([sys.executable, "-m", "bev2pr", "--version"], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["bev2pr", bev2pr.__version__]
