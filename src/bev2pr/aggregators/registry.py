"""Name → class registry of aggregators, with lazy discovery of entry-point plugins."""
from __future__ import annotations

import inspect
import re
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any, TypeVar

from torch import nn

from bev2pr.errors import Bev2prError
from bev2pr.utils.warn import warn

ENTRY_POINT_GROUP = "bev2pr.aggregators"

T = TypeVar("T", bound=type[nn.Module])

_BUILTINS: dict[str, type[nn.Module]] = {}
_PLUGINS: dict[str, type[nn.Module]] = {}
_PLUGIN_ORIGIN: dict[str, str] = {}
_FAILED: dict[str, str] = {}  # name → why the plugin of that name is unavailable
_plugins_loaded = False


class AggregatorNotFoundError(Bev2prError, KeyError):
    """An aggregator name that is not available; the message says why and lists the valid names."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


_ENTRY_VALUE = re.compile(r"[A-Za-z_][\w.]*\s*:\s*[A-Za-z_][\w.]*")


def _normalise(name: str) -> str:
    return name.strip().lower().replace("-", "_")


def register_aggregator(name: str, title: str | None = None, paper_640: dict | None = None) -> Callable[[T], T]:
    """Class decorator: register an aggregator under ``name`` (case-insensitive), with its metadata.

    Args:
        name: the registry name (``create_aggregator(name, ...)``, a config's ``aggregator:``).
        title: how tables name it (the paper's spelling, e.g. ``"Conv-AP"``); stored as the class attribute
            ``title``. Default: ``name``.
        paper_640: the options that give the paper's 640-d descriptor from EfficientNet-B0's map at 256×704
            input (8×22, 320 or 1280 channels); stored as the class attribute ``paper_640``. Default: ``{}``.

    Used by bev2pr's built-ins; plugins use the ``bev2pr.aggregators`` entry point group instead and may set
    the same two class attributes (:func:`aggregator_title`, :func:`paper_640_options` read them).
    Registering a name twice is an error.
    """
    key = _normalise(name)

    def decorator(cls: T) -> T:
        if key in _BUILTINS and _BUILTINS[key] is not cls:
            raise Bev2prError(f"aggregator name {key!r} is already registered to {_BUILTINS[key].__qualname__}")
        if title is not None:
            cls.title = title
        if paper_640 is not None:
            cls.paper_640 = dict(paper_640)
        _BUILTINS[key] = cls
        return cls

    return decorator


def builtin_aggregators() -> dict[str, type[nn.Module]]:
    """``{name: class}`` of bev2pr's own aggregators, sorted by name (no plugin is loaded)."""
    return dict(sorted(_BUILTINS.items()))


def aggregator_title(name: str) -> str:
    """How tables name the aggregator ``name``: its class attribute ``title`` (the paper's spelling for the
    built-ins, e.g. ``Conv-AP``), else ``name`` itself (also for a name that is not available)."""
    cls = _all().get(_normalise(name)) if isinstance(name, str) else None
    title = getattr(cls, "title", None)
    return title if isinstance(title, str) and title else str(name)


def paper_640_options(name: str) -> dict:
    """The options of ``name`` that give the paper's 640-d descriptor: its class attribute ``paper_640`` (a
    copy), else ``{}``: ``create_aggregator(name, C, out_dim=640, **paper_640_options(name))``.

    Raises:
        AggregatorNotFoundError: an unknown name (as :func:`get_aggregator_class`).
    """
    options = getattr(get_aggregator_class(name), "paper_640", None)
    return dict(options) if isinstance(options, dict) else {}


def _distribution(ep) -> str:
    dist = getattr(ep, "dist", None)
    name = getattr(dist, "name", None) if dist is not None else None
    return f"package {name!r}" if name else "an unknown package"


def load_plugins(reload: bool = False) -> dict[str, str]:
    """Import the aggregators declared in the ``bev2pr.aggregators`` entry point group.

    Called implicitly on first use of the registry; call it with ``reload=True`` after installing a
    plugin into a running interpreter. A plugin that fails in any way — its import raises anything,
    ``SystemExit`` included; its value is not ``module:Class``; it names no ``nn.Module`` class; its
    name is taken — is skipped with a warning naming the entry point, its package and the error, and
    asking for it by name says why. Loading always completes and is idempotent: a ``KeyboardInterrupt``
    raised while importing a plugin marks that plugin as failed, the others still load, and then the
    interrupt is raised again. Returns ``{name: "module:Class"}`` of the plugins loaded.
    """
    global _plugins_loaded
    if _plugins_loaded and not reload:
        return dict(_PLUGIN_ORIGIN)
    plugins: dict[str, type[nn.Module]] = {}
    origin: dict[str, str] = {}
    failed: dict[str, str] = {}

    interrupted: KeyboardInterrupt | None = None

    def skip(key: str, text: str) -> None:
        failed.setdefault(key, text)
        warn(f"bev2pr aggregator {text}; it is skipped", RuntimeWarning)

    try:
        eps = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name)
    except Exception as exc:  # noqa: BLE001 - broken metadata of some installed package
        warn(f"bev2pr could not list aggregator plugins ({type(exc).__name__}: {exc}); only built-ins are "
             f"available", RuntimeWarning)
        eps = []
    for ep in eps:
        key = _normalise(ep.name)
        where = f"plugin {ep.name!r} ({ep.name} = {ep.value!r}) from {_distribution(ep)}"
        if key in _BUILTINS:
            # Not recorded as failed: the name still means the built-in.
            warn(f"bev2pr aggregator {where} is skipped: {key!r} is a built-in aggregator name and built-ins "
                 f"take precedence; rename the entry point", RuntimeWarning)
            continue
        if key in plugins:
            warn(f"bev2pr aggregator {where} is skipped: {key!r} is already provided by {origin[key]!r}",
                 RuntimeWarning)
            continue
        if not _ENTRY_VALUE.fullmatch(ep.value):
            skip(key, f"{where} is not of the form 'module:Class' (e.g. mypkg.aggregators:MyAgg)")
            continue
        try:
            cls = ep.load()
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - third-party code must not break the registry
            kind = "called sys.exit" if isinstance(exc, SystemExit) else type(exc).__name__
            skip(key, f"{where} failed to import: {kind}: {exc}")
            continue
        except KeyboardInterrupt as exc:  # load the rest, then let the interrupt through
            skip(key, f"{where} was interrupted while importing (KeyboardInterrupt)")
            interrupted = interrupted or exc
            continue
        if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
            skip(key, f"{where} points to {cls!r:.80}, not a torch.nn.Module class")
            continue
        plugins[key] = cls
        origin[key] = ep.value
    # Swap in the complete result at once: a failure above never leaves the registry half loaded.
    _PLUGINS.clear()
    _PLUGINS.update(plugins)
    _PLUGIN_ORIGIN.clear()
    _PLUGIN_ORIGIN.update(origin)
    _FAILED.clear()
    _FAILED.update({k: v for k, v in failed.items() if k not in plugins})
    _plugins_loaded = True
    if interrupted is not None:
        raise interrupted
    return dict(_PLUGIN_ORIGIN)


def plugin_errors() -> dict[str, str]:
    """``{name: why}`` of the declared plugins that could not be loaded."""
    load_plugins()
    return dict(_FAILED)


def _all() -> dict[str, type[nn.Module]]:
    load_plugins()
    return {**_PLUGINS, **_BUILTINS}


def _signature_mismatch(cls: type, in_channels: int, out_dim: int | None, kwargs: dict) -> bool:
    """Whether ``cls(in_channels, out_dim=..., **kwargs)`` fails to bind to the constructor's signature."""
    try:
        inspect.signature(cls).bind(in_channels, out_dim=out_dim, **kwargs)
    except TypeError:
        return True
    except ValueError:  # no signature available
        return False
    return False


def _call_text(in_channels: int, out_dim: int | None, kwargs: dict) -> str:
    return ", ".join([f"in_channels={in_channels}", f"out_dim={out_dim}", *(f"{k}={v!r}" for k, v in kwargs.items())])


def _options(cls: type) -> str:
    try:
        params = list(inspect.signature(cls).parameters.values())
    except ValueError:
        return "unknown"
    return ", ".join(str(p) for p in params) or "none"


def list_aggregators() -> list[str]:
    """Sorted names of every available aggregator: built-ins and loaded plugins."""
    return sorted(_all())


def is_aggregator(name: str) -> bool:
    """Whether ``name`` (case-insensitive, ``-`` same as ``_``) names an available aggregator, built-in or plugin."""
    return _normalise(name) in _all()


def get_aggregator_class(name: str) -> type[nn.Module]:
    """The class registered under ``name``.

    Raises:
        AggregatorNotFoundError: (a ``KeyError``) for an unknown name, or a plugin that failed to load,
            saying why and listing the valid names.
    """
    if not isinstance(name, str):
        raise TypeError(f"aggregator name must be a string, got {type(name).__name__} {name!r}")
    registry = _all()
    key = _normalise(name)
    if key not in registry:
        valid = f"available aggregators: {', '.join(sorted(registry))}"
        if key in _FAILED:
            raise AggregatorNotFoundError(f"aggregator {_FAILED[key]}; {valid}")
        raise AggregatorNotFoundError(f"unknown aggregator {name!r}; {valid}")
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
    if isinstance(in_channels, bool) or not isinstance(in_channels, int) or in_channels <= 0:
        raise Bev2prError(f"in_channels must be a positive int, got {in_channels!r}")
    if out_dim is not None and (isinstance(out_dim, bool) or not isinstance(out_dim, int) or out_dim <= 0):
        raise Bev2prError(f"out_dim must be a positive int or None (the aggregator's natural size), got {out_dim!r}")
    try:
        module = cls(in_channels, out_dim=out_dim, **kwargs)
    except TypeError as err:
        if not _signature_mismatch(cls, in_channels, out_dim, kwargs):
            raise
        raise TypeError(f"aggregator {name!r} ({cls.__module__}.{cls.__qualname__}) does not accept "
                        f"{_call_text(in_channels, out_dim, kwargs)}: {err}; its options: "
                        f"{_options(cls)}") from None
    dim = getattr(module, "out_dim", None)
    if not isinstance(dim, int):
        raise TypeError(
            f"aggregator {name!r} ({cls.__module__}.{cls.__qualname__}) has no integer attribute 'out_dim'; "
            f"see the contract in bev2pr.aggregators"
        )
    if out_dim is not None and dim != out_dim:
        raise Bev2prError(f"aggregator {name!r} was asked for out_dim={out_dim} but produces {dim}")
    return module
