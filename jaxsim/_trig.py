"""sin and cos that XLA's CPU backend vectorises: the pendulum's gravity term.

``jnp.sin`` on a CPU lowers to a call of the C library's scalar ``sin`` for every
element: measured on the 2-core Xeon (float64, 2048 lanes, one core), 4.1 ns per
element against 0.09 ns for an addition, so the four ``sin(theta1)`` of an RK4 step were
about a third of the whole step. The functions here are the classic range reduction and
polynomial kernels (fdlibm's ``__kernel_sin`` / ``__kernel_cos`` coefficients in float64,
Cephes' ``sinf`` / ``cosf`` ones in float32) written as elementwise jnp operations, which
XLA vectorises along the batch: 1.4 ns per element measured the same way
(``benchmarks/bench_roofline.py`` measures both), the whole simulation 1.3-1.4x faster.

Accuracy (``tests/test_trig.py`` checks it against numpy's libm): float64 within 1 ulp
of the correctly rounded value for |x| <= 100 rad and 2 ulp up to 1.6e6 rad (beyond the
default divergence bound of 1e6), beyond that an absolute error below ``eps |x|``, the
size of the argument's own rounding; float32 within 2.5 ulp for |x| <= 1 rad and an
absolute error below ``eps max(1, |x|)`` up to 8000 rad (the reduction is float32 too:
near a zero of sin the relative error grows, the absolute one does not). NaN and +-inf
give NaN.

Both are ``jax.custom_jvp``: the derivative of one is the other, so gradients, Jacobians
and linearisations see the exact derivative identities (not the derivative of a
polynomial).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# float64: pi/2 in three 33-bit pieces (fdlibm's pio2_1, pio2_2, pio2_3): n * piece is
# exact for |n| < 2**20, i.e. |x| < 1.6e6.
_PIO2_64 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21)
_S64 = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C64 = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
# float32: Cephes' pi/4 pieces (DP1, DP2, DP3) doubled.
_PIO2_32 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_S32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_C32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _kernels(x):
    """(sin r, cos r, quadrant) with x = r + n pi/2, |r| <= pi/4, quadrant = n mod 4."""
    wide = jnp.dtype(x.dtype) == jnp.dtype(jnp.float64)
    p1, p2, p3 = _PIO2_64 if wide else _PIO2_32
    n = jnp.round(x * (2.0 / np.pi))
    r = ((x - n * p1) - n * p2) - n * p3
    z = r * r
    if wide:
        s1, s2, s3, s4, s5, s6 = _S64
        c1, c2, c3, c4, c5, c6 = _C64
        sin_r = r + (z * r) * (s1 + z * (s2 + z * (s3 + z * (s4 + z * (s5 + z * s6)))))
        w = z * z
        tail = z * (c1 + z * (c2 + z * c3)) + w * w * (c4 + z * (c5 + z * c6))
        hz = 0.5 * z
        head = 1.0 - hz
        cos_r = head + (((1.0 - head) - hz) + z * tail)  # fdlibm's form: 1 - z/2 rounded once
    else:
        s1, s2, s3 = _S32
        c1, c2, c3 = _C32
        sin_r = r + (z * r) * (s1 + z * (s2 + z * s3))
        cos_r = (1.0 - 0.5 * z) + (z * z) * (c1 + z * (c2 + z * c3))
    # n is an integer-valued float; |n| < 2**31 wherever the result is meaningful.
    quadrant = jnp.bitwise_and(n.astype(jnp.int32), 3)
    return sin_r, cos_r, quadrant


def _from_quadrant(sin_r, cos_r, quadrant):
    v = jnp.where(jnp.bitwise_and(quadrant, 1) == 1, cos_r, sin_r)
    return jnp.where(quadrant >= 2, -v, v)


def _check(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating) or x.dtype not in (jnp.float32, jnp.float64):
        x = x.astype(jnp.result_type(float))
    return x


@jax.custom_jvp
def sin(x):
    """sin(x) for float32 / float64 arrays [x in rad], vectorised by XLA (see the module docstring)."""
    x = _check(x)
    return _from_quadrant(*_kernels(x))


@jax.custom_jvp
def cos(x):
    """cos(x) for float32 / float64 arrays [x in rad], vectorised by XLA (see the module docstring)."""
    x = _check(x)
    s, c, q = _kernels(x)
    return _from_quadrant(s, c, jnp.bitwise_and(q + 1, 3))


@sin.defjvp
def _sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return sin(x), cos(x) * dx


@cos.defjvp
def _cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return cos(x), -sin(x) * dx


__all__ = ["sin", "cos"]
