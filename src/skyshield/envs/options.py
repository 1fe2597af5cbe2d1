"""Typed options of the environments, given as dataclasses or plain dicts (from TOML/YAML)."""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, TypeVar, cast

from skyshield.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


def coerce_options(cls: type[T], value: T | dict[str, Any] | None, name: str) -> T:
    """``cls()`` for ``None``, ``value`` itself for an instance, else ``cls(**value)`` checked.

    Unknown keys, wrong types and non-finite numbers raise :class:`ConfigError` naming
    ``name.field``.
    """
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if not isinstance(value, dict):
        raise ConfigError(f"{name}: expected a table of options, got {type(value).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, item in value.items():
        if key not in fields:
            raise ConfigError(
                f"{name}.{key}: unknown option (allowed: {', '.join(sorted(fields))})"
            )
        default = fields[key].default
        if isinstance(default, bool):
            if not isinstance(item, bool):
                raise ConfigError(f"{name}.{key}: must be true or false, got {item!r}")
        elif isinstance(item, bool) or not isinstance(item, int | float):
            raise ConfigError(f"{name}.{key}: must be a number, got {item!r}")
        elif not math.isfinite(item):
            raise ConfigError(f"{name}.{key}: must be finite, got {item!r}")
    # Every option has a default (never MISSING): its type converts the value.
    return cls(
        **{
            k: (v if isinstance(v, bool) else type(cast(Any, fields[k].default))(v))
            for k, v in value.items()
        }
    )
