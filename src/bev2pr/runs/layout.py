"""Run folders: where ``bev2pr bev|vpr`` write, and how every other command finds what they wrote.

A run is ``<save_dir>/<name>/version_<n>/``, the folder of its TensorBoard logger (default ``runs/<config file
name>/``): ``config.yaml`` (the LightningCLI's whole config), ``machine.json`` (the threads and CPUs ``fit`` ran
on: :func:`machine_record`), ``hparams.yaml``, the event log, ``checkpoints/``
(the best by the monitored metric and ``last.ckpt``), ``pictures/`` and, after ``predict``, ``predictions/``
and ``config_predict.yaml`` (likewise ``config_validate.yaml``, ``config_test.yaml``: :func:`stage_config_file`)
(:mod:`bev2pr.runs.predictions`). A command given ``runs/<name>/`` takes its newest ``version_<n>/``, preferring
one that holds what the command reads. Paths inside ``config.yaml`` are resolved from the current folder, else
from the folder the run was launched from (:func:`resolve_path`).
"""
from __future__ import annotations

import json
import os
import platform
import re
from pathlib import Path

import yaml

from bev2pr.errors import Bev2prError
from bev2pr.runs.predictions import DESCRIPTORS_FILE, TOKENS_FILE
from bev2pr.utils.io import write_text_atomic

#: The LightningCLI's config of the run: how ``fit`` trained it (validate, test and predict leave it as it is).
CONFIG_FILE = "config.yaml"


def stage_config_file(stage: str, run_has_config: bool) -> str:
    """Where ``bev2pr bev|vpr <stage>`` saves its config in a run folder: ``config.yaml`` for ``fit`` and for a
    folder without one (a predict of its own); beside a fit's ``config.yaml``, ``config_<stage>.yaml``, so that
    the run's record of how it was trained is never replaced by a later validate, test or predict."""
    return CONFIG_FILE if stage == "fit" or not run_has_config else f"config_{stage}.yaml"
#: What ``fit`` records of the machine it trains on, beside ``config.yaml`` (:func:`write_machine_record`).
MACHINE_FILE = "machine.json"


def machine_record() -> dict[str, int | str]:
    """What a run's speed depends on besides its config: ``torch_threads`` (intra-op, what a step runs on) and
    ``torch_interop_threads``, ``cpus`` (the cores this process may use), the torch version and the platform.
    A seconds-a-step measured on 2 threads is not one measured on 16."""
    import torch

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 0
    return {"torch_threads": torch.get_num_threads(), "torch_interop_threads": torch.get_num_interop_threads(),
            "cpus": cpus, "torch": torch.__version__, "platform": platform.platform()}


def write_machine_record(run: str | Path) -> Path:
    """Write :func:`machine_record` to ``run/machine.json`` (atomically; a resumed fit writes its own, as it
    writes ``config.yaml`` again). Returns the file."""
    path = Path(run) / MACHINE_FILE
    write_text_atomic(path, json.dumps(machine_record(), indent=2) + "\n")
    return path


