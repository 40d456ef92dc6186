"""The closed loop as a scalar, compiled, fixed-step RK4 loop (numba): the "write it in C" baseline.

One trajectory at a time, one thread, every state component a scalar local: this is what
a careful user would write instead of a batched JAX simulator. It implements the default
configuration of docs/model.md (switched drive / anti-drive PID, linear contact law,
continuous controller, piecewise-constant reference held over each step, saturation with
clamping anti-windup, divergence freeze) with the same floating-point operations in the
same order as ``jaxsim.simulate``, so the two agree to round-off (checked by
bench_numba.py and tests/test_benchmarks_smoke.py).

Derived constants (gear ratio, Kbar, Cbar, I1, m g l) are computed once per call, outside
the step loop; each is the same product, in the same order, as the JAX code computes.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(inline="always")
def _field(th, om, thp, omp, i_d, i_a, q, xf, r, c):
    """Closed-loop derivative for one state (scalars); ``c`` holds the constants (see ``_constants``)."""
    n, gap, kbar, cbar, inertia, mgl, K2a, K2d, J_p = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
    R_d, L_d, K1d, R_a, L_a, K1a, V_d_max, V_a_max = c[9], c[10], c[11], c[12], c[13], c[14], c[15], c[16]
    kp0, kp1, kp2, ki0, ki1, ki2, kd0, kd1, kd2, N = c[17], c[18], c[19], c[20], c[21], c[22], c[23], c[24], c[25], c[26]
    # Algorithm 1: contact mode from the mesh deflections.
    r3 = n * th - thp
    r3dot = n * om - omp
    r4 = r3 + gap
    damping = cbar * r3dot
    e = r - th
    derivative = N * (e - xf)
    if r3 >= 0.0:  # positive contact: drive from controller 0
        tau2 = kbar * r3 + damping
        v_d_cmd = kp0 * e + ki0 * q + kd0 * derivative
        v_a_cmd = 0.0
    elif r4 <= 0.0:  # negative contact: drive from controller 2
        tau2 = kbar * r4 + damping
        v_d_cmd = kp2 * e + ki2 * q + kd2 * derivative
        v_a_cmd = 0.0
    else:  # gap: drive from controller 0, anti-drive from controller 1
        tau2 = 0.0
        v_d_cmd = kp0 * e + ki0 * q + kd0 * derivative
        v_a_cmd = kp1 * e + ki1 * q + kd1 * derivative
    v_d = min(max(v_d_cmd, -V_d_max), V_d_max)
    v_a = min(max(v_a_cmd, -V_a_max), V_a_max)
    dq = 0.0 if (abs(v_d_cmd) > V_d_max and e * v_d_cmd > 0.0) else e
    # Products with reciprocals, as jaxsim._plant.plant_rhs writes its divisions.
    d_om = (mgl * math.sin(th) - tau2 + K2a * i_a) * (1.0 / inertia)
    d_omp = (K2d * i_d + tau2 * (1.0 / n)) * (1.0 / J_p)
    d_id = (v_d - R_d * i_d - K1d * omp) * (1.0 / L_d)
    d_ia = (v_a - R_a * i_a - K1a * om) * (1.0 / L_a)
    return om, d_om, omp, d_omp, d_id, d_ia, dq, derivative


@numba.njit(cache=True)
def _run(c, ref_steps, z0, dt, save_every, threshold):
    n_steps = ref_steps.shape[0]
    zs = np.empty((n_steps // save_every + 1, 8))
    th, om, thp, omp, i_d, i_a, q, xf = z0[0], z0[1], z0[2], z0[3], z0[4], z0[5], z0[6], z0[7]
    zs[0, 0], zs[0, 1], zs[0, 2], zs[0, 3] = th, om, thp, omp
    zs[0, 4], zs[0, 5], zs[0, 6], zs[0, 7] = i_d, i_a, q, xf
    half = 0.5 * dt
    sixth = dt / 6.0
    diverged = False
    for k in range(n_steps):
        if not diverged:
            r = ref_steps[k]
            a0, a1, a2, a3, a4, a5, a6, a7 = _field(th, om, thp, omp, i_d, i_a, q, xf, r, c)
            b0, b1, b2, b3, b4, b5, b6, b7 = _field(th + half * a0, om + half * a1, thp + half * a2,
                                                    omp + half * a3, i_d + half * a4, i_a + half * a5,
                                                    q + half * a6, xf + half * a7, r, c)
            c0, c1, c2, c3, c4, c5, c6, c7 = _field(th + half * b0, om + half * b1, thp + half * b2,
                                                    omp + half * b3, i_d + half * b4, i_a + half * b5,
                                                    q + half * b6, xf + half * b7, r, c)
            d0, d1, d2, d3, d4, d5, d6, d7 = _field(th + dt * c0, om + dt * c1, thp + dt * c2, omp + dt * c3,
                                                    i_d + dt * c4, i_a + dt * c5, q + dt * c6, xf + dt * c7, r, c)
            n0 = th + sixth * (a0 + 2.0 * (b0 + c0) + d0)
            n1 = om + sixth * (a1 + 2.0 * (b1 + c1) + d1)
            n2 = thp + sixth * (a2 + 2.0 * (b2 + c2) + d2)
            n3 = omp + sixth * (a3 + 2.0 * (b3 + c3) + d3)
            n4 = i_d + sixth * (a4 + 2.0 * (b4 + c4) + d4)
            n5 = i_a + sixth * (a5 + 2.0 * (b5 + c5) + d5)
            n6 = q + sixth * (a6 + 2.0 * (b6 + c6) + d6)
            n7 = xf + sixth * (a7 + 2.0 * (b7 + c7) + d7)
            # Same rule as jaxsim.simulate: leave the bound (or turn non-finite) -> freeze.
            if not (abs(n0) < threshold and abs(n1) < threshold and abs(n2) < threshold and abs(n3) < threshold
                    and abs(n4) < threshold and abs(n5) < threshold and abs(n6) < threshold
                    and abs(n7) < threshold):
                diverged = True
            else:
                th, om, thp, omp, i_d, i_a, q, xf = n0, n1, n2, n3, n4, n5, n6, n7
        if (k + 1) % save_every == 0:
            j = (k + 1) // save_every
            if diverged:
                for i in range(8):
                    zs[j, i] = np.nan
            else:
                zs[j, 0], zs[j, 1], zs[j, 2], zs[j, 3] = th, om, thp, omp
                zs[j, 4], zs[j, 5], zs[j, 6], zs[j, 7] = i_d, i_a, q, xf
    return zs, diverged


def _constants(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """(27,) constants for ``_field`` from the (21,) parameters and (10,) gains."""
    (grav, m, l, J_B, J_s, J_p, r1, r2, K, C, B, R_d, L_d, K1d, K2d, R_a, L_a, K1a, K2a,
     V_max_d, V_max_a) = (float(v) for v in p)
    n = r1 / r2
    return np.array([
        n, B * (1.0 / r2), K * r1 * r2, C * r1 * r2, m * l**2 + J_B + J_s, m * grav * l, K2a, K2d, J_p,
        R_d, L_d, K1d, R_a, L_a, K1a, V_max_d, V_max_a, *(float(v) for v in g),
    ], dtype=np.float64)


def simulate_numba(param_vector: np.ndarray, gain_vector: np.ndarray, ref_steps: np.ndarray, dt: float, *,
                   save_every: int = 1, z0: np.ndarray | None = None, threshold: float = 1e6):
    """One closed-loop run, fixed-step RK4, compiled scalar loop.

    Args:
        param_vector: (21,) parameters in ``_common.NUMBA_PARAM_FIELDS`` order (SI).
        gain_vector: (10,) [kp (3) V/rad, ki (3) V/(rad s), kd (3) V s/rad, N rad/s].
        ref_steps: (n_steps,) reference [rad] held over each step.
        dt: step [s].
        save_every: keep every k-th state (k divides n_steps).
        z0: (8,) initial closed-loop state (default zeros).
        threshold: divergence bound, as ``jaxsim.simulate``.

    Returns:
        ``(zs, diverged)``: (n_steps / save_every + 1, 8) states [x (6), q, xf] from t = 0,
        NaN after divergence; and the divergence flag.
    """
    ref_steps = np.ascontiguousarray(ref_steps, dtype=np.float64)
    if ref_steps.shape[0] % save_every:
        raise ValueError(f"save_every = {save_every} does not divide the {ref_steps.shape[0]} steps")
    z0 = np.zeros(8) if z0 is None else np.asarray(z0, dtype=np.float64)
    return _run(_constants(param_vector, gain_vector), ref_steps, z0, float(dt), int(save_every), float(threshold))


@numba.njit(parallel=True, cache=True)
def _run_batch(cs, ref_steps, z0, dt, save_every, threshold):
    n = cs.shape[0]
    zs = np.empty((n, ref_steps.shape[0] // save_every + 1, 8))
    diverged = np.zeros(n, np.bool_)
    for k in numba.prange(n):  # one trajectory per iteration, spread over the threads
        z, d = _run(cs[k], ref_steps, z0, dt, save_every, threshold)
        zs[k] = z
        diverged[k] = d
    return zs, diverged


def simulate_numba_batch(param_vector: np.ndarray, gain_vectors: np.ndarray, ref_steps: np.ndarray, dt: float, *,
                         save_every: int = 1, threshold: float = 1e6):
    """Many runs at once, ``numba.prange`` over the runs on all cores (``NUMBA_NUM_THREADS``).

    Args:
        param_vector: (21,) parameters (shared by the runs).
        gain_vectors: (n, 10) gains of each run, as ``simulate_numba``'s.
        ref_steps, dt, save_every, threshold: as ``simulate_numba``.

    Returns:
        ``(zs, diverged)`` with a leading run axis.
    """
    ref_steps = np.ascontiguousarray(ref_steps, dtype=np.float64)
    cs = np.stack([_constants(param_vector, g) for g in np.asarray(gain_vectors)])
    return _run_batch(cs, ref_steps, np.zeros(8), float(dt), int(save_every), float(threshold))
