"""Contact mode of the gear mesh (paper, Algorithm 1).

Written elementwise, so every argument may carry any (broadcastable) batch shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

POSITIVE_CONTACT = 0
GAP = 1
NEGATIVE_CONTACT = 2
MODE_NAMES = ("positive contact", "gap", "negative contact")


def mesh_deflections(theta1, omega1, theta_p, omega_p, params):
    """Mesh deflection in motor radians and its rate.

    Args:
        theta1, omega1: pendulum angle [rad] and rate [rad/s].
        theta_p, omega_p: pinion angle [rad] and rate [rad/s].
        params: ``Params``.

    Returns:
        ``(r3, r3dot, r4)``: r3 = n theta1 - theta_p [rad], its rate [rad/s], and
        r4 = r3 + B / r2 [rad] (paper, Section 2).
    """
    # Products with the reciprocal of r2, not quotients: see the note in _plant.plant_rhs.
    inv_r2 = 1.0 / params.r2
    n = params.r1 * inv_r2
    r3 = n * theta1 - theta_p
    r3dot = n * omega1 - omega_p
    return r3, r3dot, r3 + params.B * inv_r2


def select_mode(p, if_positive, if_gap, if_negative):
    """The value of the active contact mode, elementwise: the one place modes are selected.

    Args:
        p: int32 contact mode (0 positive contact, 1 gap, 2 negative contact), any shape.
        if_positive, if_gap, if_negative: values for each mode, broadcastable with ``p``.

    Returns:
        ``if_positive`` where p = 0, ``if_gap`` where p = 1, ``if_negative`` where p = 2.

    Every branch is computed (as any select under vmap): the caller keeps each one finite.

    Nested ``jnp.where`` (two elementwise selects): benchmarks/bench_mode_select.py times
    the whole 20 s default scenario with each construct in this one place (batch 1024 and
    4096, float64 and float32). ``lax.select_n`` on the integer mode compiles to as many
    kernels (82 and 109 on the preset's program, without friction) and runs within the
    machine's noise of it (0.96-1.32x in the run of 2026-12-21 18:10, 0.83-1.16x in two
    earlier runs with the friction terms, on a 2-core AMD EPYC, either side of 1);
    ``jnp.select`` always adds kernels (84 and 111; 103 and 130 with the friction terms: it
    lowers to an argmax over the stacked conditions, then ``select_n``) and ran 1.09-1.53x
    slower (1.0-1.58x before).
    """
    return jnp.where(p == POSITIVE_CONTACT, if_positive, jnp.where(p == NEGATIVE_CONTACT, if_negative, if_gap))


def mode_from_deflection(r3, r4) -> jax.Array:
    """Contact mode from the deflections: 0 if r3 >= 0, else 2 if r4 <= 0, else 1.

    This is Algorithm 1 with its inequalities divided by r2 > 0:
    r1 theta1 >= r2 theta_p  <=>  r3 >= 0, and r1 theta1 <= r2 theta_p - B  <=>  r4 <= 0.
    The boundaries belong to the contact modes. With B = 0 there is no gap mode.
    """
    p = jnp.where(r3 >= 0, POSITIVE_CONTACT, jnp.where(r4 <= 0, NEGATIVE_CONTACT, GAP))
    return p.astype(jnp.int32)


def contact_mode(theta1, theta_p, params) -> jax.Array:
    """Contact mode p (Algorithm 1) from the pendulum angle and the pinion angle.

    Args:
        theta1: pendulum angle [rad], any shape.
        theta_p: pinion angle [rad], broadcastable with ``theta1``.
        params: ``Params`` (uses r1, r2, B).

    Returns:
        int32 array: 0 positive contact, 1 backlash gap, 2 negative contact.
    """
    r3, _, r4 = mesh_deflections(theta1, 0.0, theta_p, 0.0, params)
    return mode_from_deflection(r3, r4)


def mode_weights(r3, r4, temperature):
    """Smoothed contact-mode indicators (w0, w1, w2), exact as ``temperature`` -> 0.

    w0 = sigmoid(r3 / T) and w2 = sigmoid(-r4 / T) approach the indicators of r3 > 0 and
    r4 < 0; w1 = 1 - w0 - w2 is the gap's share. Because r4 >= r3, w0 + w2 <= 1, so all
    three lie in [0, 1] and sum to 1. With B = 0, w1 = 0 identically.

    Args:
        r3, r4: mesh deflections [rad] (motor side).
        temperature: T [rad], the deflection over which a switch is blended. Much smaller
            than the gap B / r2 keeps the gap mode distinct.

    Returns:
        ``(w0, w1, w2)``, each broadcast to the shape of ``r3``.
    """
    inv = 1.0 / temperature  # a product, as in _plant.plant_rhs
    w0 = jax.nn.sigmoid(r3 * inv)
    w2 = jax.nn.sigmoid(-r4 * inv)
    return w0, 1.0 - w0 - w2, w2
