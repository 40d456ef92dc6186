"""Switched drive / anti-drive PID (paper, Algorithm 2) and the drive-only baseline.

The three mode controllers act on one error e = r - theta1 and share one running integral
q and one derivative-filter state xf (docs/model.md, "Controller"); only their gains
differ. Everything is elementwise: gains arrive mode-first, ``kp[k]`` of shape (*batch).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._modes import mesh_deflections, mode_from_deflection, mode_weights, select_mode

CONTROLLERS = ("switched", "drive_only")


def pid_commands(e, q, xf, p, kp, ki, kd, n_filter, *, controller: str, weights=None):
    """Unsaturated voltage commands of the switched PID or of the drive-only PID.

    Args:
        e: tracking error r - theta1 [rad].
        q: integral of the error [rad s].
        xf: derivative-filter state [rad]; Kd N (e - xf) is the filtered derivative.
        p: contact mode (Algorithm 1).
        kp, ki, kd: (3, *batch) gains per mode [V/rad, V/(rad s), V s/rad].
        n_filter: derivative-filter coefficient N [rad/s].
        controller: ``"switched"`` (Algorithm 2) or ``"drive_only"`` (mode-0 gains on the
            drive in every mode, anti-drive off).
        weights: optional smoothed mode indicators ``(w0, w1, w2)``; when given they blend
            the mode controllers (V_d = (w0 + w1) pid_0 + w2 pid_2, V_a = w1 pid_1) and
            ``p`` is ignored.

    Returns:
        ``(v_d_cmd, v_a_cmd)`` in V, before saturation.
    """
    derivative = n_filter * (e - xf)
    pid = [kp[k] * e + ki[k] * q + kd[k] * derivative for k in range(3)]
    if controller == "switched" and weights is not None:
        w0, w1, w2 = weights
        v_d = (w0 + w1) * pid[0] + w2 * pid[2]
        v_a = w1 * pid[1]
    elif controller == "switched":
        # Algorithm 2: drive from ctr0 in p = 0, 1 and from ctr2 in p = 2; anti-drive from
        # ctr1 in the gap only.
        zero = jnp.zeros_like(pid[1])
        v_d = select_mode(p, pid[0], pid[0], pid[2])
        v_a = select_mode(p, zero, pid[1], zero)
    elif controller == "drive_only":
        v_d = pid[0]
        v_a = jnp.zeros_like(pid[0])
    else:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    return v_d, v_a


def saturate(v_d_cmd, v_a_cmd, params):
    """Clip the commands to +-V_max_d and +-V_max_a [V] (an infinite limit means none)."""
    return jnp.clip(v_d_cmd, -params.V_max_d, params.V_max_d), jnp.clip(v_a_cmd, -params.V_max_a, params.V_max_a)


def integrator_rate(e, v_d_cmd, params):
    """dq/dt with clamping anti-windup [rad].

    The integral stops while the drive command exceeds its limit and the error pushes it
    further out (Simulink's "clamping" method); the drive is looked at because it acts in
    every mode.
    """
    clamped = (jnp.abs(v_d_cmd) > params.V_max_d) & (e * v_d_cmd > 0)
    return jnp.where(clamped, jnp.zeros_like(e), e)


def controller_output(z, r, params, gains, *, controller: str, temperature=None):
    """Mode, applied voltages and controller-state rates for the closed-loop state ``z``.

    Args:
        z: (8, *batch) closed-loop state [x (6), q, xf].
        r: reference [rad], broadcastable to ``batch``.
        params: ``Params``; gains: ``Gains`` with mode-first leaves (3, *batch).
        controller: ``"switched"`` or ``"drive_only"``.
        temperature: if given, blend the modes with ``mode_weights`` at this temperature [rad].

    Returns:
        ``(p, u, dq, dxf, weights)``: mode (int32), (2, *batch) applied voltages [V], and the rates
        of the integral [rad] and of the filter state [rad/s], and the smoothed mode weights
        (None for the hard switch).
    """
    theta1, omega1, theta_p, omega_p = z[0], z[1], z[2], z[3]
    q, xf = z[6], z[7]
    r3, _, r4 = mesh_deflections(theta1, omega1, theta_p, omega_p, params)
    p = mode_from_deflection(r3, r4)
    weights = None if temperature is None else mode_weights(r3, r4, temperature)
    e = r - theta1
    v_d_cmd, v_a_cmd = pid_commands(e, q, xf, p, gains.kp, gains.ki, gains.kd, gains.N, controller=controller,
                                    weights=weights)
    v_d, v_a = saturate(v_d_cmd, v_a_cmd, params)
    dq = integrator_rate(e, v_d_cmd, params)
    dxf = gains.N * (e - xf)
    return p, jnp.stack([v_d, v_a]), dq, dxf, weights
