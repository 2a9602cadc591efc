"""Config objects in checkpoints: stored as plain values, so that ``torch.load(weights_only=True)`` reads them."""
from __future__ import annotations

import dataclasses
import inspect
from typing import Any, TypeVar

T = TypeVar("T")


def as_config(cls: type[T], value: Any, name: str) -> T:
    """``value`` as an instance of the dataclass ``cls``: the instance itself, or its fields as a mapping."""
    if isinstance(value, cls):
        return value
    if isinstance(value, dict):
        try:
            return cls(**value)
        except TypeError as err:
            fields = ", ".join(f.name for f in dataclasses.fields(cls))
            raise TypeError(f"{name} must be a {cls.__name__} or a mapping of its fields ({fields}): {err}") from None
    raise TypeError(f"{name} must be a {cls.__name__} or a mapping of its fields, got {type(value).__name__}")


def plain(value: Any) -> Any:
    """Dataclasses → dicts, tuples → lists, recursively: what a checkpoint can hold for ``weights_only``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def init_args(cls: type) -> tuple[str, ...]:
    """The names of ``cls.__init__``'s parameters, ``self`` left out."""
    return tuple(inspect.signature(cls.__init__).parameters)[1:]
