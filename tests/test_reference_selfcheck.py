"""Self-consistency checks of the scipy reference integrator (jaxsim.scipy_sim) alone.

Cross-checks against the JAX simulator live elsewhere. Every horizon here is short; the
whole file runs in well under a minute on one CPU core.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxsim._params import _PARAM_TABLE
from jaxsim.scipy_sim import (
    ZenoError,
    closed_loop_rhs,
    contact_mode_np,
    energy,
    simulate_scipy,
)

# The documented preset, as exact Python floats (Params.default() may hold float32).
PRESET = {row[0]: float(row[3]) for row in _PARAM_TABLE}
N_GEAR = PRESET["r1"] / PRESET["r2"]
GAP = PRESET["B"] / PRESET["r2"]

# Gains that stabilise the preset closed loop (1 rad step settles, then the reversal to
# 0 rad settles; checked with this integrator). Drive modes 0 / 2 from the linearised
# contact plant theta1'' ~ 9.75 theta1 + 1.1 V_d: s^3 + 4.4 s^2 + 23.25 s + 22 is Hurwitz.
GAINS = dict(kp=[30.0, 5000.0, 30.0], ki=[20.0, 6000.0, 20.0], kd=[4.0, 1000.0, 4.0], N=100.0)
ZERO_GAINS = dict(kp=[0.0] * 3, ki=[0.0] * 3, kd=[0.0] * 3, N=100.0)

UNLIMITED = dict(PRESET, V_max_d=np.inf, V_max_a=np.inf)
LOSSLESS = dict(UNLIMITED, C=0.0, R_d=0.0, R_a=0.0)

STARTS = {
    # theta1 = 0.05 rad, theta_p = 0: r3 = 0.5 rad, the positive flank loaded.
    "loaded": [0.05, 0.0, 0.0, 0.0, 0.0, 0.0],
    # r3 = -0.05 rad, mid-gap (gap = 0.1 rad), the pinion moving at 5 rad/s.
    "in_gap": [0.05, 0.0, 0.55, 5.0, 0.0, 0.0],
}


def _r3_r4(x):
    r3 = N_GEAR * x[..., 0] - x[..., 2]
    return r3, r3 + GAP


def test_rejects_bad_options():
    with pytest.raises(ValueError, match="controller"):
        simulate_scipy(PRESET, GAINS, 1.0, t_final=0.1, controller="pd")
    with pytest.raises(ValueError, match="contact_law"):
        simulate_scipy(PRESET, GAINS, 1.0, t_final=0.1, contact_law="hertz")
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="t_final"):
            simulate_scipy(PRESET, GAINS, 1.0, t_final=bad)
    with pytest.raises(ValueError, match="controller_period"):
        simulate_scipy(PRESET, GAINS, 1.0, t_final=0.1, controller_period=0.0)
    with pytest.raises(ValueError, match="i_a"):
        simulate_scipy(PRESET, GAINS, 1.0, t_final=0.1, controller="drive_only", x0=[0, 0, 0, 0, 0, 1.0])
    with pytest.raises(ValueError, match="lacks"):
        simulate_scipy({"g": 9.81}, GAINS, 1.0, t_final=0.1)


def test_contact_mode_boundaries():
    th1 = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    thp = np.array([0.0, -0.1, 0.05, GAP, GAP + 1e-3])  # r3 = 0, >0, in gap, r4 = 0, r4 < 0
    np.testing.assert_array_equal(contact_mode_np(th1, thp, PRESET), [0, 0, 1, 2, 2])
    # No backlash: p = 0 for r3 >= 0, p = 2 otherwise.
    np.testing.assert_array_equal(contact_mode_np(th1, thp, dict(PRESET, B=0.0)), [0, 0, 2, 2, 2])


@pytest.mark.parametrize("contact_law", ["linear", "no_pull"])
def test_field_power_balance(contact_law):
    """With V = 0 and K1 = K2, dE/dt along closed_loop_rhs is minus the dissipation."""
    rng = np.random.default_rng(0)
    P = UNLIMITED
    Kbar, Cbar = P["K"] * P["r1"] * P["r2"], P["C"] * P["r1"] * P["r2"]
    I1 = P["m"] * P["l"] ** 2 + P["J_B"] + P["J_s"]
    for _ in range(30):
        x = rng.normal(size=6) * [0.3, 2.0, 1.0, 20.0, 2.0, 2.0]
        z = np.concatenate([x, [0.0, 0.0]])
        p = int(contact_mode_np(x[0], x[2], P))
        dz = closed_loop_rhs(0.0, z, P, ZERO_GAINS, p, 0.0, contact_law=contact_law)
        assert dz[5] != 0.0 or x[5] == 0.0  # switched: the anti-drive is short-circuited
        r3, r4 = _r3_r4(x)
        r3dot = N_GEAR * x[1] - x[3]
        defl = {0: r3, 1: 0.0, 2: r4}[p]
        dE = (
            I1 * x[1] * dz[1]
            + P["J_p"] * x[3] * dz[3]
            - P["m"] * P["g"] * P["l"] * np.sin(x[0]) * dz[0]
            + (Kbar / N_GEAR) * defl * (N_GEAR * dz[0] - dz[2])
            + P["L_d"] * x[4] * dz[4]
            + P["L_a"] * x[5] * dz[5]
        )
        elec = -P["R_d"] * x[4] ** 2 - P["R_a"] * x[5] ** 2
        if contact_law == "linear":
            mech = -(Cbar / N_GEAR) * r3dot**2 if p != 1 else 0.0
            np.testing.assert_allclose(dE, mech + elec, rtol=1e-9, atol=1e-9)
        else:
            assert dE <= elec + 1e-9 * abs(elec) + 1e-12  # the no-pull mesh dissipates too


@pytest.mark.parametrize("contact_law", ["linear", "no_pull"])
@pytest.mark.parametrize("start", sorted(STARTS))
def test_energy_never_increases_with_damping(start, contact_law):
    res = simulate_scipy(UNLIMITED, ZERO_GAINS, 0.0, t_final=0.5, x0=STARTS[start], contact_law=contact_law)
    assert res.n_events > 0  # the mesh opens and closes: the events are exercised
    np.testing.assert_array_equal(res.u, 0.0)
    E = energy(UNLIMITED, res.x)
    assert np.diff(E).max() <= 1e-9 * abs(E[0])
    assert E[-1] < E[0] - 1e-5  # damping and resistance do dissipate


@pytest.mark.parametrize("start", sorted(STARTS))
def test_energy_conserved_without_losses(start):
    res = simulate_scipy(LOSSLESS, ZERO_GAINS, 0.0, t_final=0.5, x0=STARTS[start], rtol=1e-11, atol=1e-13)
    assert res.n_events > 0
    E = energy(LOSSLESS, res.x)
    assert np.abs(E / E[0] - 1.0).max() < 1e-8


def test_tolerance_convergence():
    """rtol 1e-8 and 1e-11 agree on a 2 s run of the saturated closed loop."""
    kw = dict(t_final=2.0, t_eval=np.linspace(0.0, 2.0, 401))
    a = simulate_scipy(PRESET, GAINS, 1.0, rtol=1e-8, atol=1e-10, **kw)
    b = simulate_scipy(PRESET, GAINS, 1.0, rtol=1e-11, atol=1e-13, **kw)
    assert a.n_events == b.n_events >= 4
    np.testing.assert_array_equal(a.switch_modes, b.switch_modes)
    np.testing.assert_allclose(a.switch_times, b.switch_times, atol=1e-7)
    scale = np.abs(b.x).max(axis=0)
    err = np.abs(a.x - b.x).max(axis=0) / scale
    assert err.max() < 1e-5, err  # omega_p and i_a are the most sensitive (fast, event-timed)
    assert err[[0, 1, 2, 4]].max() < 1e-6, err
    np.testing.assert_allclose(a.q, b.q, atol=1e-6)
    np.testing.assert_allclose(a.xf, b.xf, atol=1e-6)
    np.testing.assert_allclose(a.x[:, 0], b.x[:, 0], atol=1e-6)


def test_modes_through_the_reversal():
    """Gap entries and exits are located, in the order 0 <-> 1 <-> 2, on the boundaries."""
    from jaxsim._signals import paper_reference

    t_eval = np.arange(0, 11501) * 1e-3
    res = simulate_scipy(PRESET, GAINS, paper_reference(), t_final=11.5, t_eval=t_eval)
    after = res.switch_times > 10.0
    assert (res.switch_modes[after] == 1).sum() >= 2  # gap entries after the reversal
    assert (res.switch_modes[after] != 1).sum() >= 2  # and exits
    # With B > 0 every switch passes through the gap.
    modes = np.concatenate([[0], res.switch_modes])
    assert set(np.abs(np.diff(modes))) <= {1}
    assert {0, 1, 2} <= set(res.mode.tolist())
    # Each switch sits on its boundary: r3 = 0 for 0 <-> 1, r4 = 0 for 1 <-> 2.
    r3, r4 = _r3_r4(res.switch_states[:, :6])
    on = np.where(np.isin(np.stack([modes[:-1], modes[1:]], 1).sum(1), [1]), r3, r4)
    assert np.abs(on).max() < 1e-9
    # The saved samples agree with Algorithm 1 (to round-off at a boundary).
    r3, r4 = _r3_r4(res.x)
    tol = 1e-9
    assert np.all(r3[res.mode == 0] >= -tol)
    assert np.all(r4[res.mode == 2] <= tol)
    assert np.all((r3[res.mode == 1] <= tol) & (r4[res.mode == 1] >= -tol))
    changes = np.nonzero(np.diff(res.mode))[0]
    for k in changes:  # every change between samples has a located switch inside
        assert np.any((res.switch_times > res.t[k]) & (res.switch_times <= res.t[k + 1]))
    # The reference jump is a segment boundary: right-continuous output.
    assert res.ref[10000] == 0.0 and res.ref[9999] == 1.0


def test_reference_object_and_callable_agree():
    from jaxsim._signals import steps

    obj = simulate_scipy(PRESET, GAINS, steps([0.0, 0.3], [1.0, 0.0]), t_final=0.6)
    fun = simulate_scipy(PRESET, GAINS, lambda t: 1.0 if t < 0.3 else 0.0, jumps=[0.3], t_final=0.6)
    np.testing.assert_allclose(obj.x, fun.x, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(obj.mode, fun.mode)


def test_drive_only_keeps_anti_drive_current_zero():
    res = simulate_scipy(PRESET, GAINS, 1.0, t_final=1.0, controller="drive_only")
    np.testing.assert_array_equal(res.x[:, 5], 0.0)
    np.testing.assert_array_equal(res.u[:, 1], 0.0)
    assert 1 in res.switch_modes  # the gap is still crossed
    # In the gap the drive keeps pid_0 (the switched controller uses pid_0 there too).
    assert np.abs(res.u[:, 0]).max() <= PRESET["V_max_d"]


def test_saturation_and_clamp():
    res = simulate_scipy(PRESET, GAINS, 1.0, t_final=0.5)
    assert np.abs(res.u[:, 0]).max() <= PRESET["V_max_d"]
    assert np.abs(res.u[:, 1]).max() <= PRESET["V_max_a"]
    assert res.u[0, 0] == PRESET["V_max_d"]  # a 1 rad step saturates the drive at once
    k = np.nonzero(res.t <= 0.005)[0]  # saturated with e > 0: the integrator is clamped
    np.testing.assert_allclose(res.q[k], 0.0, atol=1e-15)
    assert any(tag == "drive_exit" for _, tag, *_ in res.event_log)


@pytest.mark.slow
def test_sliding_clamp_matches_a_fine_fixed_step_solution():
    """Where the clamping law chatters, the Filippov slide is what fixed steps converge to."""
    P = dict(PRESET, V_max_d=8.0, V_max_a=8.0)
    res = simulate_scipy(P, GAINS, 1.0, t_final=7.0, t_eval=np.arange(0, 7001) * 1e-3)
    slides = [e for e in res.event_log if e[4] == "slide"]
    assert slides and 6.0 < slides[0][0] < 6.5
    # Fixed-step RK4 of the field with saturation and clamp read from the state (and the
    # mode from Algorithm 1) over [6.0, 6.8] s, from the reference's state at 6.0 s.
    dt, k0 = 1e-4, 6000
    z = np.concatenate([res.x[k0], [res.q[k0], res.xf[k0]]])

    def f(z):
        return closed_loop_rhs(0.0, z, P, GAINS, int(contact_mode_np(z[0], z[2], P)), 1.0)

    every = 10
    out = []
    for i in range(8000):
        k1 = f(z)
        k2 = f(z + 0.5 * dt * k1)
        k3 = f(z + 0.5 * dt * k2)
        k4 = f(z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if (i + 1) % every == 0:
            out.append(z)
    out = np.array(out)
    ref = np.column_stack([res.x, res.q, res.xf])[k0 + 1 : k0 + 1 + len(out)]
    # The chattering fixed-step solution is first order in dt near the slide: ~3e-5 here.
    assert np.abs(out[:, 0] - ref[:, 0]).max() < 2e-4
    assert np.abs(out[:, 6] - ref[:, 6]).max() < 2e-4


def test_sampled_controller_zero_order_hold():
    Ts = 1e-3
    t_eval = np.arange(0, 201) * (Ts / 4)  # 4 outputs per sample over 50 ms
    res = simulate_scipy(PRESET, GAINS, 1.0, t_final=0.05, t_eval=t_eval, controller_period=Ts)
    at = np.arange(0, 201, 4)  # the sample instants
    for k in range(len(at) - 1):
        sl = slice(at[k], at[k + 1])
        np.testing.assert_array_equal(res.u[sl], np.broadcast_to(res.u[at[k]], res.u[sl].shape))
        np.testing.assert_array_equal(res.q[sl], res.q[at[k]])
        np.testing.assert_array_equal(res.controller_mode[sl], res.controller_mode[at[k]])
    # Forward Euler of the controller states at the samples.
    e = 1.0 - res.x[at, 0]
    N = GAINS["N"]
    np.testing.assert_allclose(np.diff(res.xf[at]), Ts * N * (e[:-1] - res.xf[at][:-1]), rtol=1e-12, atol=1e-15)
    vd_cmd = np.array(
        [
            GAINS["kp"][i] * ek + GAINS["ki"][i] * qk + GAINS["kd"][i] * N * (ek - xk)
            for ek, qk, xk, i in zip(e, res.q[at], res.xf[at], np.where(res.controller_mode[at] == 2, 2, 0))
        ]
    )
    clamped = (np.abs(vd_cmd) > PRESET["V_max_d"]) & (e * vd_cmd > 0)
    dq = np.where(clamped[:-1], 0.0, Ts * e[:-1])
    np.testing.assert_allclose(np.diff(res.q[at]), dq, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.u[at, 0], np.clip(vd_cmd, -24, 24), rtol=1e-12)


def test_sampled_controller_approaches_continuous():
    kw = dict(t_final=0.2, t_eval=np.arange(0, 201) * 1e-3)
    cont = simulate_scipy(PRESET, GAINS, 1.0, **kw)
    errs = []
    for Ts in (1e-3, 2e-4):
        s = simulate_scipy(PRESET, GAINS, 1.0, controller_period=Ts, **kw)
        errs.append(np.abs(s.x[:, 0] - cont.x[:, 0]).max())
    assert errs[1] < errs[0] / 3  # first order in Ts


def test_zeno_guard():
    with pytest.raises(ZenoError):
        simulate_scipy(UNLIMITED, ZERO_GAINS, 0.0, t_final=0.5, x0=STARTS["loaded"], zeno_count=5, zeno_window=1.0)
