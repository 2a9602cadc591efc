"""Every public class and function of bev2pr, and every public method of its classes, has a docstring.

Exempt: a method that overrides a documented method of a base class (Lightning hooks, ``nn.Module.forward``,
torchmetrics' ``update`` / ``compute``, prediction writers' ``write_on_*``, …): the base class fixes its meaning.
"""
from __future__ import annotations

import dataclasses
import enum
import functools
import importlib
import inspect
import pkgutil
import re
from pathlib import Path

from torch import nn

import bev2pr


def _doc(obj) -> str:
    return (getattr(obj, "__doc__", None) or "").strip()


def _function(attr):
    """The Python function behind a class attribute (method, static or class method, property getter), else None."""
    if isinstance(attr, (staticmethod, classmethod)):
        attr = attr.__func__
    elif isinstance(attr, property):
        attr = attr.fget
    elif isinstance(attr, functools.cached_property):
        attr = attr.func
    return attr if inspect.isfunction(inspect.unwrap(attr)) else None


def _generated_doc(cls: type) -> bool:
    """Whether the class docstring is one Python wrote itself: a dataclass's or namedtuple's signature, Enum's."""
    if dataclasses.is_dataclass(cls) or (issubclass(cls, tuple) and hasattr(cls, "_fields")):
        return re.fullmatch(rf"{re.escape(cls.__name__)}\(.*\)", _doc(cls), re.S) is not None
    return issubclass(cls, enum.Enum) and _doc(cls) == "An enumeration."


def _documented_in_base(cls: type, name: str) -> bool:
    """Whether ``cls.name`` overrides a method of a base class that has a docstring."""
    for base in cls.__mro__[1:]:
        attr = vars(base).get(name)
        fn = _function(attr) if attr is not None else None
        if fn is None and inspect.isroutine(attr):  # methods of C base classes
            fn = attr
        if fn is not None and _doc(fn):
            return True
    return False


def _undocumented_methods(cls: type) -> list[str]:
    """Public methods defined in ``cls`` without a docstring, documented overrides excepted."""
    out = []
    for name, attr in vars(cls).items():
        fn = _function(attr)
        if name.startswith("_") or fn is None or _doc(fn) or _documented_in_base(cls, name):
            continue
        out.append(name)
    return out


@functools.lru_cache(maxsize=1)
def _modules() -> tuple[list, list[str]]:
    """Every module of bev2pr, imported, and the import errors (``name: error``)."""
    errors: list[str] = []
    modules = []
    for info in pkgutil.walk_packages(bev2pr.__path__, "bev2pr.", onerror=lambda name: errors.append(name)):
        try:
            modules.append(importlib.import_module(info.name))
        except Exception as err:  # noqa: BLE001 - reported below, whatever it is
            errors.append(f"{info.name}: {type(err).__name__}: {err}")
    return modules, errors


def _where(obj) -> str:
    try:
        path = Path(inspect.getsourcefile(obj)).resolve()
        line = inspect.getsourcelines(obj)[1]
    except (OSError, TypeError):
        return "?"
    root = Path(bev2pr.__file__).resolve().parents[2]  # the checkout, for a src layout
    return f"{path.relative_to(root) if path.is_relative_to(root) else path}:{line}"


def test_every_module_imports():
    modules, errors = _modules()
    assert not errors, "bev2pr modules that do not import:\n  " + "\n  ".join(errors)
    assert len(modules) > 10


def test_public_api_has_docstrings():
    missing = []
    for mod in _modules()[0]:
        for name, obj in vars(mod).items():
            if name.startswith("_") or getattr(obj, "__module__", None) != mod.__name__:
                continue
            if inspect.isclass(obj):
                if not _doc(obj) or _generated_doc(obj):
                    missing.append(f"{mod.__name__}.{name}  ({_where(obj)})")
                for method in _undocumented_methods(obj):
                    fn = _function(vars(obj)[method])
                    missing.append(f"{mod.__name__}.{name}.{method}  ({_where(fn)})")
            elif callable(obj) and inspect.isfunction(inspect.unwrap(obj)) and not _doc(obj):
                missing.append(f"{mod.__name__}.{name}  ({_where(obj)})")
    assert not missing, f"{len(missing)} public classes / functions / methods lack a docstring:\n  " + \
        "\n  ".join(missing)


def test_checker_exempts_only_documented_overrides():
    class Base(nn.Module):
        def step(self):
            """Documented here."""

        def bare(self):
            pass

    class Child(Base):
        def forward(self, x):  # nn.Module.forward is documented
            return x

        def step(self):
            pass

        def bare(self):
            pass

        def new(self):
            pass

        @property
        def size(self):
            return 1

        @staticmethod
        def helper():
            pass

        def _private(self):
            pass

    assert sorted(_undocumented_methods(Child)) == ["bare", "helper", "new", "size"]
