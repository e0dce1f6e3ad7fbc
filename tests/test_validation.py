"""Config validation helpers: clear errors naming the field and the allowed range."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import ConfigError
from rvojax.validation import (
    check_choice,
    check_finite_array,
    check_path_component,
    check_range,
    is_concrete_number,
)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize("value", [1, 1.5, True, np.float32(2.0), np.int64(3), np.bool_(False)])
def test_concrete_numbers(value):
    assert is_concrete_number(value)


@pytest.mark.parametrize("value", [jnp.asarray(1.0), "1.0", None, [1.0]])
def test_not_concrete_numbers(value):
    assert not is_concrete_number(value)


@pytest.mark.parametrize(
    ("value", "kwargs", "ok"),
    [
        (0.0, dict(low=0.0), True),
        (0.0, dict(low=0.0, low_open=True), False),
        (1.0, dict(high=1.0), True),
        (1.0, dict(high=1.0, high_open=True), False),
        (-0.1, dict(low=0.0), False),
        (5.0, dict(low=0.0, high=4.0), False),
        (math.nan, dict(), False),
        (math.inf, dict(low=0.0, high=1e4), False),
        (math.inf, dict(low=0.0), False),  # infinity is never a valid config value
        (-math.inf, dict(low=-math.inf), False),
        (3, dict(low=1, integer=True), True),
        (3.0, dict(low=1, integer=True), True),
        (2.5, dict(low=1, integer=True), False),
    ],
)
def test_check_range(value, kwargs, ok):
    if ok:
        check_range("Owner", "field", value, **kwargs)
    else:
        with pytest.raises(ConfigError, match=r"Owner\.field"):
            check_range("Owner", "field", value, **kwargs)


def test_check_range_message_names_field_and_range():
    with pytest.raises(ConfigError) as exc:
        check_range("EnvParams", "dt", 0.0, 0.0, 1.0, low_open=True)
    assert str(exc.value) == "EnvParams.dt = 0.0 is outside the allowed range (0.0, 1.0]"
    with pytest.raises(ConfigError, match=r"Cfg\.n must be an integer, got 1\.5"):
        check_range("Cfg", "n", 1.5, integer=True)


def test_check_range_skips_traced_values():
    check_range("Owner", "field", jnp.asarray(-5.0), 0.0)  # arrays are not checked

    @jax.jit
    def f(x):
        check_range("Owner", "field", x, 0.0, 1.0)
        return x * 2

    assert float(f(jnp.asarray(7.0))) == 14.0


def test_check_choice():
    check_choice("Owner", "mode", "a", ("a", "b"))
    with pytest.raises(ConfigError, match=r"Owner\.mode = 'c' is not one of \('a', 'b'\)"):
        check_choice("Owner", "mode", "c", ("a", "b"))


def test_check_finite_array_names_the_first_bad_entry():
    check_finite_array("Owner", "points", [[0.0, 1.0], [2.0, -3.0]], -5.0, 5.0)
    check_finite_array("Owner", "points", np.zeros((0, 2)))  # empty: nothing to check
    for bad, where in (([[0.0, math.nan]], r"\[0, 1\] = nan"), ([1.0, 9.0], r"\[1\] = 9\.0")):
        with pytest.raises(ConfigError, match=rf"Owner\.points{where} .*\[-5.0, 5.0\]"):
            check_finite_array("Owner", "points", bad, -5.0, 5.0)
    with pytest.raises(ConfigError, match=r"Owner\.points\[0\] = inf"):
        check_finite_array("Owner", "points", [math.inf])  # infinite even without bounds


@pytest.mark.parametrize("value", ["run", "my-run_2.1", "..hidden", "x" * 128])
def test_check_path_component_accepts(value):
    check_path_component("Owner", "name", value)


@pytest.mark.parametrize(
    "value", ["", ".", "..", "a/b", "../x", "a\\b", "sp ace", "nul\x00", "x" * 129, 7, None]
)
def test_check_path_component_rejects(value):
    with pytest.raises(ConfigError, match=r"Owner\.name = .*one path component"):
        check_path_component("Owner", "name", value)
