"""The YAML configs that ship inside the package: list them, find them, copy them out.

A wheel holds every file of ``bev2pr/configs/`` (``bev/``, ``vpr/``, ``synthetic/``), so a user without a
clone runs ``bev2pr configs copy synthetic/vpr_convap_bev .`` and then ``bev2pr vpr fit --config
vpr_convap_bev.yaml``. A config is named by its path below ``configs/`` without ``.yaml``
(``vpr/table3_convap_bev``); files starting with ``_`` are shared bases that other configs of their folder
compose (``trainer: _trainer.yaml``) and are copied along with them.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

from bev2pr.errors import Bev2prError


def configs_root() -> Path:
    """The folder of the packaged configs (inside the installed package)."""
    return Path(str(files("bev2pr") / "configs"))


@dataclass(frozen=True)
class ConfigFile:
    """One packaged config: ``name`` (``vpr/table3_convap``), its ``path`` and its first comment line."""

    name: str
    path: Path
    summary: str


def _summary(path: Path) -> str:
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def list_configs(bases: bool = False) -> list[ConfigFile]:
    """Every packaged config, sorted by name; ``bases`` adds the shared ``_*.yaml`` files."""
    root = configs_root()
    out = []
    for p in sorted(root.rglob("*.yaml")):
        if p.name.startswith("_") and not bases:
            continue
        out.append(ConfigFile(p.relative_to(root).with_suffix("").as_posix(), p, _summary(p)))
    return out


def _referenced_bases(path: Path) -> list[Path]:
    """The sibling ``_*.yaml`` files a config composes (values such as ``trainer: _trainer.yaml``)."""
    names = re.findall(r":\s*(_[\w.-]+\.yaml)\b", path.read_text())
    return [path.parent / n for n in dict.fromkeys(names) if (path.parent / n).is_file()]


def find_config(name: str) -> ConfigFile:
    """The packaged config called ``name`` (with or without ``.yaml``); a clear error lists the valid names."""
    key = name.removesuffix(".yaml").strip("/")
    configs = {c.name: c for c in list_configs()}
    if key in configs:
        return configs[key]
    by_stem = [c for c in configs.values() if c.name.rsplit("/", 1)[-1] == key]
    if len(by_stem) == 1:
        return by_stem[0]
    groups = sorted({c.name.split("/", 1)[0] for c in configs.values()})
    raise Bev2prError(f"no packaged config {name!r}; valid names: {', '.join(configs)} "
                      f"(or a folder: {', '.join(groups)}; `bev2pr configs list` describes each)")


def copy_configs(names: list[str], out: str | Path, overwrite: bool = False) -> list[Path]:
    """Copy the named configs (or whole folders: ``vpr``, ``synthetic``) with the bases they compose into
    ``out`` (created if needed) in the package's layout (``out/vpr/table3_gem.yaml``, ``out/vpr/_data.yaml``,
    ``out/bev/pretrain.yaml``: ``bev2pr configs copy vpr bev configs`` gives the paths the README uses);
    returns the written paths. An existing file is only replaced with
    ``overwrite``: the error names it, and nothing is written."""
    from bev2pr.utils.io import write_text_atomic

    root = configs_root()
    chosen: list[Path] = []
    for name in names:
        folder = root / name.strip("/")
        if name.strip("/") and folder.is_dir():
            chosen += sorted(folder.glob("*.yaml"))
        else:
            path = find_config(name).path
            chosen += [path, *_referenced_bases(path)]
    chosen = list(dict.fromkeys(chosen))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise Bev2prError(f"{out} is a file; give a folder to copy the configs into")
    targets = {p: out / p.relative_to(root) for p in chosen}  # the package's layout: DIR/vpr/…, DIR/bev/…
    existing = [t for t in targets.values() if t.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{', '.join(str(t) for t in existing)} already exist(s); bev2pr does not replace "
                              "files it did not write: give another folder, or --overwrite to replace them")
    for src, dst in targets.items():
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(dst, src.read_text())
    return list(targets.values())
