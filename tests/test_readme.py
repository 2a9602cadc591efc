"""Every command of the README and of the pages of docs/ (but DESIGN.md) is run, so that none goes stale.

* ``python`` blocks run as written, in a folder whose ``data/synth`` is the default town's 24 scenes with 12
  frames each (tiny images), ``data/synth-index`` its index and ``runs/bev_synthetic/…/last.ckpt`` a tiny Stage I
  checkpoint; the Trainer is cut to one training batch per fit (validation and test run whole: recall needs
  their queries).
* ``bash`` lines: ``bev2pr synth`` runs on a tiny world (a few scenes and frames appended), ``bev2pr index`` and
  ``bev2pr configs`` run as written; an image or token of the default town that ``bev2pr query`` names must be one
  of that town's, and is read as the folder's town's sample of the same split and condition; the LightningCLI
  commands (``bev2pr bev|vpr …``) run with ``--print_config`` appended, which parses the config and every option
  (their training is what ``make demo`` and tests/vpr/test_vpr.py run); the lines ``make demo`` runs must appear in
  its recipe (``make -n demo``).
* The option table of docs/configs.md matches the CLI's own defaults.
"""
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from bev2pr.app.cli import main as cli_main
from bev2pr.data import RasterConfig, VPRIndex, build_index, read_front_camera
from helpers import TINY_MODEL, bev2pr_commands, make_n, write_tiny_stage2

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
#: The pages whose commands a user runs: the README, then docs/ (DESIGN.md's snippets are notation, not commands).
PAGES = {"README.md": README, **{f"docs/{p.name}": p.read_text() for p in sorted((ROOT / "docs").glob("*.md"))
                                 if p.name != "DESIGN.md"}}
BLOCKS = [block for text in PAGES.values() for block in re.findall(r"```(\w+)\n(.*?)```", text, re.S)]
PYTHON = [b for lang, b in BLOCKS if lang == "python"]
BASH = [line.split(" #")[0].strip() for lang, b in BLOCKS if lang == "bash" for line in b.splitlines()]
BASH = [c for line in BASH for c in line.split(" && ") if c]
# Commands run elsewhere: the Makefile targets themselves, installing, building, viewing logs, benchmarks.
ELSEWHERE = ("make ", "pip ", "python -m build", "tensorboard ", "python benchmarks/", "python examples/")


@pytest.fixture(scope="module")
def workdir(default_scenes_root, tmp_path_factory):
    """A user's folder: data/synth, data/synth-index and a Stage I checkpoint where the README says."""
    from bev2pr.bev import BEVPretrainModule

    work = tmp_path_factory.mktemp("readme")
    (work / "data").mkdir()
    (work / "data" / "synth").symlink_to(default_scenes_root)
    index = build_index(read_front_camera(str(default_scenes_root), "v1.0-trainval"))
    index.save(work / "data" / "synth-index")
    torch.manual_seed(0)
    module = BEVPretrainModule(RasterConfig().grid(index.config.ahead_m), **TINY_MODEL, pictures=0)
    ckpt = work / "runs" / "bev_synthetic" / "version_0" / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"val_fraction": 0.15}}, ckpt)
    # A tiny Stage II run where the README's export command reads it, and its export where its snippet does.
    from bev2pr.export import export_descriptor_model

    stage2 = work / "runs" / "demo" / "vpr_convap_bev-stage1_31" / "version_41" / "checkpoints" / "last.ckpt"
    write_tiny_stage2(stage2, ckpt)
    saved = torch.load(stage2, weights_only=True)  # the data it was trained on, as Lightning records it
    saved["datamodule_hyper_parameters"] = {
        "dataroot": "data/synth", "index_dir": "data/synth-index", "version": "v1.0-trainval",
        "transform": {"size": [176, 64], "crop_bottom": 0}, "val_fraction": 0.15}
    torch.save(saved, stage2)
    export_descriptor_model(stage2, work / "exports" / "convap_bev", "both", progress=False)
    # The folder pair "Your own images" describes, where its Python block reads it; the same images in the
    # VPR-datasets-downloader layout, and a visual-only Stage II run, where docs/own-data.md evaluates them.
    _example(["examples/town_folders.py", "--dataroot", "data/synth", "--index-dir", "data/synth-index", "--out",
              "data/town-folders"], work)
    _example(["examples/town_folders.py", "--dataroot", "data/synth", "--index-dir", "data/synth-index", "--layout",
              "vpr-datasets-downloader", "--out", "data/town-vpr"], work)
    visual = work / "runs" / "demo" / "vpr_convap-stage1_31" / "version_41" / "checkpoints" / "last.ckpt"
    write_tiny_stage2(visual, ckpt, structural=False)
    return work


