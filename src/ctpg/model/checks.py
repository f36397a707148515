"""One way to refuse a bad value: an error that names the owner, the field and the reason.

Library objects check their own invariants (in ``__post_init__`` or
``__check_init__``) with :func:`invalid`; the error keeps ``field``, ``reason`` and
``value`` as attributes, so the config layer can re-word it with the config key
(``solver.rtol: must be > 0, got -0.001``) without checking the rule a second time.

:func:`section_from_dict` builds a settings dataclass from a plain table (a TOML table, keyword
arguments) and refuses unknown keys and wrong types as :class:`ConfigError`, naming the key. It
lives here, at the bottom, so that a system's factory (which takes plain keyword arguments) can
check its own tables without knowing the config layer above.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from ctpg.errors import ConfigError

E = TypeVar("E", bound=ValueError)

_MISSING = object()


def invalid(cls: type[E], owner: str, field: str, reason: str, value: Any = _MISSING) -> E:
    """``cls("owner.field: reason, got value")`` with ``.field``, ``.reason``, ``.value`` set."""
    got = "" if value is _MISSING else f", got {value!r}"
    exc = cls(f"{owner}.{field}: {reason}{got}")
    exc.field, exc.reason, exc.value = field, reason, value  # type: ignore[attr-defined]
    exc.got = got  # type: ignore[attr-defined]
    return exc


def require(ok: bool, cls: type[ValueError], owner: str, field: str, reason: str, value: Any = _MISSING) -> None:
    """Raise :func:`invalid` unless ``ok``."""
    if not ok:
        raise invalid(cls, owner, field, reason, value)


def reworded(exc: BaseException, prefix: str, rename: dict[str, str] | None = None) -> str | None:
    """``exc``'s message with its owner replaced by ``prefix`` (e.g. a config section), or None
    when ``exc`` was not raised by :func:`invalid`."""
    field = getattr(exc, "field", None)
    if field is None:
        return None
    key = (rename or {}).get(field, field)
    return f"{prefix}.{key}: {exc.reason}{exc.got}"  # type: ignore[attr-defined]


def field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def coerce(path: str, value: Any, hint: Any) -> Any:
    """Check ``value`` against a field type (int, float, bool, str, list[...], X | None, dict)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if value is None else coerce(path, value, args[0])
    if origin is dict or hint is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        return dict(value)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__} {value!r}")
        return [coerce(f"{path}[{i}]", v, item) for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {hint!r} at {path}")  # pragma: no cover


def section_from_dict(cls: type, data: Any, path: str) -> Any:
    """Build the dataclass ``cls`` from the table ``data`` at config path ``path``.

    Unknown keys and wrong types are :class:`ConfigError`; an error the object raises
    itself (:func:`ctpg.model.checks.invalid`) is re-worded with the key. Problem modules
    use this for their own tables (e.g. the missile's ``[problem.policy]``).
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{path}] must be a table")
    hints = typing.get_type_hints(cls)
    keys = field_names(cls)
    values = {}
    for key, value in data.items():
        if key not in keys:
            raise ConfigError(f"unknown config key {path}.{key}; known in [{path}]: {', '.join(sorted(keys))}")
        values[key] = coerce(f"{path}.{key}", value, hints[key])
    try:
        return cls(**values)
    except ValueError as exc:
        raise ConfigError(reworded(exc, path) or f"{path}: {exc}") from None