def read_machine_record(run: str | Path) -> dict | None:
    """``run/machine.json`` (:func:`write_machine_record`), or ``None`` for a run without one (trained by bev2pr
    before 0.1.0) or one that is not JSON."""
    try:
        record = json.loads((Path(run) / MACHINE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


#: Checkpoints of the run (``last.ckpt`` and the best).
CHECKPOINTS_DIR = "checkpoints"
#: What ``predict`` writes by default.
PREDICTIONS_DIR = "predictions"
#: Pictures drawn during validation and test.
PICTURES_DIR = "pictures"


class RunFolderError(Bev2prError):
    """A path that is not the run folder asked for, or a run's ``config.yaml`` that cannot be read."""


def version_dirs(folder: Path) -> list[Path]:
    """The ``version_<n>/`` folders of ``runs/<name>/``, oldest first."""
    found = []
    for d in folder.iterdir():
        m = re.fullmatch(r"version_(\d+)", d.name)
        if m and d.is_dir():
            found.append((int(m.group(1)), d))
    return [d for _, d in sorted(found)]


def _newest(folder: Path, holding: str) -> Path | None:
    """The newest ``version_<n>/`` of ``folder`` with a ``config.yaml``, preferring one that holds ``holding``."""
    versions = [d for d in version_dirs(folder) if (d / CONFIG_FILE).is_file()]
    preferred = [d for d in versions if (d / holding).is_file()]
    return (preferred or versions or [None])[-1]


def find_run(path: str | Path) -> Path:
    """The Stage II run folder of ``path``: ``runs/<name>/version_<n>/`` itself, or for ``runs/<name>/`` its newest
    ``version_<n>/`` holding ``predictions/descriptors.npy`` (else its newest ``version_<n>/``).

    Raises:
        RunFolderError: ``path`` is missing, or is no run folder (no ``config.yaml``, no ``version_<n>/``).
    """
    p = Path(path)
    want = "give runs/<name>/version_<n>/ as `bev2pr vpr fit` writes it, or runs/<name>/ for its newest version"
    if not p.is_dir():
        raise RunFolderError(f"run folder {p} does not exist{' (it is a file)' if p.exists() else ''}; {want}")
    if (p / CONFIG_FILE).is_file():
        return p
    run = _newest(p, f"{PREDICTIONS_DIR}/{DESCRIPTORS_FILE}")
    if run is None:
        raise RunFolderError(f"{p} is not a run folder: it holds no config.yaml and no version_<n>/ folder with "
                             f"one; {want}")
    return run


def find_stage1_run(path: str | Path) -> Path:
    """A Stage I run folder from ``runs/<name>/version_<n>/``, ``runs/<name>/`` (its newest version with
    ``predictions/tokens.csv``) or a checkpoint ``<run>/checkpoints/<file>.ckpt`` inside one.

    Raises:
        RunFolderError: none of these.
    """
    p = Path(path)
    if p.is_file() and p.suffix == ".ckpt":
        run = p.parent.parent
        if p.parent.name != CHECKPOINTS_DIR or not (run / CONFIG_FILE).is_file():
            raise RunFolderError(f"{p} is a checkpoint outside a run folder: give the Stage I run folder "
                                 f"(runs/<name>/version_<n>/) whose predictions/ `bev2pr bev predict` wrote")
        return run
    if p.is_dir() and not (p / CONFIG_FILE).is_file():
        run = _newest(p, f"{PREDICTIONS_DIR}/{TOKENS_FILE}")
        if run is not None:
            return run
    if not p.is_dir() or not (p / CONFIG_FILE).is_file():
        raise RunFolderError(f"{p} is not a Stage I run folder (no config.yaml): give runs/<name>/version_<n>/ of "
                             f"`bev2pr bev fit`, runs/<name>/, or a checkpoint in its checkpoints/")
    return p


def read_config(run: Path) -> dict:
    """``run/config.yaml`` as a dict (one :class:`RunFolderError` if it is unreadable or not a mapping)."""
    path = Path(run) / CONFIG_FILE
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise RunFolderError(f"{path} is not valid YAML ({str(err).splitlines()[0]}); it is written by the "
                             f"LightningCLI (`bev2pr vpr fit`): was it edited by hand or cut short?") from None
    except OSError as err:
        raise RunFolderError(f"cannot read {path}: {err.strerror}") from None
    if not isinstance(cfg, dict):
        raise RunFolderError(f"{path} must be a YAML mapping (the LightningCLI's config with model: and data:), "
                             f"got {type(cfg).__name__}")
    return cfg


def config_section(cfg: dict, name: str) -> dict:
    """``cfg[name]`` as a mapping of its options (the ``init_args`` of a ``class_path`` form); ``{}`` if absent."""
    sec = cfg.get(name)
    if isinstance(sec, dict) and isinstance(sec.get("init_args"), dict):
        sec = sec["init_args"]
    return sec if isinstance(sec, dict) else {}


def launch_dir(run: Path, cfg: dict) -> Path | None:
    """The folder a run was launched from: its run folder minus ``<save_dir>/<name>/version_<n>`` when the
    logger's ``save_dir`` was relative (``runs`` → three levels up); ``None`` when unknown."""
    save_dir = config_section(config_section(cfg, "trainer"), "logger").get("save_dir")
    if not isinstance(save_dir, str) or not save_dir or Path(save_dir).is_absolute() or ".." in Path(save_dir).parts:
        return None
    parts = Path(save_dir).parts
    save = Path(run).absolute().parent.parent
    if save.parts[len(save.parts) - len(parts):] != parts:
        return None
    return Path(*save.parts[:len(save.parts) - len(parts)])


def resolve_path(value: str, run: Path, cfg: dict) -> Path:
    """A path of ``config.yaml``: absolute as is; relative from the current folder if it exists there, else
    from the run's launch folder if it exists there, else from the current folder."""
    p = Path(value).expanduser()
    if p.is_absolute() or p.exists():
        return p
    launch = launch_dir(run, cfg)
    if launch is not None and (launch / p).exists():
        return launch / p
    return p


def checkpoint_of(run: Path) -> Path:
    """The run's ``checkpoints/last.ckpt``, else its first checkpoint (the path of ``last.ckpt`` when none)."""
    ckpts = Path(run) / CHECKPOINTS_DIR
    if (ckpts / "last.ckpt").is_file():
        return ckpts / "last.ckpt"
    found = sorted(ckpts.glob("*.ckpt")) if ckpts.is_dir() else []
    return found[0] if found else ckpts / "last.ckpt"


def best_checkpoint(path: str | Path) -> Path:
    """The checkpoint a path names: a file as is; ``runs/<name>/version_<n>/`` → its best checkpoint (the one
    ``ModelCheckpoint`` keeps by the monitored metric, the newest if several; ``last.ckpt`` if there is none);
    ``runs/<name>/`` → that of its newest ``version_<n>/`` holding a checkpoint. This is how a Stage II config
    names its Stage I: ``stage1_checkpoint: runs/bev_pretrain``, the run folder of ``bev2pr bev fit --config
    configs/bev/pretrain.yaml``.

    Raises:
        RunFolderError: a folder that is no run folder or holds no checkpoint.
    """
    p = Path(path)
    if not p.is_dir():
        return p
    runs = [p] if (p / CHECKPOINTS_DIR).is_dir() else list(reversed(version_dirs(p)))
    for run in runs:
        found = sorted((run / CHECKPOINTS_DIR).glob("*.ckpt"), key=lambda f: (f.stat().st_mtime, f.name))
        best = [f for f in found if f.name != "last.ckpt"]
        if best or found:
            return (best or found)[-1]
    raise RunFolderError(f"{p} holds no checkpoint: give a checkpoint file, or a run folder of `bev2pr bev fit` "
                         f"(runs/<name>/ or runs/<name>/version_<n>/) with checkpoints/*.ckpt")


def run_summary(run: str | Path) -> dict[str, float | int | str | None]:
    """What a finished training run says of itself, from :func:`checkpoint_of` ``run``: ``epochs`` and ``steps``
    trained, ``monitor`` and ``score`` (the metric its ``ModelCheckpoint`` watches and the best value it saw,
    ``None`` without one), ``minutes`` (wall time from ``config.yaml``, which ``fit`` writes as it starts, to
    the checkpoint: validation included; a resumed run counts from its last start; NaN when ``config.yaml`` is
    not older than the checkpoint), ``seconds_per_step`` and ``torch_threads`` (from ``machine.json``, ``None``
    without one: :func:`write_machine_record`).

    Raises:
        RunFolderError: no checkpoint, or one that is not a Lightning checkpoint.
    """
    import torch

    ckpt = checkpoint_of(Path(run))
    if not ckpt.is_file():
        raise RunFolderError(f"{run} holds no checkpoint ({ckpt}): it has not finished `fit`")
    try:
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        epochs, steps = int(state["epoch"]) + 1, int(state["global_step"])
    except (KeyError, TypeError, RuntimeError, OSError) as err:
        raise RunFolderError(f"{ckpt} is not a Lightning checkpoint of `bev2pr bev|vpr fit` ({err})") from None
    monitor = score = None
    for cb in (state.get("callbacks") or {}).values():
        if isinstance(cb, dict) and cb.get("monitor") and cb.get("best_model_score") is not None:
            monitor, score = str(cb["monitor"]), float(cb["best_model_score"])
    config = Path(run) / CONFIG_FILE
    minutes = (ckpt.stat().st_mtime - config.stat().st_mtime) / 60 if config.is_file() else float("nan")
    if not minutes > 0:  # a config.yaml rewritten after the fit (bev2pr before 0.1.0 let predict do so)
        minutes = float("nan")
    machine = read_machine_record(run) or {}
    return {"epochs": epochs, "steps": steps, "monitor": monitor, "score": score, "minutes": minutes,
            "seconds_per_step": minutes * 60 / steps if steps else float("nan"),
            "torch_threads": machine.get("torch_threads")}


def predictions_dir(output_dir: str | Path | None, log_dir: str | Path | None) -> Path:
    """Where ``predict`` writes: ``output_dir``, else the run folder's ``predictions/`` (``log_dir`` is the
    Trainer's; the current folder without a logger)."""
    return Path(output_dir) if output_dir else Path(log_dir or ".") / PREDICTIONS_DIR


def predict_command(run: str | Path, stage: str = "vpr") -> str:
    """The command that writes ``run/predictions/``: the test split's descriptors (``vpr``) or BEV maps (``bev``)."""
    run = Path(run)
    split = " --data.predict_split test" if stage == "vpr" else ""
    return (f"bev2pr {stage} predict --config {run / CONFIG_FILE} --ckpt_path {checkpoint_of(run)}{split} "
            f"--prediction_writer.output_dir {run / PREDICTIONS_DIR}")


__all__ = ["CHECKPOINTS_DIR", "CONFIG_FILE", "MACHINE_FILE", "PICTURES_DIR", "PREDICTIONS_DIR", "RunFolderError",
           "best_checkpoint", "checkpoint_of", "config_section", "find_run", "find_stage1_run", "launch_dir",
           "machine_record", "predict_command", "predictions_dir", "read_config", "read_machine_record",
           "resolve_path", "run_summary", "stage_config_file", "version_dirs", "write_machine_record"]
