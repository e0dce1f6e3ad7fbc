"""Config validation helpers: clear errors at construction time, outside jit.

Configs are frozen dataclasses whose ``__post_init__`` calls these checks. Flax and JAX
rebuild pytree dataclasses from traced or array leaves inside transformations; checks
are skipped for such values, so validation runs exactly once, on the concrete numbers a
user wrote.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """An invalid configuration value: the message names the field and the allowed range."""


def is_concrete_number(value: Any) -> bool:
    """True for Python and NumPy scalars (values a user typed), False for JAX arrays/tracers."""
    return isinstance(value, (bool, int, float, np.integer, np.floating, np.bool_))


def check_range(
    owner: str,
    name: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
) -> None:
    """Raise :class:`ConfigError` unless ``low <= value <= high`` (open ends if asked).

    Values that are not concrete numbers (JAX arrays, tracers) are not checked.
    """
    if not is_concrete_number(value):
        return
    if integer and not float(value).is_integer():
        raise ConfigError(f"{owner}.{name} must be an integer, got {value!r}")
    v = float(value)
    # No config field is meaningful at infinity (an infinite radius or size would put
    # inf/NaN into the simulation), so non-finite values are always rejected.
    ok = math.isfinite(v)
    ok = ok and (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise ConfigError(
            f"{owner}.{name} = {value!r} is outside the allowed range {lo}{low}, {high}{hi}"
        )


def check_choice(owner: str, name: str, value: Any, choices: tuple[Any, ...]) -> None:
    """Raise :class:`ConfigError` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ConfigError(f"{owner}.{name} = {value!r} is not one of {choices}")


def check_finite_array(
    owner: str, name: str, values: Any, low: float = -math.inf, high: float = math.inf
) -> None:
    """Raise :class:`ConfigError` unless every entry of ``values`` (a NumPy-convertible
    array of numbers) is finite and in ``[low, high]``; the message names the field, the
    range and the first bad entry."""
    array = np.asarray(values, np.float64)
    bad = ~np.isfinite(array) | (array < low) | (array > high)
    if np.any(bad):
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ConfigError(
            f"{owner}.{name}{list(index)} = {float(array[index])!r} is outside the allowed range "
            f"[{low}, {high}] (every entry must be finite and in range)"
        )


_PATH_COMPONENT = re.compile(r"[A-Za-z0-9._-]+")


def check_path_component(owner: str, name: str, value: Any, max_length: int = 128) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a safe single path component: a
    non-empty string of letters, digits, ``-``, ``_`` and ``.``, at most ``max_length``
    characters, and not ``.`` or ``..`` (so it names one entry inside a directory)."""
    ok = (
        isinstance(value, str)
        and len(value) <= max_length
        and _PATH_COMPONENT.fullmatch(value) is not None
        and value not in (".", "..")
    )
    if not ok:
        raise ConfigError(
            f"{owner}.{name} = {value!r} must be a non-empty name of at most {max_length} "
            "letters, digits, '-', '_' and '.' (one path component, not '.' or '..')"
        )
