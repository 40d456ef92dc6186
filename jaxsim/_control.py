"""The controllers: the switched drive / anti-drive PID (paper, Algorithm 2), the drive-only
baseline, and two industrial backlash compensations (preload, backlash inverse).

The mode controllers act on one error e = r - theta1 and share one running integral q and
one derivative-filter state xf (docs/model.md, "Controller"); only their gains differ.
Everything is elementwise: gains arrive mode-first, ``kp[k]`` of shape (*batch).

What the controller sees is the *measured* pendulum and pinion angles (the plant's own
angles unless a sensor model adds noise and encoder quantisation), and its mode
detection (Algorithm 1) uses its own backlash estimate ``Gains.B_hat`` (by default the
plant's B): with a perfect sensor and B_hat = B it picks the plant's mode.

Controllers (docs/model.md gives the equations):

* ``"switched"``: Algorithm 2. V_d = pid_0 in p = 0, 1 and pid_2 in p = 2; V_a = pid_1 in
  the gap, 0 in contact.
* ``"drive_only"``: V_d = pid_0 in every mode; the anti-drive is open-circuit.
* ``"preload"``: V_d = pid_0; the anti-drive holds a constant bias torque ``preload``
  against the drive, V_a = R_a preload / K2a (its stall current for that torque), so
  that the drive must push the pendulum against it and the mesh stays on one flank.
* ``"backlash_inverse"``: V_d = pid_0 + k_bi d_gap inside the estimated gap, where d_gap
  is the estimated distance to the flank the PID command pushes toward (r4_hat for a
  positive command, r3_hat for a negative one; motor radians): when the command
  reverses, the term jumps by about k_bi times the gap, driving the pinion across it;
  the anti-drive is open-circuit.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._modes import GAP, mesh_deflections, mode_from_deflection, mode_weights, select_mode

CONTROLLERS = ("switched", "drive_only", "preload", "backlash_inverse")
ANTI_WINDUP = ("clamp", "back_calculation")

# Controllers whose anti-drive is driven (the others leave it open-circuit: d i_a = 0).
ANTI_DRIVE_CONTROLLERS = ("switched", "preload")


def pid_commands(e, q, xf, p, kp, ki, kd, n_filter, *, controller: str, weights=None):
    """Unsaturated voltage commands of the switched PID or of the drive-only PID.

    Args:
        e: tracking error r - theta1 [rad].
        q: integral of the error [rad s].
        xf: derivative-filter state [rad]; Kd N (e - xf) is the filtered derivative.
        p: contact mode (Algorithm 1), as the controller estimates it.
        kp, ki, kd: (3, *batch) gains per mode [V/rad, V/(rad s), V s/rad].
        n_filter: derivative-filter coefficient N [rad/s].
        controller: ``"switched"`` (Algorithm 2), or any other of ``CONTROLLERS`` (mode-0
            gains on the drive in every mode; the anti-drive command is the scheme's own,
            see ``controller_output``).
        weights: optional smoothed mode indicators ``(w0, w1, w2)``; when given they blend
            the mode controllers (V_d = (w0 + w1) pid_0 + w2 pid_2, V_a = w1 pid_1) and
            ``p`` is ignored.

    Returns:
        ``(v_d_cmd, v_a_cmd)`` in V, before saturation (v_a_cmd 0 unless switched).
    """
    derivative = n_filter * (e - xf)
    if controller != "switched":
        return kp[0] * e + ki[0] * q + kd[0] * derivative, jnp.zeros_like(e * kp[0])
    pid = [kp[k] * e + ki[k] * q + kd[k] * derivative for k in range(3)]
    if weights is not None:
        w0, w1, w2 = weights
        return (w0 + w1) * pid[0] + w2 * pid[2], w1 * pid[1]
    # Algorithm 2: drive from ctr0 in p = 0, 1 and from ctr2 in p = 2; anti-drive from
    # ctr1 in the gap only.
    zero = jnp.zeros_like(pid[1])
    return select_mode(p, pid[0], pid[0], pid[2]), select_mode(p, zero, pid[1], zero)


def saturate(v_d_cmd, v_a_cmd, params):
    """Clip the commands to +-V_max_d and +-V_max_a [V] (an infinite limit means none)."""
    return jnp.clip(v_d_cmd, -params.V_max_d, params.V_max_d), jnp.clip(v_a_cmd, -params.V_max_a, params.V_max_a)


def integrator_rate(e, v_d_cmd, params, *, anti_windup: str = "clamp", v_d=None, ki_drive=None, tt=None):
    """dq/dt [rad] of the shared integral, with the drive's anti-windup.

    * ``"clamp"`` (Simulink's clamping): the integral stops while the drive command
      exceeds its limit and the error pushes it further out. Its rate jumps at the
      switching surfaces, which is what a hard-switch gradient cannot see.
    * ``"back_calculation"``: the integral is driven back by the saturation excess,
      d(ki q)/dt = ki e + (V_d - V_d_cmd) / Tt, i.e. dq/dt = e + (V_d - V_d_cmd) / (ki Tt)
      with the active drive mode's ki: continuous across the saturation, so gradients
      through it are right.

    The drive is looked at because it acts in every mode.
    """
    if anti_windup == "clamp":
        clamped = (jnp.abs(v_d_cmd) > params.V_max_d) & (e * v_d_cmd > 0)
        return jnp.where(clamped, jnp.zeros_like(e), e)
    if anti_windup == "back_calculation":
        return e + (v_d - v_d_cmd) * (1.0 / (ki_drive * tt))
    raise ValueError(f"anti_windup must be one of {ANTI_WINDUP}, got {anti_windup!r}")


def backlash_hat(params, gains):
    """The backlash the controller assumes [m]: ``gains.B_hat``, or the plant's B where NaN."""
    return jnp.where(jnp.isnan(gains.B_hat), params.B, gains.B_hat)


def controller_output(z, r, params, gains, *, controller: str, temperature=None, anti_windup: str = "clamp",
                      measured=None, estimates: bool = False, weights=None):
    """Controller mode, applied voltages and controller-state rates for the closed-loop state ``z``.

    Args:
        z: (8, *batch) closed-loop state [x (6), q, xf].
        r: reference [rad], broadcastable to ``batch``.
        params: ``Params``; gains: ``Gains`` with mode-first leaves (3, *batch).
        controller: one of ``CONTROLLERS``.
        temperature: if given, blend the modes with ``mode_weights`` at this temperature [rad].
        anti_windup: ``"clamp"`` or ``"back_calculation"`` (see ``integrator_rate``).
        measured: ``(theta1_m, theta_p_m)`` [rad], the angles the controller sees
            (default the plant's own).
        estimates: the controller detects its mode from the measured angles with B_hat
            (static; False: it uses the plant's mode, which is the same when the sensor is
            perfect and B_hat is the plant's B, computed once).
        weights: mode indicators ``(w0, w1, w2)`` to use instead of the detected mode
            (1.0 for one mode, 0.0 for the others: the controller on either side of a
            switching surface, for ``jaxsim._adjoint``'s switch-time term).

    Returns:
        ``(p, u, dq, dxf, weights)``: the controller's mode (int32), (2, *batch) applied
        voltages [V], the rates of the integral [rad] and of the filter state [rad/s], and
        the smoothed mode weights (None for the hard switch).
    """
    theta1, theta_p = (z[0], z[2]) if measured is None else measured
    q, xf = z[6], z[7]
    r3, _, r4 = mesh_deflections(theta1, 0.0, theta_p, 0.0, params)
    if estimates:
        r4 = r3 + backlash_hat(params, gains) * (1.0 / params.r2)
    p = mode_from_deflection(r3, r4)
    if weights is None and temperature is not None:
        weights = mode_weights(r3, r4, temperature)
    e = r - theta1
    v_d_cmd, v_a_cmd = pid_commands(e, q, xf, p, gains.kp, gains.ki, gains.kd, gains.N, controller=controller,
                                    weights=weights)
    if controller == "preload":
        v_a_cmd = jnp.broadcast_to(params.R_a * gains.preload * (1.0 / params.K2a), jnp.shape(v_d_cmd))
    elif controller == "backlash_inverse":
        # The distance to the flank the command pushes toward: a positive drive voltage
        # turns the pinion forward, toward the negative flank (r4 = 0).
        to_flank = jnp.where(v_d_cmd > 0, r4, r3)
        v_d_cmd = v_d_cmd + jnp.where(p == GAP, gains.k_bi * to_flank, jnp.zeros_like(v_d_cmd))
    v_d, v_a = saturate(v_d_cmd, v_a_cmd, params)
    ki_drive = None
    if anti_windup == "back_calculation":
        if controller == "switched" and weights is not None:
            w0, w1, w2 = weights
            ki_drive = (w0 + w1) * gains.ki[0] + w2 * gains.ki[2]
        elif controller == "switched":
            ki_drive = select_mode(p, gains.ki[0], gains.ki[0], gains.ki[2])
        else:
            ki_drive = gains.ki[0]
    dq = integrator_rate(e, v_d_cmd, params, anti_windup=anti_windup, v_d=v_d, ki_drive=ki_drive, tt=gains.Tt)
    dxf = gains.N * (e - xf)
    return p, jnp.stack([v_d, v_a]), dq, dxf, weights
