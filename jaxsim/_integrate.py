"""One-step fixed-step integrators: pure functions ``step(f, t, y, dt, k1=None) -> y_next``.

``f(t, y)`` is the vector field; ``y`` any array (the closed loop passes (8, *batch)).
``k1``, when given, is ``f(t, y)`` already evaluated by the caller (the closed loop
evaluates its first stage itself, because the mode and voltages of that evaluation are
what a saved sample records), so no method evaluates the field at (t, y) twice.
"""

from __future__ import annotations

from typing import Callable


def euler_step(f: Callable, t, y, dt, k1=None):
    """Forward Euler: first order, one evaluation."""
    k1 = f(t, y) if k1 is None else k1
    return y + dt * k1


def heun_step(f: Callable, t, y, dt, k1=None):
    """Heun's method (explicit trapezoid): second order, two evaluations."""
    k1 = f(t, y) if k1 is None else k1
    k2 = f(t + dt, y + dt * k1)
    return y + (0.5 * dt) * (k1 + k2)


def rk4_step(f: Callable, t, y, dt, k1=None):
    """Classical fourth-order Runge-Kutta: four evaluations."""
    half = 0.5 * dt
    k1 = f(t, y) if k1 is None else k1
    k2 = f(t + half, y + half * k1)
    k3 = f(t + half, y + half * k2)
    k4 = f(t + dt, y + dt * k3)
    return y + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


INTEGRATORS = {"euler": euler_step, "heun": heun_step, "rk4": rk4_step}
METHODS: tuple[str, ...] = tuple(INTEGRATORS)
"""The ``method`` names ``simulate`` accepts."""
