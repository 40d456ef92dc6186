"""The closed loop as a reader of the paper would write it for ``scipy.integrate.solve_ivp``.

One Python function for the right-hand side, the contact mode and the switched PID as
``if`` statements on the current state, the reference as ``1 if t < 10 else 0``, and one
``solve_ivp`` call over the whole horizon: no event location, no restarts (the adaptive
step control copes with the switches by shrinking the step). The equations are
docs/model.md's; the arithmetic is plain Python floats (``math.sin``), which is the
fastest way to write a scalar right-hand side for scipy (numpy calls on 8-element arrays
cost more than the arithmetic).

``jaxsim.scipy_sim.simulate_scipy`` is the other scipy baseline: the same equations
with every switch located as an event (what the tight reference uses).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp


def make_rhs(param_vector: np.ndarray, gain_vector: np.ndarray, t_reverse: float = 10.0):
    """The closed-loop right-hand side ``f(t, z)`` for scipy, with the constants bound.

    Args:
        param_vector: (21,) parameters in ``jaxsim.PARAM_FIELDS`` order (SI).
        gain_vector: (10,) [kp (3), ki (3), kd (3), N].
        t_reverse: time [s] the reference steps from 1 rad to 0 rad.
    """
    (grav, m, l, J_B, J_s, J_p, r1, r2, K, C, B, R_d, L_d, K1d, K2d, R_a, L_a, K1a, K2a,
     V_d_max, V_a_max) = (float(v) for v in param_vector)
    kp, ki, kd, N = gain_vector[0:3].tolist(), gain_vector[3:6].tolist(), gain_vector[6:9].tolist(), float(gain_vector[9])
    n = r1 / r2
    gap = B / r2
    kbar, cbar = K * r1 * r2, C * r1 * r2
    inertia = m * l**2 + J_B + J_s
    mgl = m * grav * l

    def rhs(t, z):
        th, om, thp, omp, i_d, i_a, q, xf = z
        r = 1.0 if t < t_reverse else 0.0
        r3 = n * th - thp
        r3dot = n * om - omp
        e = r - th
        derivative = N * (e - xf)
        if r3 >= 0.0:  # positive contact
            tau2 = kbar * r3 + cbar * r3dot
            v_d_cmd = kp[0] * e + ki[0] * q + kd[0] * derivative
            v_a_cmd = 0.0
        elif r3 + gap <= 0.0:  # negative contact
            tau2 = kbar * (r3 + gap) + cbar * r3dot
            v_d_cmd = kp[2] * e + ki[2] * q + kd[2] * derivative
            v_a_cmd = 0.0
        else:  # backlash gap: the anti-drive acts
            tau2 = 0.0
            v_d_cmd = kp[0] * e + ki[0] * q + kd[0] * derivative
            v_a_cmd = kp[1] * e + ki[1] * q + kd[1] * derivative
        v_d = min(max(v_d_cmd, -V_d_max), V_d_max)
        v_a = min(max(v_a_cmd, -V_a_max), V_a_max)
        dq = 0.0 if (abs(v_d_cmd) > V_d_max and e * v_d_cmd > 0.0) else e
        return [
            om,
            (mgl * math.sin(th) - tau2 + K2a * i_a) / inertia,
            omp,
            (K2d * i_d + tau2 / n) / J_p,
            (v_d - R_d * i_d - K1d * omp) / L_d,
            (v_a - R_a * i_a - K1a * om) / L_a,
            dq,
            derivative,
        ]

    return rhs


def solve(param_vector: np.ndarray, gain_vector: np.ndarray, t_eval: np.ndarray, *, method: str = "RK45",
          rtol: float = 1e-6, atol: float | None = None, t_final: float = 20.0):
    """One closed-loop run with ``solve_ivp``; returns ((T,) theta1 on ``t_eval``, nfev).

    ``atol`` defaults to ``rtol`` / 100 (the states are O(1) in their SI units).
    """
    rhs = make_rhs(param_vector, gain_vector)
    sol = solve_ivp(rhs, (0.0, t_final), np.zeros(8), method=method, rtol=rtol,
                    atol=rtol * 1e-2 if atol is None else atol, t_eval=t_eval)
    if not sol.success:
        raise RuntimeError(f"solve_ivp({method}, rtol={rtol}) failed: {sol.message}")
    return sol.y[0], sol.nfev
