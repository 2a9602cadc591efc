"""Loading nuScenes tables through nuscenes-devkit, with one clear error for a broken table.

The devkit reports a truncated table as ``Expecting value: line 169 column 4`` and a dangling token as
a bare ``KeyError``. bev2pr loads through the devkit unchanged and, only when that fails, reads the
tables itself to say which file, which record and which field is wrong (:func:`diagnose_tables`), so
the normal path parses every table once. Records that bev2pr reads after loading go through
:class:`TableReader`, which names the file, record and field of anything missing or malformed.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

from bev2pr.data.errors import DatasetError
from bev2pr.protocol import NUSCENES_TABLES

TABLES = NUSCENES_TABLES

# Fields that the devkit's loader or bev2pr's reader use, per table: name → (check, what is expected).
# References are "->table" (a token of that table) or "->table?" (that, or "" for none).
STR = (lambda v: isinstance(v, str), "a string")
INT = (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer")
BOOL = (lambda v: isinstance(v, bool), "true or false")


def vector(n: int):
    """Field check ``(predicate, what is expected)`` for a list of ``n`` finite numbers."""
    return (lambda v: isinstance(v, list) and len(v) == n and all(_finite(x) for x in v), f"a list of {n} numbers")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


SCHEMA: dict[str, dict[str, object]] = {
    "category": {"name": STR},
    "attribute": {},
    "visibility": {},
    "instance": {"category_token": "->category"},
    "sensor": {"channel": STR, "modality": STR},
    "calibrated_sensor": {"sensor_token": "->sensor", "translation": vector(3), "rotation": vector(4)},
    "ego_pose": {"translation": vector(3), "rotation": vector(4), "timestamp": INT},
    "log": {"location": STR},
    "scene": {"log_token": "->log", "first_sample_token": "->sample", "name": STR},
    "sample": {"scene_token": "->scene", "timestamp": INT, "next": "->sample?", "prev": "->sample?"},
    "sample_data": {"sample_token": "->sample", "ego_pose_token": "->ego_pose",
                    "calibrated_sensor_token": "->calibrated_sensor", "is_key_frame": BOOL, "filename": STR,
                    "width": INT, "height": INT, "timestamp": INT},
    "sample_annotation": {"sample_token": "->sample", "instance_token": "->instance"},
    "map": {"filename": STR, "log_tokens": (lambda v: isinstance(v, list), "a list of log tokens")},
}


def load_table(path: Path) -> list[dict]:
    """One table file as a list of records; :class:`DatasetError` naming the file for anything else."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path} is not valid JSON ({err.msg} at line {err.lineno} column {err.colno}); "
                           f"was it cut short by an interrupted download or copy? Download or copy it again") from None
    except UnicodeDecodeError as err:
        raise DatasetError(f"{path} is not UTF-8 text ({err}); it is not a nuScenes table") from None
    if not isinstance(data, list):
        raise DatasetError(f"{path} must hold a JSON list of records, found a JSON {type(data).__name__}")
    for k, rec in enumerate(data):
        if not isinstance(rec, dict):
            raise DatasetError(f"{path}: record {k} must be a JSON object, found {type(rec).__name__} {rec!r:.60}")
        if not isinstance(rec.get("token"), str):
            raise DatasetError(f"{path}: record {k} has no string field 'token'")
    return data


def diagnose_tables(table_dir: Path) -> DatasetError | None:
    """Read every table of ``table_dir`` and return the first problem found as a :class:`DatasetError`.

    Checks: valid JSON lists of objects with tokens; the fields of :data:`SCHEMA` present and of the
    right kind; every reference pointing to an existing record; every log named by a map record.
    Returns ``None`` when the tables are sound.
    """
    try:
        tables = {name: load_table(table_dir / f"{name}.json") for name in TABLES}
        tokens = {name: {r["token"] for r in recs} for name, recs in tables.items()}
        for name, fields in SCHEMA.items():
            reader = TableReader(table_dir, lambda t, tok: None)
            for rec in tables[name]:
                for key, spec in fields.items():
                    if isinstance(spec, str):
                        target, optional = spec[2:].rstrip("?"), spec.endswith("?")
                        tok = reader.field(name, rec, key, STR)
                        if not (optional and tok == "") and tok not in tokens[target]:
                            raise reader.dangling(name, rec, key, target, tok)
                    else:
                        reader.field(name, rec, key, spec)
        mapped = {t for rec in tables["map"] for t in rec["log_tokens"]}
        for rec in tables["log"]:
            if rec["token"] not in mapped:
                raise DatasetError(f"{table_dir / 'log.json'}: log {rec['token']} is named by no record of "
                                   f"map.json (field 'log_tokens'); every log needs its map")
    except DatasetError as err:
        return err
    return None


def load_nuscenes(dataroot: Path, version: str):
    """``nuscenes.nuscenes.NuScenes(version, dataroot)``, or one :class:`DatasetError` saying what is wrong."""
    from nuscenes.nuscenes import NuScenes

    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except Exception as err:  # noqa: BLE001 - the devkit raises anything from KeyError to bare Exception
        problem = diagnose_tables(Path(dataroot) / version)
        if problem is not None:
            raise problem from None
        raise DatasetError(f"nuscenes-devkit could not load {Path(dataroot) / version}: "
                           f"{type(err).__name__}: {err}") from err


class TableReader:
    """Field access on devkit records that names the table file, the record and the field on failure.

    Args:
        table_dir: ``<dataroot>/<version>``, for the messages.
        get: ``get(table, token) -> record``, raising ``KeyError`` for a token the table lacks
            (``NuScenes.get``).
    """

    def __init__(self, table_dir: Path, get: Callable[[str, str], dict]) -> None:
        self.table_dir, self._get = Path(table_dir), get

    def where(self, table: str, rec: dict) -> str:
        """``<table file>: record <token>``: how error messages name ``rec``."""
        return f"{self.table_dir / f'{table}.json'}: record {rec.get('token', '?')}"

    def field(self, table: str, rec: dict, key: str, spec: tuple = (None, "")) -> object:
        """``rec[key]``, checked by ``spec = (predicate, what is expected)``."""
        check, want = spec
        if key not in rec:
            raise DatasetError(f"{self.where(table, rec)} lacks the field '{key}'" + (f" ({want})" if want else ""))
        value = rec[key]
        if check is not None and not check(value):
            raise DatasetError(f"{self.where(table, rec)}: field '{key}' is {value!r:.80}, expected {want}")
        return value

    def dangling(self, table: str, rec: dict, key: str, target: str, token: object) -> DatasetError:
        """The :class:`DatasetError` (returned, not raised) for ``rec[key]`` naming a ``target`` ``token`` that
        ``target.json`` lacks."""
        return DatasetError(f"{self.where(table, rec)}: field '{key}' names {target} {token!r}, which "
                            f"{target}.json lacks (a dangling token: tables of different downloads or versions?)")

    def follow(self, table: str, rec: dict, key: str, target: str) -> dict:
        """The ``target`` record that ``rec[key]`` names."""
        token = self.field(table, rec, key, STR)
        try:
            return self._get(target, token)
        except KeyError:
            raise self.dangling(table, rec, key, target, token) from None


