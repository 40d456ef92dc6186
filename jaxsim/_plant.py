"""Mesh torque, the corrected plant vector field, and the plant's energy.

The vector field follows docs/model.md (the corrected model), not the paper's
printed equations; each departure is marked ``erratum N`` and listed in the README.
All functions are elementwise over the state components, so a state of shape (6, *batch)
with parameter leaves of shape (*batch) or () integrates a whole batch with the batch on
the minor (contiguous) axis, which is what XLA's CPU backend vectorises.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import _trig
from ._modes import mesh_deflections, mode_from_deflection, select_mode

CONTACT_LAWS = ("linear", "no_pull")


def mesh_torque(r3, r3dot, r4, p, params, contact_law: str = "linear", weights=None):
    """Mesh torque tau2 on the pendulum shaft [N m] for contact mode ``p``.

    Args:
        r3, r3dot, r4: mesh deflections [rad], [rad/s] (see ``mesh_deflections``).
        p: contact mode (0, 1, 2).
        params: ``Params``.
        contact_law: ``"linear"`` (spring + damper, paper's tau2) or ``"no_pull"``
            (Modelica ElastoBacklash-style: damping never exceeds the spring term, so the
            torque never changes sign within a contact and is continuous at contact onset).
        weights: optional smoothed mode indicators ``(w0, w1, w2)`` (``mode_weights``);
            when given they blend the contact torques and ``p`` is ignored.

    Returns:
        tau2 [N m]; the pendulum receives -tau2 and the pinion +tau2 / n (erratum 1).
    """
    kbar = params.K * params.r1 * params.r2
    cbar = params.C * params.r1 * params.r2
    spring_pos = kbar * r3
    spring_neg = kbar * r4
    damping = cbar * r3dot
    if contact_law == "linear":
        tau_pos = spring_pos + damping
        tau_neg = spring_neg + damping
    elif contact_law == "no_pull":
        tau_pos = jnp.maximum(0.0, spring_pos + jnp.minimum(spring_pos, damping))
        tau_neg = jnp.minimum(0.0, spring_neg + jnp.maximum(spring_neg, damping))
    else:
        raise ValueError(f"contact_law must be one of {CONTACT_LAWS}, got {contact_law!r}")
    if weights is not None:
        w0, _, w2 = weights
        return w0 * tau_pos + w2 * tau_neg
    return select_mode(p, tau_pos, jnp.zeros_like(tau_pos), tau_neg)


def friction_torque(omega, viscous, coulomb, omega_c):
    """Friction torque opposing a speed [N m]: viscous b omega plus Coulomb Tc tanh(omega / omega_c)."""
    return viscous * omega + coulomb * jnp.tanh(omega * (1.0 / omega_c))


def plant_rhs(x, u, p, params, *, contact_law: str = "linear", anti_drive_connected: bool = True, weights=None,
              friction: bool = False, disturbance=None):
    """Plant derivative for a given contact mode (docs/model.md, "Plant").

    Args:
        x: (6, *batch) state [theta1 rad, omega1 rad/s, theta_p rad, omega_p rad/s, i_d A, i_a A].
        u: (2, *batch) applied voltages [V_d, V_a] in V.
        p: (*batch) contact mode of ``x``.
        params: ``Params`` with leaves broadcastable to ``batch``.
        contact_law: see ``mesh_torque``.
        anti_drive_connected: False for the controllers whose anti-drive is open-circuit
            (d i_a = 0).
        weights: optional smoothed mode indicators (see ``mesh_torque``).
        friction: include the friction torques of ``Params`` (static; False: the preset's
            zero friction, skipped).
        disturbance: load torque on the pendulum shaft [N m] (*batch or scalar), or None.

    Returns:
        (6, *batch) time derivative of ``x``.
    """
    theta1, omega1, theta_p, omega_p, i_d, i_a = x
    v_d, v_a = u
    r3, r3dot, r4 = mesh_deflections(theta1, omega1, theta_p, omega_p, params)
    tau2 = mesh_torque(r3, r3dot, r4, p, params, contact_law, weights)
    n = params.r1 * (1.0 / params.r2)
    # Erratum 3: one rigid shaft, one inertia. Erratum 2: gravity in every mode.
    # Divisions by parameters are written as products with the reciprocal: XLA rewrites
    # x / c into x * (1 / c) when c is a broadcast scalar but not when c is per lane, so
    # the plain quotient rounds differently as a parameter is shared or batched (and as a
    # batch is sharded over devices); the explicit reciprocal rounds the same everywhere.
    inertia = params.m * params.l**2 + params.J_B + params.J_s
    # sin from jaxsim._trig: vectorised by XLA on a CPU, where jnp.sin is a scalar libm call
    # per element (a third of an RK4 step; measured in the module's docstring).
    gravity = params.m * params.g * params.l * _trig.sin(theta1)
    torque1 = gravity - tau2 + params.K2a * i_a  # erratum 1: -tau2
    torque_p = params.K2d * i_d + tau2 * (1.0 / n)  # erratum 1: +tau2/n
    if disturbance is not None:
        torque1 = torque1 + disturbance
    if friction:
        torque1 = torque1 - friction_torque(omega1, params.b1, params.Tc1, params.omega_c)
        torque_p = torque_p - friction_torque(omega_p, params.bp, params.Tcp, params.omega_c)
    d_omega1 = torque1 * (1.0 / inertia)
    d_omega_p = torque_p * (1.0 / params.J_p)
    # Erratum 4: back-EMF is proportional to speed.
    d_i_d = (v_d - params.R_d * i_d - params.K1d * omega_p) * (1.0 / params.L_d)
    if anti_drive_connected:
        d_i_a = (v_a - params.R_a * i_a - params.K1a * omega1) * (1.0 / params.L_a)
    else:
        d_i_a = jnp.zeros_like(d_i_d)
    return jnp.stack([omega1, d_omega1, omega_p, d_omega_p, d_i_d, d_i_a])


def energy(params, x):
    """Stored energy of the plant [J] (docs/model.md, "Energy").

    Args:
        params: ``Params``.
        x: (6, *batch) state.

    Returns:
        (*batch) kinetic + gravitational + mesh-spring + magnetic energy. With both
        voltages zero, dE/dt <= 0; with C = 0 and R_d = R_a = 0 it is conserved.
    """
    theta1, omega1, theta_p, omega_p, i_d, i_a = x
    r3, _, r4 = mesh_deflections(theta1, omega1, theta_p, omega_p, params)
    p = mode_from_deflection(r3, r4)
    n = params.r1 * (1.0 / params.r2)
    kbar = params.K * params.r1 * params.r2
    inertia = params.m * params.l**2 + params.J_B + params.J_s
    deflection = select_mode(p, r3, jnp.zeros_like(r3), r4)
    return (
        0.5 * inertia * omega1**2
        + 0.5 * params.J_p * omega_p**2
        + params.m * params.g * params.l * _trig.cos(theta1)
        + 0.5 * (kbar / n) * deflection**2
        + 0.5 * params.L_d * i_d**2
        + 0.5 * params.L_a * i_a**2
    )


__all__ = ["CONTACT_LAWS", "friction_torque", "mesh_torque", "plant_rhs", "energy"]
