"""Switchable simulator rules: how a boolean field of the parameters turns a rule on.

The simulator's optional rules (the authors'-simulator conditions of
:meth:`rvojax.env.EnvParams.authors`: one-sided turn clip, rounding, ...) are boolean
fields of the parameter pytree. Where such a flag is a concrete Python bool, the usual
case, :func:`when` decides at trace time, so a rule that is off leaves the compiled
program exactly as it is without the rule (no select that could change how XLA fuses
and rounds the arithmetic around it). A traced flag (parameters ``vmap``-ed over
conditions) selects with ``jnp.where`` instead; both give the same values.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# The authors' simulator rounds with ``np.round(x, 2)``: scale by 100, round half to even,
# scale back. ``jnp.round`` with ``decimals`` computes the same.
AUTHORS_DECIMALS = 2


def is_static(flag: bool | Array) -> bool:
    """Whether ``flag`` is a concrete Python/NumPy bool (decidable at trace time)."""
    return isinstance(flag, (bool, np.bool_))


def when(flag: bool | Array, transform: Callable[[Array], Array], x: Array) -> Array:
    """``transform(x)`` where ``flag`` holds, else ``x`` (shapes unchanged).

    A Python bool ``flag`` picks one branch while tracing; a traced ``()`` bool selects
    elementwise with ``jnp.where``.
    """
    if is_static(flag):
        return transform(x) if flag else x
    return jnp.where(flag, transform(x), x)


def unless(flag: bool | Array, transform: Callable[[Array], Array], x: Array) -> Array:
    """``transform(x)`` where ``flag`` does not hold, else ``x`` (see :func:`when`)."""
    if is_static(flag):
        return x if flag else transform(x)
    return jnp.where(flag, x, transform(x))


def round_hundredths(x: Array) -> Array:
    """``x`` rounded to 0.01, as ``np.round(x, 2)`` (half to even)."""
    return jnp.round(x, AUTHORS_DECIMALS)
