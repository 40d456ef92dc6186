"""jaxsim._trig: the vectorised sin / cos of the gravity term, against numpy's libm.

float64 throughout except the float32 cases; the reference is numpy's sin / cos of the
same inputs in float64 (libm, correctly rounded to within 1 ulp).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsim import _trig


def _ulp_error(y, x, dtype, f):
    ref = f(x.astype(np.float64))
    spacing = np.spacing(np.abs(ref).astype(dtype)).astype(np.float64)
    return np.abs(np.asarray(y, np.float64) - ref) / spacing, np.abs(np.asarray(y, np.float64) - ref)


@pytest.mark.parametrize("name", ["sin", "cos"])
@pytest.mark.parametrize("limit, max_ulp", [(1.0, 1.0), (100.0, 1.0), (1.6e6, 2.0)])
def test_float64_within_stated_ulp_of_libm(name, limit, max_ulp):
    x = np.random.default_rng(11).uniform(-limit, limit, 200_000)
    y = jax.jit(getattr(_trig, name))(jnp.asarray(x))
    assert y.dtype == jnp.float64
    ulp, _ = _ulp_error(y, x, np.float64, getattr(np, name))
    assert ulp.max() <= max_ulp


@pytest.mark.parametrize("name", ["sin", "cos"])
def test_float32_within_stated_error_of_libm(name):
    rng = np.random.default_rng(12)
    x = rng.uniform(-1.0, 1.0, 200_000).astype(np.float32)
    y = jax.jit(getattr(_trig, name))(jnp.asarray(x))
    assert y.dtype == jnp.float32
    ulp, _ = _ulp_error(y, x, np.float32, getattr(np, name))
    assert ulp.max() <= 2.5
    # Further out: absolute error within eps max(1, |x|) (the argument's own rounding).
    x = rng.uniform(-8000.0, 8000.0, 200_000).astype(np.float32)
    _, err = _ulp_error(jax.jit(getattr(_trig, name))(jnp.asarray(x)), x, np.float32, getattr(np, name))
    assert np.all(err <= np.finfo(np.float32).eps * np.maximum(1.0, np.abs(x)))


def test_special_values():
    x = jnp.asarray([0.0, np.pi / 2, -np.pi / 2, np.pi, np.inf, -np.inf, np.nan])
    s, c = _trig.sin(x), _trig.cos(x)
    np.testing.assert_array_equal(np.asarray(s[:3]), [0.0, 1.0, -1.0])
    np.testing.assert_array_equal(np.asarray(c[0]), 1.0)
    assert abs(float(s[3])) < 1.3e-16 and float(c[3]) == -1.0
    assert np.all(np.isnan(np.asarray(s[4:]))) and np.all(np.isnan(np.asarray(c[4:])))


def test_derivatives_are_the_exact_identities():
    """The custom JVPs: d sin = cos, d cos = -sin, to every order, under grad / jacfwd / vmap."""
    x = jnp.linspace(-7.0, 7.0, 57)
    np.testing.assert_allclose(jax.vmap(jax.grad(_trig.sin))(x), np.cos(np.asarray(x)), rtol=0, atol=2.3e-16)
    np.testing.assert_allclose(jax.vmap(jax.grad(_trig.cos))(x), -np.sin(np.asarray(x)), rtol=0, atol=2.3e-16)
    second = jax.vmap(jax.grad(jax.grad(_trig.sin)))(x)
    np.testing.assert_allclose(second, -np.sin(np.asarray(x)), rtol=0, atol=2.3e-16)
    jac = jax.jacfwd(_trig.sin)(x)
    np.testing.assert_array_equal(np.asarray(jac), np.diag(np.asarray(_trig.cos(x))))
