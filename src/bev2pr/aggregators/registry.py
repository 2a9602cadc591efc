"""Name → class registry of aggregators, with lazy discovery of entry-point plugins."""
from __future__ import annotations

import warnings
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any, TypeVar

from torch import nn

ENTRY_POINT_GROUP = "bev2pr.aggregators"

T = TypeVar("T", bound=type[nn.Module])

_BUILTINS: dict[str, type[nn.Module]] = {}
_PLUGINS: dict[str, type[nn.Module]] = {}
_PLUGIN_ORIGIN: dict[str, str] = {}
_plugins_loaded = False


def _normalise(name: str) -> str:
    return name.strip().lower().replace("-", "_")


def register_aggregator(name: str) -> Callable[[T], T]:
    """Class decorator: register an aggregator under ``name`` (case-insensitive).

    Used by bev2pr's built-ins; plugins use the ``bev2pr.aggregators`` entry point group instead.
    Registering a name twice is an error.
    """
    key = _normalise(name)

    def decorator(cls: T) -> T:
        if key in _BUILTINS and _BUILTINS[key] is not cls:
            raise ValueError(f"aggregator name {key!r} is already registered to {_BUILTINS[key].__qualname__}")
        _BUILTINS[key] = cls
        return cls

    return decorator


def load_plugins(reload: bool = False) -> dict[str, str]:
    """Import the aggregators declared in the ``bev2pr.aggregators`` entry point group.

    Called implicitly on first use of the registry; call it with ``reload=True`` after installing a
    plugin into a running interpreter. Returns ``{name: "module:Class"}`` of the plugins loaded.
    """
    global _plugins_loaded
    if _plugins_loaded and not reload:
        return dict(_PLUGIN_ORIGIN)
    _PLUGINS.clear()
    _PLUGIN_ORIGIN.clear()
    _plugins_loaded = True
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        key = _normalise(ep.name)
        where = f"{ep.name} = {ep.value!r}"
        if key in _BUILTINS:
            warnings.warn(
                f"bev2pr aggregator plugin {where} is skipped: {key!r} is a built-in aggregator name and "
                f"built-ins take precedence; rename the entry point",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        if key in _PLUGINS:
            warnings.warn(
                f"bev2pr aggregator plugin {where} is skipped: {key!r} is already provided by "
                f"{_PLUGIN_ORIGIN[key]!r}",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        try:
            cls = ep.load()
        except Exception as exc:  # noqa: BLE001 - any failure of third-party code must not break us
            warnings.warn(
                f"bev2pr aggregator plugin {where} failed to import and is skipped: "
                f"{type(exc).__name__}: {exc}",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
            warnings.warn(
                f"bev2pr aggregator plugin {where} is skipped: it points to {cls!r}, not a torch.nn.Module class",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        _PLUGINS[key] = cls
        _PLUGIN_ORIGIN[key] = ep.value
    return dict(_PLUGIN_ORIGIN)


def _all() -> dict[str, type[nn.Module]]:
    load_plugins()
    return {**_PLUGINS, **_BUILTINS}


def list_aggregators() -> list[str]:
    """Sorted names of every available aggregator: built-ins and loaded plugins."""
    return sorted(_all())


def is_aggregator(name: str) -> bool:
    return _normalise(name) in _all()


def get_aggregator_class(name: str) -> type[nn.Module]:
    """The class registered under ``name``; raises ``KeyError`` listing the valid names."""
    registry = _all()
    key = _normalise(name)
    if key not in registry:
        raise KeyError(f"unknown aggregator {name!r}; available aggregators: {', '.join(sorted(registry))}")
    return registry[key]


def create_aggregator(name: str, in_channels: int, out_dim: int | None = None, **kwargs: Any) -> nn.Module:
    """Build the aggregator ``name`` for a ``(B, in_channels, H, W)`` feature map.

    Args:
        name: a name from :func:`list_aggregators` (case-insensitive, ``-`` = ``_``).
        in_channels: channel count ``C`` of the input feature map.
        out_dim: descriptor length ``D``; ``None`` keeps the aggregator's natural size.
        **kwargs: the aggregator's own options.

    Returns:
        A module mapping ``(B, C, H, W)`` to L2-normalised ``(B, D)``, with ``.out_dim == D``.
    """
    cls = get_aggregator_class(name)
    if not isinstance(in_channels, int) or in_channels <= 0:
        raise ValueError(f"in_channels must be a positive int, got {in_channels!r}")
    module = cls(in_channels, out_dim=out_dim, **kwargs)
    dim = getattr(module, "out_dim", None)
    if not isinstance(dim, int):
        raise TypeError(
            f"aggregator {name!r} ({cls.__module__}.{cls.__qualname__}) has no integer attribute 'out_dim'; "
            f"see the contract in bev2pr.aggregators"
        )
    if out_dim is not None and dim != out_dim:
        raise ValueError(f"aggregator {name!r} was asked for out_dim={out_dim} but produces {dim}")
    return module
