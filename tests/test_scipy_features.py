"""jaxsim.simulate (fixed-step RK4 at dt = 1e-3 s, float64) against jaxsim.scipy_sim (scipy
LSODA at rtol 1e-10 / atol 1e-12, every switch located as an event) on the features beyond
the paper: friction, load-torque disturbances, the preload and backlash-inverse
controllers, back-calculation anti-windup, and a controller whose backlash estimate B_hat
differs from the plant's B (its mode then switches on its own events).

Why these tolerances (the style of tests/test_scipy_equivalence.py): the closed loop is
piecewise smooth, so a fixed step that straddles a switch makes an O(dt) local error and
the global error is first order in dt whatever the method's order. Each case states the
measured max |theta1 - theta1_ref| [rad] and |RMSE - RMSE_ref| [rad] at dt = 1e-3 s; the
bounds are ~2-3x those. The reference's own error is orders smaller (rtol 1e-10 and
1e-12 agree to < 2e-10 rad on these runs).

The backlash inverse is run with k_bi = 120 V/rad over 1.6 s (sampled: 60 V/rad). Its gap
term feeds the pinion angle back with gain k_bi and jumps by k_bi B / r2 (12 V here) at
every sign change of the PID command in the gap, so the O(dt) errors the fixed step makes
at each flank impact and each jump reach the drive voltage directly. With the default
k_bi = 240 V/rad the pinion then rattles between the flanks after the reversal, and the
fixed-step solution itself stops converging (measured: RK4 at dt = 3.9e-6 s and 9.8e-7 s
differ by 4.6e-3 rad by t = 2 s, while scipy at rtol 1e-10 and 1e-12 agree to 1.5e-8):
an ill-conditioned comparison, not a check of the model.

Horizons are 2 s or less (the reversal of the reference at 1 s crosses the gap), so the
file runs in well under a minute.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from jaxsim import Gains, Params, simulate
from jaxsim.scipy_sim import PARAM_SYMBOLS, closed_loop_rhs, simulate_scipy

P0 = Params.default()
G0 = Gains.default()
B = float(P0.B)
REF = jaxsim.paper_reference(t_reverse=1.0)  # 1 rad, then 0 rad from t = 1 s
T_FINAL = 2.0
FRICTION = dict(b1=0.01, bp=2e-6, Tc1=0.02, Tcp=2e-5)  # N m s/rad, N m; omega_c = 0.01 rad/s


def _with(obj, **fields):
    return dataclasses.replace(obj, **{k: jnp.asarray(v, dtype=jnp.float64) for k, v in fields.items()})


def _rmse(theta1, ref):
    return float(np.sqrt(np.mean((np.asarray(theta1) - np.asarray(ref)) ** 2)))


def _compare(params, gains, ref, t_final, dt=1e-3, **kw):
    """(scipy result, max |dtheta1|, |dRMSE|) of simulate at dt against simulate_scipy."""
    sref = simulate_scipy(params, gains, ref, t_final=t_final, **kw)
    traj = simulate(params, gains, ref, t_final=t_final, dt=dt, save_every=int(round(1e-3 / dt)), **kw)
    assert not bool(traj.diverged)
    np.testing.assert_allclose(np.asarray(traj.t), sref.t, atol=1e-9)
    if kw.get("controller_period") is None:  # the sampled reference records r_k
        np.testing.assert_array_equal(np.asarray(traj.ref), sref.ref)
    dev = float(np.abs(np.asarray(traj.x[:, 0]) - sref.x[:, 0]).max())
    drmse = abs(float(jaxsim.rmse_arrays(traj.x[:, 0], traj.ref)) - _rmse(sref.x[:, 0], sref.ref))
    return sref, dev, drmse


@pytest.fixture(scope="module")
def preset_ref():
    """The scipy run of the preset on REF: every feature case must differ from it by far
    more than its tolerance (so the comparison sees the feature)."""
    return simulate_scipy(P0, G0, REF, t_final=T_FINAL)


def _tags(res):
    return [e[1] for e in res.event_log]


# name: (params, gains, reference, t_final, options, bound on max |dtheta1|, on |dRMSE|)
# Measured at dt = 1e-3 s (max |dtheta1|, |dRMSE| in rad) in each comment.
CASES = {
    # Viscous + Coulomb friction on both shafts (smooth): 4.3e-4, 9.5e-5.
    "friction": (_with(P0, **FRICTION), G0, REF, T_FINAL, {}, 1e-3, 2.5e-4),
    # A 0.1 N m load step at 0.7 s (on the step grid; a segment boundary): 1.1e-4, 4.4e-5.
    "step disturbance": (P0, G0, REF, T_FINAL, dict(disturbance=jaxsim.step(0.1, 0.7)), 2.5e-4, 1e-4),
    # A 0.1 N m, 2 Hz sine, read at every stage: 1.4e-4, 1.1e-5.
    "sine disturbance": (P0, G0, REF, T_FINAL, dict(disturbance=jaxsim.sine(0.1, 2.0)), 3.5e-4, 3e-5),
    # Band-limited random torque (32 sines up to 5 Hz, 0.05 N m rms), drive-only: 3.4e-5, 1.1e-5.
    "random disturbance": (P0, G0, REF, T_FINAL, dict(disturbance=jaxsim.random_disturbance(0.05, 5.0, 3),
                                                     controller="drive_only"), 1e-4, 3e-5),
    # Preload: the anti-drive holds 0.04 N m against the drive: 5.3e-5, 2.1e-5.
    "preload": (P0, G0, REF, T_FINAL, dict(controller="preload"), 1.5e-4, 5e-5),
    # Backlash inverse, k_bi = 120 V/rad (see the module docstring): 4.9e-4, 1.1e-4.
    "backlash inverse": (P0, _with(G0, k_bi=120.0), REF, 1.6, dict(controller="backlash_inverse"), 1.2e-3, 3e-4),
    # The controller assumes half / twice the backlash: its gap ends before / after the
    # plant's: 1.1e-4, 4.7e-5 and 2.6e-4, 5.7e-5.
    "B_hat = B / 2": (P0, _with(G0, B_hat=0.5 * B), REF, T_FINAL, {}, 2.5e-4, 1.2e-4),
    "B_hat = 2 B": (P0, _with(G0, B_hat=2 * B), REF, T_FINAL, {}, 6e-4, 1.5e-4),
}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c in ("random disturbance", "B_hat = 2 B")
                                  else c for c in CASES])
def test_feature_matches_scipy_reference(case, preset_ref):
    params, gains, ref, t_final, kw, max_dev, max_drmse = CASES[case]
    sref, dev, drmse = _compare(params, gains, ref, t_final, **kw)
    assert dev < max_dev, (case, dev)
    assert drmse < max_drmse, (case, drmse)
    assert sref.n_events > 0
    # The feature changes the trajectory by more than the tolerance (measured: 3-70x; the
    # least, 4x, for B_hat = B / 2, since the default drive gains of modes 0 and 2 are equal).
    n = len(sref.t)
    assert np.abs(sref.x[:, 0] - preset_ref.x[:n, 0]).max() > 3 * max_dev
    tags = _tags(sref)
    if case == "backlash inverse":
        # The gap term jumps where pid_0 changes sign inside the gap: located.
        assert "bi_sign" in tags
        np.testing.assert_array_equal(sref.x[:, 5], 0.0)  # anti-drive open-circuit
    if case == "preload":
        np.testing.assert_allclose(sref.u[:, 1], P0.R_a * G0.preload / P0.K2a, rtol=1e-12)
        assert np.abs(sref.x[:, 5]).max() > 1e-3  # the anti-drive circuit is connected
    if case.startswith("B_hat"):
        # The controller's mode has its own events and differs from the plant's at times.
        assert "cmode_r4" in tags
        assert (sref.controller_mode != sref.mode).any()


def test_backlash_inverse_converges():
    # Measured at dt = 1.25e-4 s: 2.8e-5, 9.2e-6 rad (4.9e-4, 1.1e-4 at 1e-3 s; 2.8e-6 at
    # 1.56e-5 s): the looser bound above is step-size error, first order, not a model difference.
    params, gains, ref, t_final, kw, max_dev, _ = CASES["backlash inverse"]
    _, dev, drmse = _compare(params, gains, ref, t_final, dt=1.25e-4, **kw)
    assert dev < 8e-5 and dev < 0.25 * max_dev, dev
    assert drmse < 2.5e-5, drmse


@pytest.mark.slow
def test_back_calculation_through_saturation():
    # A 0.8 rad, 1 Hz sine reference keeps the drive at its 24 V limit ~2/3 of the time, with
    # saturation entries and exits located in the flow. Measured: 1.7e-4, 2.7e-5 rad.
    ref = jaxsim.sine(0.8, 1.0)
    sref, dev, drmse = _compare(P0, G0, ref, 1.5, anti_windup="back_calculation")
    assert dev < 4e-4, dev
    assert drmse < 7e-5, drmse
    saturated = np.abs(sref.u[:, 0]) >= float(P0.V_max_d) * (1 - 1e-12)
    assert saturated.mean() > 0.3, saturated.mean()
    tags = _tags(sref)
    assert {"drive_enter+", "drive_enter-", "drive_exit"} <= set(tags)
    assert all(e[4] == "off" for e in sref.event_log)  # no clamp, no sliding
    # The anti-windup matters: the clamp gives another trajectory.
    clamp = simulate_scipy(P0, G0, ref, t_final=1.5)
    assert np.abs(clamp.x[:, 0] - sref.x[:, 0]).max() > 0.05


# Sampled controllers (Ts = 2 ms, zero-order hold) with the new options, 1.2 s with the
# reversal at 0.6 s. Measured at dt = 1e-3 s (max |dtheta1|, |dRMSE| in rad): 1.9e-6, 2.0e-8
# and 4.1e-4, 4.7e-5 (7.7e-5 at dt = 1.25e-4 s, 2.0e-6 at 1.56e-5 s: first order).
SAMPLED = {
    "preload, back-calculation, step load": (
        P0, G0, dict(controller="preload", anti_windup="back_calculation", disturbance=jaxsim.step(0.1, 0.3)),
        5e-6, 6e-8),
    "backlash inverse, back-calculation, B_hat = 2 B": (
        P0, _with(G0, B_hat=2 * B, k_bi=60.0), dict(controller="backlash_inverse", anti_windup="back_calculation"),
        1e-3, 1.2e-4),
}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c.startswith("backlash inverse")
                                  else c for c in SAMPLED])
def test_sampled_controller_with_new_options(case):
    params, gains, kw, max_dev, max_drmse = SAMPLED[case]
    sref, dev, drmse = _compare(params, gains, jaxsim.paper_reference(t_reverse=0.6), 1.2,
                                controller_period=2e-3, **kw)
    assert dev < max_dev, dev
    assert drmse < max_drmse, drmse
    assert sref.n_events > 0


def test_features_off_give_the_preset_bits():
    """Friction 0, a zero disturbance, B_hat = B and the clamp, given explicitly, take the
    preset's arithmetic: the same numbers bit for bit (and a plain dict without the new
    fields defaults them)."""
    kw = dict(t_final=1.2)
    ref = jaxsim.paper_reference(t_reverse=0.6)
    base = simulate_scipy(P0, G0, ref, **kw)
    pdict = {k: v for k, v in P0.to_dict().items() if k in PARAM_SYMBOLS[:21]}
    gdict = dict(kp=np.asarray(G0.kp), ki=np.asarray(G0.ki), kd=np.asarray(G0.kd), N=100.0)
    off = simulate_scipy(_with(P0, b1=0.0, Tc1=0.0, omega_c=0.5), _with(G0, B_hat=B), ref,
                         disturbance=jaxsim.step(0.0), anti_windup="clamp", **kw)
    plain = simulate_scipy(pdict, gdict, ref, **kw)
    for other in (off, plain):
        for field in ("x", "q", "xf", "u", "mode", "controller_mode", "switch_times"):
            np.testing.assert_array_equal(getattr(other, field), getattr(base, field), err_msg=field)
        assert other.nfev == base.nfev
    assert set(PARAM_SYMBOLS) >= {"b1", "bp", "Tc1", "Tcp", "omega_c"}


def test_friction_dissipates_and_disturbance_sign():
    """closed_loop_rhs alone: friction only removes power; a load torque d adds d / I1 to
    d omega1 (the sense of gravity's m g l sin(theta1))."""
    P = dict(P0.to_dict(), V_max_d=np.inf, V_max_a=np.inf, **FRICTION)
    P_free = dict(P, b1=0.0, bp=0.0, Tc1=0.0, Tcp=0.0)
    zero = dict(kp=[0.0] * 3, ki=[0.0] * 3, kd=[0.0] * 3)
    I1 = P["m"] * P["l"] ** 2 + P["J_B"] + P["J_s"]
    rng = np.random.default_rng(1)
    for _ in range(20):
        z = np.concatenate([rng.normal(size=6) * [0.3, 2.0, 1.0, 20.0, 2.0, 2.0], [0.0, 0.0]])
        p = int(jaxsim.scipy_sim.contact_mode_np(z[0], z[2], P))
        with_f = closed_loop_rhs(0.0, z, P, zero, p, 0.0)
        free = closed_loop_rhs(0.0, z, P_free, zero, p, 0.0)
        # Friction power: I1 omega1 d(omega1) + J_p omega_p d(omega_p), friction part only.
        power = I1 * z[1] * (with_f[1] - free[1]) + P["J_p"] * z[3] * (with_f[3] - free[3])
        expected = -(z[1] * (P["b1"] * z[1] + P["Tc1"] * np.tanh(z[1] / 0.01))
                     + z[3] * (P["bp"] * z[3] + P["Tcp"] * np.tanh(z[3] / 0.01)))
        np.testing.assert_allclose(power, expected, rtol=1e-9, atol=1e-15)
        assert power <= 0.0
        loaded = closed_loop_rhs(0.0, z, P_free, zero, p, 0.0, disturbance=0.05)
        np.testing.assert_allclose(loaded[1] - free[1], 0.05 / I1, rtol=1e-9)
        np.testing.assert_array_equal(np.delete(loaded, 1), np.delete(free, 1))


def test_new_options_reject_bad_values():
    ref = 1.0
    bad_params = {
        "Tc1": dict(Tc1=-0.01), "Tcp": dict(Tcp=-1e-5), "b1": dict(b1=-0.1), "bp": dict(bp=-1e-6),
        "omega_c": dict(omega_c=0.0),
    }
    for name, fields in bad_params.items():
        with pytest.raises(ValueError, match=name):
            simulate_scipy(dict(P0.to_dict(), **fields), G0, ref, t_final=0.01)
    with pytest.raises(ValueError, match="omega_c"):
        simulate_scipy(dict(P0.to_dict(), omega_c=np.nan), G0, ref, t_final=0.01)
    bad_gains = {"Tt": dict(Tt=0.0), "B_hat": dict(B_hat=-1e-4), "k_bi": dict(k_bi=-1.0),
                 "preload": dict(preload=np.inf)}
    for name, fields in bad_gains.items():
        with pytest.raises(ValueError, match=name):
            simulate_scipy(P0, _with(G0, **fields), ref, t_final=0.01)
    with pytest.raises(ValueError, match="Tt"):
        simulate_scipy(P0, _with(G0, Tt=-1.0), ref, t_final=0.01, anti_windup="back_calculation")
    with pytest.raises(ValueError, match="anti_windup"):
        simulate_scipy(P0, G0, ref, t_final=0.01, anti_windup="conditional")
    with pytest.raises(ValueError, match="controller"):
        simulate_scipy(P0, G0, ref, t_final=0.01, controller="feedforward")
    with pytest.raises(ValueError, match=r"ki\[0\]"):
        simulate_scipy(P0, _with(G0, ki=[0.0, 1.0, 1.0]), ref, t_final=0.01, anti_windup="back_calculation")
    with pytest.raises(ValueError, match="i_a"):
        simulate_scipy(P0, G0, ref, t_final=0.01, controller="backlash_inverse", x0=[0, 0, 0, 0, 0, 0.1])
    with pytest.raises(ValueError, match="disturbance"):
        simulate_scipy(P0, G0, ref, t_final=0.01, disturbance=jaxsim.step(jnp.asarray([0.1, 0.2]), 0.005))
    with pytest.raises(ValueError, match="disturbance"):
        simulate_scipy(P0, G0, ref, t_final=0.01, disturbance="0.1 N m")
    with pytest.raises(ValueError, match="sensor"):
        simulate_scipy(P0, G0, ref, t_final=0.01, sensor=jaxsim.Sensor(noise_theta1=1e-4))
    with pytest.raises(ValueError, match="sensor"):
        simulate_scipy(P0, G0, ref, t_final=0.01, sensor=jaxsim.Sensor(counts_theta_p=4096))
    # A perfect sensor measures the state: accepted, the same numbers as none.
    a = simulate_scipy(P0, G0, ref, t_final=0.01, sensor=jaxsim.Sensor())
    b = simulate_scipy(P0, G0, ref, t_final=0.01)
    np.testing.assert_array_equal(a.x, b.x)
