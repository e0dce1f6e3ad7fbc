"""Round-trip frozen config dataclasses through plain JSON-able dicts.

Used to store the full configuration next to every checkpoint and exported policy, and
to detect a checkpoint written by an incompatible configuration: unknown fields and
values of the wrong type raise :class:`~rvojax.validation.ConfigError` naming the field.
Missing fields take their defaults, so partial dicts work (``--set 'stages=[{...}]'``).
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

import numpy as np

from rvojax.validation import ConfigError

T = TypeVar("T")


def to_dict(config: Any) -> Any:
    """A dataclass (nested, with tuples) as plain dicts, lists and scalars."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, (tuple, list)):
        return [to_dict(x) for x in config]
    if isinstance(config, np.generic):
        return config.item()
    if hasattr(config, "shape") and getattr(config, "shape", None) == ():
        return np.asarray(config).item()
    return config


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _decode(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _decode(options[0], value, where) if len(options) == 1 else value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        return tuple(_decode(item, v, f"{where}[{i}]") for i, v in enumerate(value))
    return _decode_scalar(tp, value, where)


def _decode_scalar(tp: Any, value: Any, where: str) -> Any:
    # JSON scalars of the wrong type would slip past the range checks (which skip
    # non-numbers) and fail later, far from the config; reject them here.
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is bool and not isinstance(value, bool):
        raise ConfigError(f"{where} must be true or false, got {value!r}")
    if tp is int:
        if number and float(value).is_integer():
            return int(value)
        raise ConfigError(f"{where} must be an integer, got {value!r}")
    if tp is float:
        if number:
            return float(value)
        raise ConfigError(f"{where} must be a number, got {value!r}")
    if tp is str and not isinstance(value, str):
        raise ConfigError(f"{where} must be a string, got {value!r}")
    return value


def from_dict(cls: type[T], data: Any, where: str | None = None) -> T:
    """Rebuild ``cls`` from :func:`to_dict` output, validating field names."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping, got {type(data).__name__}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {unknown}; known fields: {sorted(names)}")
    kwargs = {name: _decode(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    return cls(**kwargs)


def replace_path(config: T, path: str, value: Any) -> T:
    """``config`` with the dotted field ``path`` (e.g. ``"ppo.actor_lr"``) set to ``value``
    (a string is parsed to the field's type)."""
    return replace_paths(config, [(path, value)])


def replace_paths(config: T, items: Sequence[tuple[str, Any]]) -> T:
    """``config`` with every ``(dotted path, value)`` of ``items`` set, later ones winning.

    The fields of one section are replaced together, so a check between two of them
    (``EnvParams.respawn`` needs ``reset_on_collision=False``) sees their final values
    whatever order they came in. A section set whole replaces the section; only the items
    inside it that come later apply on top.
    """
    names = {f.name for f in dataclasses.fields(config)}
    changes: dict[str, Any] = {}
    nested: dict[str, list[tuple[str, Any]]] = {}
    for path, value in items:
        head, _, rest = path.partition(".")
        if head not in names:
            raise ConfigError(
                f"{type(config).__name__} has no field {head!r}; fields: {sorted(names)}"
            )
        if rest and not _is_section(getattr(config, head)):
            raise ConfigError(
                f"{type(config).__name__}.{head} is a value, not a config section: "
                f"cannot set {path!r}"
            )
        if rest:
            nested.setdefault(head, []).append((rest, value))
            continue
        if isinstance(value, str):
            value = _parse(_hints(type(config))[head], value, f"{type(config).__name__}.{head}")
        changes[head] = value
        nested.pop(head, None)
    for head, inner in nested.items():
        current = changes.get(head, getattr(config, head))
        if isinstance(current, tuple):
            changes[head] = _replace_in_sections(current, inner, type(config).__name__, head)
        else:
            changes[head] = replace_paths(current, inner)
    return dataclasses.replace(config, **changes) if changes else config


def _is_section(value: Any) -> bool:
    """A config, or a non-empty tuple of them (``TrainConfig.stages``)."""
    if isinstance(value, tuple):
        return bool(value) and all(dataclasses.is_dataclass(v) for v in value)
    return dataclasses.is_dataclass(value)


def _replace_in_sections(
    sections: tuple[Any, ...], items: Sequence[tuple[str, Any]], owner: str, field: str
) -> tuple[Any, ...]:
    """``sections`` (the tuple field ``owner.field``) with ``(index.dotted path, value)``
    items set, e.g. ``("2.iterations", "1200")`` on the third stage."""
    by_index: dict[int, list[tuple[str, Any]]] = {}
    for path, value in items:
        index_text, _, rest = path.partition(".")
        try:
            index = int(index_text)
        except ValueError:
            index = -1
        if not 0 <= index < len(sections) or not rest:
            raise ConfigError(
                f"{owner}.{field} has {len(sections)} entries: set a field of one as "
                f"'{field}.INDEX.FIELD' with INDEX 0-{len(sections) - 1}, "
                f"got {field + '.' + path!r}"
            )
        by_index.setdefault(index, []).append((rest, value))
    return tuple(
        replace_paths(section, by_index[i]) if i in by_index else section
        for i, section in enumerate(sections)
    )


def _parse(tp: Any, text: str, where: str) -> Any:
    import json

    origin = typing.get_origin(tp)
    options = (
        [a for a in typing.get_args(tp) if a is not type(None)]
        if origin in (typing.Union, types.UnionType)
        else [tp]
    )
    if text.lower() in ("none", "null") and len(options) < len(typing.get_args(tp) or [tp]):
        return None
    base = options[0]
    try:
        if base is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(text)
            return text.lower() in ("true", "1")
        if base is int:
            return int(text)
        if base is float:
            return float(text)
        if base is str:
            return text
        return _decode(base, json.loads(text), where)
    except ConfigError:
        raise  # already names the field and the reason (e.g. an unknown stage field)
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{where}: cannot parse {text!r} as {base}") from error