def _example(argv: list[str], cwd: Path) -> None:
    run = subprocess.run([sys.executable, str(ROOT / argv[0]), *argv[1:]], cwd=cwd, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, f"{' '.join(argv)}:\n{run.stderr[-3000:]}"


PRELUDE = """
import lightning as L
_init = L.Trainer.__init__
def _one_batch(self, *args, **kwargs):
    kwargs.pop("max_time", None)
    kwargs.update(max_epochs=1, limit_train_batches=1, num_sanity_val_steps=0, enable_progress_bar=False,
                  enable_model_summary=False)
    _init(self, *args, **kwargs)
L.Trainer.__init__ = _one_batch
"""


def test_readme_has_commands():
    assert len(PYTHON) >= 3 and len(BASH) >= 15


@pytest.mark.slow
@pytest.mark.parametrize("k", range(len(PYTHON)))
def test_python_block_runs(workdir, k):
    code = PYTHON[k]
    run = subprocess.run([sys.executable, "-c", PRELUDE + code], cwd=workdir, capture_output=True, text=True,
                         timeout=600, env={**__import__("os").environ, "PYTHONWARNINGS": "ignore"})
    assert run.returncode == 0, f"python block {k} of the README or docs/:\n{code}\n{run.stderr[-4000:]}"


def _demo_recipe() -> str:
    run = subprocess.run(["make", "-n", "-B", "demo"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    return " ".join(run.stdout.replace("\\\n", " ").split())


@pytest.fixture(scope="module")
def default_town_index(default_poses_root):
    """The index of the default town itself (40 frames a scene): the town whose files the docs name."""
    return build_index(read_front_camera(str(default_poses_root), "v1.0-trainval"))


def _stand_in(arg: str, default_index, work_index) -> str:
    """``arg`` when it names no sample; else the workdir town's first sample of the same split and condition as the
    default town's sample that ``arg`` names (its image path or token), named the same way."""
    for key, value in (("image", arg.removeprefix("data/synth/")), ("sample_data_token", arg), ("sample_token", arg)):
        hits = np.nonzero(default_index[key] == value)[0]
        if hits.size:
            row = hits[0]
            like = np.nonzero((work_index["split"] == default_index["split"][row])
                              & (work_index["condition"] == default_index["condition"][row]))[0]
            assert like.size, f"the folder's town has no {default_index['split'][row]} sample under " \
                              f"{default_index['condition'][row]}, as {arg} is in the default town"
            return f"data/synth/{work_index[key][like[0]]}" if key == "image" else str(work_index[key][like[0]])
    assert not (arg.startswith("data/synth/") or re.fullmatch(r"[0-9a-f]{32}", arg)), \
        f"{arg} is no sample of the default town (bev2pr synth --out data/synth)"
    return arg


@pytest.mark.slow
@pytest.mark.parametrize("command", [c for c in BASH if c.startswith("bev2pr ")])
def test_bash_command_runs(workdir, command, tmp_path, capsys, request):
    argv = shlex.split(command)[1:]
    if argv[0] in ("bev", "vpr"):
        with pytest.raises(SystemExit) as stop:  # jsonargparse ends --print_config with exit 0
            cli_main([*argv, "--print_config"])
        assert stop.value.code in (0, None), command
        assert "model:" in capsys.readouterr().out
        return
    if argv[0] == "report":
        assert " ".join(argv[1:]) in _demo_recipe(), f"{command!r} is not what make demo runs"
        return
    import os

    os.chdir(workdir)  # the module's other tests chdir too; pytest restores cwd per test via monkeypatch only
    try:
        if argv[0] == "synth":
            out = argv[argv.index("--out") + 1] if "--out" in argv else None
            if out:
                argv[argv.index("--out") + 1] = str(tmp_path / out)
            if "--preview" in argv:
                argv[argv.index("--preview") + 1] = str(tmp_path / argv[argv.index("--preview") + 1])
            layout = argv[argv.index("--format") + 1] if "--format" in argv else "nuscenes"
            if layout == "kitti":
                argv += ["--sequences", "06", "--sequence-frames", "06:4", "--split-points", "06:2", "--image-size",
                         "64x20", "--no-progress"]  # one short sequence (the town is built all the same)
            else:  # a mix of scene counts says how many scenes; shares keep the default 24
                argv += [*([] if "--conditions" in argv else ["--scenes", "2"]), "--frames", "2", "--image-size",
                         "96x54", "--no-progress"]
        elif argv[0] == "index":
            argv[argv.index("--out") + 1] = str(tmp_path / "index")
            if not Path(argv[argv.index("--dataroot") + 1]).exists():
                pytest.skip(f"{command}: a real nuScenes dataroot (not on this machine)")
        elif argv[0] == "query":  # the default town's image or token, checked there, read in the workdir's town
            default, work = request.getfixturevalue("default_town_index"), VPRIndex.load("data/synth-index")
            argv = [_stand_in(a, default, work) for a in argv]
        elif argv[0] == "export":
            argv[argv.index("--out") + 1] = str(tmp_path / "export")
            argv += ["--format", "torchscript", "--no-progress"]
        elif argv[0] == "configs" and argv[1] == "copy":
            argv[-1] = str(tmp_path / argv[-1])
        assert cli_main(argv) == 0, command
    finally:
        os.chdir(ROOT)


@pytest.mark.slow
@pytest.mark.parametrize("command", [c for c in BASH if c.startswith("python examples/")])
def test_example_command_runs(workdir, command, tmp_path):
    """An example script the README runs, as written but for its --out (a new folder here: the workdir has the
    README's own already)."""
    argv = shlex.split(command)[1:]
    if "--out" in argv:
        argv[argv.index("--out") + 1] = str(tmp_path / "out")
    _example(argv, workdir)


def test_every_bash_line_is_covered():
    """A README command is a `bev2pr` command (run above) or one of the few run elsewhere."""
    for c in BASH:
        assert c.startswith("bev2pr ") or c.startswith(ELSEWHERE), f"README command not exercised: {c!r}"


def test_demo_runs_the_commands_the_readme_lists():
    recipe = _demo_recipe()
    for listed in ("bev2pr synth --out data/synth", "bev2pr index --dataroot data/synth --out data/synth-index",
                   "bev2pr bev fit --config configs/synthetic/bev_pretrain.yaml",
                   "bev2pr vpr fit --config configs/synthetic/vpr_convap.yaml",
                   "bev2pr vpr predict --config configs/synthetic/vpr_convap_bev.yaml", "bev2pr report"):
        assert listed in recipe, listed


def test_option_table_matches_the_cli(capsys):
    """Each row of the README's option table names a real option with the default the CLI prints."""
    section = PAGES["docs/configs.md"]
    rows = re.findall(r"^\| `--([\w.]+)` \| (.+?) \|", section, re.M)
    assert len(rows) >= 10
    with pytest.raises(SystemExit):
        cli_main(["vpr", "fit", "--print_config", "--model.stage1_checkpoint=x.ckpt", "--data.dataroot=x"])
    config = yaml.safe_load(capsys.readouterr().out)
    for option, default in rows:
        node = config
        for part in option.split("."):
            assert isinstance(node, dict) and part in node, f"--{option} is not an option of bev2pr vpr fit"
            node = node[part]
        default = default.strip("`")
        if default in ("—",) or " " in default:
            continue  # required, or described in words
        assert yaml.safe_load(default) == node, f"--{option}: README says {default}, the CLI {node!r}"


@pytest.mark.parametrize("target, stage1_seeds, seeds", [("demo", [31], [41, 42, 43]),
                                                         ("reproduce", [31, 32, 33], [41, 42, 43])])
def test_demo_and_reproduce_run_the_configs_recipe(target, stage1_seeds, seeds):
    """``make demo`` (issue 36): the configs with no other layer, Stage I then ② and ④ for each Stage II seed, then
    the report of every row with the Stage I run (the references) and the README's claim; ``make reproduce``: the
    same for 3 Stage I seeds × 3 (issue 42), the demo's Stage I first."""
    cmds = bev2pr_commands(make_n(target))
    assert all(c[c.index("--config") + 1].startswith("configs/synthetic/") for c in cmds if "--config" in c)
    assert all(c.count("--config") <= 1 for c in cmds), "no layer over the configs"
    synth = [c for c in cmds if c[0] == "synth"]
    assert synth and not any("--image-size" in c for c in synth)  # the default town
    fits = [c for c in cmds if c[:2] == ["bev", "fit"]]
    assert [[a for a in c if a.startswith(("--seed_everything", "--data.seed"))] for c in fits] == \
        [[f"--seed_everything={s}", f"--data.seed={s}"] for s in stage1_seeds]
    allowed = ("--config", "--trainer.logger.init_args.", "--seed_everything=", "--data.seed=",
               "--model.stage1_checkpoint=",
               "--checkpoint.filename=", "--ckpt_path=", "--data.predict_split=test")
    overrides = [a for c in cmds if c[0] in ("bev", "vpr") for a in c[2:] if a.startswith("--")]
    assert all(a.startswith(allowed) for a in overrides), [a for a in overrides if not a.startswith(allowed)]
    rows = [(c[3], a) for c in cmds if c[:2] == ["vpr", "fit"] for a in c if a.startswith("--seed_everything")]
    assert sorted(rows) == sorted((f"configs/synthetic/{n}.yaml", f"--seed_everything={s}") for n in
                                  ("vpr_convap", "vpr_convap_bev") for s in seeds for _ in stage1_seeds)
    predicts = [c for c in cmds if c[:2] == ["vpr", "predict"]]
    assert len(predicts) == len(rows) and all("--data.predict_split=test" in c for c in predicts)
    report = next(c for c in cmds if c[0] == "report")
    folders = [a for a in report[1:report.index("--stage1")]]
    assert len(folders) == len(rows) == len(set(folders))
    stage1 = report[report.index("--stage1") + 1:report.index("--stage1") + 1 + len(stage1_seeds)]
    assert all(p.endswith(f"bev_synthetic/version_{s}") for p, s in zip(stage1, stage1_seeds))
    claims = report[report.index("--claim") + 1:report.index("--out")]
    section = PAGES["docs/results.md"].split("Synthetic-town numbers: the configs' recipe", 1)[1]
    assert claims
    for claim in claims:
        subset, mean, std = re.fullmatch(r"(\w+)@1=([-+]?[\d.]+):([\d.]+)", claim).groups()
        signed = mean if mean[0] in "+-" else f"+{mean}"
        assert f"{signed} ± {std} {subset}" in section, f"--claim {claim} is not the README's"


def test_reproduce_on_the_large_town_reads_that_town_into_its_own_folders():
    """``make reproduce TOWN=large`` (issue 53): the large town with its condition mix, its own index, every
    training and prediction pointed at them, every run in runs/reproduce-large; the default town's commands name
    no data path (the configs' own)."""
    cmds = bev2pr_commands(make_n("reproduce", "TOWN=large"))
    synth = next(c for c in cmds if c[0] == "synth")
    assert synth[synth.index("--out") + 1] == "data/synth-large"
    assert synth[synth.index("--conditions") + 1] == "day=20,day_rain=8,night=10,night_rain=10"
    assert synth[synth.index("--scenes") + 1] == "48"
    index = next(c for c in cmds if c[0] == "index")
    assert index[index.index("--dataroot") + 1:index.index("--dataroot") + 4] == ["data/synth-large", "--out",
                                                                                  "data/synth-large-index"]
    runs = [c for c in cmds if c[0] in ("bev", "vpr")]
    assert len(runs) == 3 * 2 + 18 * 2
    for c in runs:
        assert "--data.dataroot=data/synth-large" in c and "--data.index_dir=data/synth-large-index" in c, c
        assert "--trainer.logger.init_args.save_dir=runs/reproduce-large" in c, c
    report = next(c for c in cmds if c[0] == "report")
    assert report[report.index("--out") + 1] == "runs/reproduce-large/report"
    assert not any(a.startswith("--data.dataroot") for c in bev2pr_commands(make_n("reproduce")) for a in c)
    run = subprocess.run(["make", "-n", "reproduce", "TOWN=big"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode != 0 and "TOWN=big is not a town of this Makefile; valid: default large" in run.stderr


def test_the_demo_refuses_runs_of_another_recipe(tmp_path):
    """A folder whose runs were trained by other config files is refused in one line, never resumed."""
    import os
    import shutil

    for name in ("Makefile", "configs"):
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy)(ROOT / name, tmp_path / name)
    demo = tmp_path / "runs" / "demo"
    (demo / "bev_synthetic" / "version_0").mkdir(parents=True)
    (demo / ".done").mkdir()
    (demo / ".done" / "recipe").write_text("0" * 64 + "  configs/synthetic/bev_pretrain.yaml\n")
    os.utime(demo / ".done" / "recipe", (0, 0))  # older than the configs: they changed since
    run = subprocess.run(["make", "-s", "runs/demo/.done/recipe"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode != 0
    assert "runs/demo/ holds runs of other recipe files" in run.stdout and "DEMO=runs/<new folder>" in run.stdout
    shutil.rmtree(demo / "bev_synthetic")  # nothing trained yet: the recipe is recorded
    run = subprocess.run(["make", "-s", "runs/demo/.done/recipe"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "bev_pretrain.yaml" in (demo / ".done" / "recipe").read_text()


@pytest.mark.slow
def test_real_nuscenes_section_runs_as_written(default_scenes_root, tmp_path):
    """The README's "Train on nuScenes" lines, one after another, on a world in ``v1.0-trainval`` form at
    ``data/nuscenes`` (the default town's 24 scenes, 12 frames each: enough validation scenes for a recall), with
    the shipped configs (``configs copy`` writes the paths the next lines use) and ``weights: imagenet`` from a
    warm huggingface_hub cache. Only image size, epoch length, workers and the device's precision (the configs'
    16-mixed is a GPU's; a CPU would run it as slow, emulated bf16) are changed. Each line runs in its own
    process, as a user's shell would."""
    from helpers import warm_hub_cache

    section = README.split("## Train on nuScenes", 1)[1].split("\n## ", 1)[0]
    lines = [line.split(" #")[0].strip() for lang, b in re.findall(r"```(\w+)\n(.*?)```", section, re.S)
             if lang == "bash" for line in b.splitlines() if line.strip()]
    assert [c.split()[:3] for c in lines] == [["bev2pr", "index", "--dataroot"], ["bev2pr", "configs", "copy"],
                                              ["bev2pr", "bev", "fit"], ["bev2pr", "vpr", "fit"]]
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "nuscenes").symlink_to(default_scenes_root)
    warm_hub_cache(tmp_path / "hf")
    small = ["--data.transform.size=[176, 64]", "--data.num_workers=0", "--trainer.max_epochs=1",
             "--trainer.limit_train_batches=2", "--trainer.precision=32-true"]
    env = {**__import__("os").environ, "HF_HOME": str(tmp_path / "hf"), "HF_HUB_OFFLINE": "1"}
    bev2pr = str(Path(sys.executable).parent / "bev2pr")
    for line in lines:
        argv = shlex.split(line)[1:]
        run = subprocess.run([bev2pr, *argv, *(small if argv[0] in ("bev", "vpr") else [])], cwd=tmp_path,
                             env=env, capture_output=True, text=True, timeout=900)
        assert run.returncode == 0, f"{line}\n{run.stdout[-2000:]}\n{run.stderr[-4000:]}"
        if argv[:2] == ["bev", "fit"]:
            best = re.search(r"best checkpoint \(val/miou\): (\S+)", run.stdout).group(1)
            assert Path(tmp_path, best).is_file() and "--model.stage1_checkpoint=" in run.stdout
    stage2 = torch.load(next((tmp_path / "runs" / "table3_convap_bev" / "version_0" / "checkpoints").glob("last.ckpt")),
                        weights_only=True)
    assert Path(tmp_path, stage2["hyper_parameters"]["stage1_checkpoint"]) == Path(tmp_path, best)  # the file meant


def test_the_readme_is_short_and_every_link_resolves():
    """The README is read in five minutes (≤ 200 lines); every relative link of it and of docs/, examples/,
    CONTRIBUTING.md and configs/README.md names a file that exists, and every #anchor a heading of that file."""
    assert len(README.splitlines()) <= 200

    def anchors(text: str) -> set[str]:
        return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
                for h in re.findall(r"^#+ (.+)$", text, re.M)}

    pages = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", ROOT / "configs" / "README.md",
             *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "examples").rglob("*.md"))]
    for page in pages:
        text = page.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            assert file.exists(), f"{page.relative_to(ROOT)} links to {target}, which does not exist"
            if anchor and file.suffix == ".md":
                assert anchor in anchors(file.read_text()), f"{page.relative_to(ROOT)}: no heading #{anchor} in {path}"
