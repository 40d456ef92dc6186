"""One-step fixed-step integrators: pure functions ``step(f, t, y, dt) -> y_next``.

``f(t, y)`` is the vector field; ``y`` any array (the closed loop passes (8, *batch)).
Each method also lists its stage offsets ``c`` (fractions of dt), so callers know where
the vector field is evaluated.
"""

from __future__ import annotations

from typing import Callable


def euler_step(f: Callable, t, y, dt):
    """Forward Euler: first order, one evaluation."""
    return y + dt * f(t, y)


def heun_step(f: Callable, t, y, dt):
    """Heun's method (explicit trapezoid): second order, two evaluations."""
    k1 = f(t, y)
    k2 = f(t + dt, y + dt * k1)
    return y + (0.5 * dt) * (k1 + k2)


def rk4_step(f: Callable, t, y, dt):
    """Classical fourth-order Runge-Kutta: four evaluations."""
    half = 0.5 * dt
    k1 = f(t, y)
    k2 = f(t + half, y + half * k1)
    k3 = f(t + half, y + half * k2)
    k4 = f(t + dt, y + dt * k3)
    return y + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


INTEGRATORS = {"euler": euler_step, "heun": heun_step, "rk4": rk4_step}
METHODS: tuple[str, ...] = tuple(INTEGRATORS)
"""The ``method`` names ``simulate`` accepts."""
