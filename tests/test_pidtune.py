"""Linearisation and the open pidtune, against MATLAB doc values, python-control and
finite differences."""

import dataclasses
import math

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsim._linearize import linearize, mode_plant, pid_freqresp, siso_freqresp, tf2ss, freqresp
from jaxsim._params import Gains, Params
from jaxsim._pidtune import (
    PID,
    closed_loop_matrix,
    closed_loop_poles,
    loop_margins,
    pid2z_gains,
    pidf_objective,
    pidtune,
    pidtune_modes,
)
from jaxsim._plant import plant_rhs


@pytest.fixture(scope="module")
def params():
    return Params.default(dtype=jnp.float64)


def _ctrl_loop(sys, g: PID):
    """python-control's L = C P for the same plant and PID (independent construction)."""
    p = control.ss(np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C), np.asarray(sys.D))
    s = control.tf("s")
    deriv = s if math.isinf(g.N) else s / (1 + s / g.N)
    return (g.kp + g.ki / s + g.kd * deriv) * p


# --------------------------------------------------------------------------------------
# Linearisation
# --------------------------------------------------------------------------------------


def test_linearize_matches_central_differences(params):
    """jacfwd of plant_rhs agrees with central differences of the same vector field."""
    for mode in (0, 1, 2):
        lin = linearize(params, mode)
        x0 = np.zeros(6)
        x0[2] = {0: 0.0, 1: 0.5, 2: 1.0}[mode] * float(params.B / params.r2)
        # one batched call: the columns of x are the perturbed states (plant_rhs is elementwise)
        f = jax.jit(lambda x, u: plant_rhs(x, u, jnp.asarray(mode), params))
        hx, hu = 1e-7, 1e-6
        ex, eu = np.eye(6), np.eye(2)
        xs = np.concatenate([x0[:, None] + hx * ex, x0[:, None] - hx * ex, np.repeat(x0[:, None], 4, 1)], axis=1)
        us = np.concatenate([np.zeros((2, 12)), hu * eu, -hu * eu], axis=1)
        d = np.asarray(f(jnp.asarray(xs), jnp.asarray(us)))
        A_fd = (d[:, :6] - d[:, 6:12]) / (2 * hx)
        B_fd = (d[:, 12:14] - d[:, 14:16]) / (2 * hu)
        scale = np.abs(np.asarray(lin.A)).max()
        np.testing.assert_allclose(np.asarray(lin.A), A_fd, atol=1e-6 * scale)
        np.testing.assert_allclose(np.asarray(lin.B), B_fd, rtol=1e-8)


def test_linearize_hand_entries(params):
    """A few entries of the corrected model written out by hand (docs/model.md)."""
    p = params
    n, kbar, cbar, i1 = 10.0, float(p.Kbar), float(p.Cbar), float(p.I1)
    A0 = np.asarray(linearize(p, 0).A)
    assert A0[1, 0] == pytest.approx((float(p.m * p.g * p.l) - kbar * n) / i1, rel=1e-12)
    assert A0[1, 3] == pytest.approx(cbar / i1, rel=1e-12)
    assert A0[3, 2] == pytest.approx(-kbar / n / float(p.J_p), rel=1e-12)
    assert A0[4, 3] == pytest.approx(-float(p.K1d / p.L_d), rel=1e-12)
    A1 = np.asarray(linearize(p, 1).A)
    assert A1[1, 0] == pytest.approx(float(p.m * p.g * p.l) / i1, rel=1e-12)  # erratum 2: gravity in the gap
    assert np.all(A1[:2, 2:5] == 0) and np.all(A1[2:5, [0, 1, 5]] == 0)  # drive decoupled in the gap
    np.testing.assert_array_equal(A0, np.asarray(linearize(p, 2).A))  # modes 0 and 2 coincide
    # drive-only: the open-circuit anti-drive has no current dynamics
    assert np.all(np.asarray(linearize(p, 0, anti_drive_connected=False).A)[5] == 0)


def test_freqresp_matches_python_control(params):
    w = np.logspace(-1, 3, 37)
    for mode in (0, 1):
        sys = mode_plant(params, mode)
        ref = control.ss(*(np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D)))(1j * w)
        np.testing.assert_allclose(np.asarray(siso_freqresp(sys, w)), np.ravel(ref), rtol=1e-9)
    full = freqresp(linearize(params, 0), w)
    assert full.shape == (w.size, 1, 2)
    s = control.tf("s")
    c = (3.0 + 2.0 / s + 0.5 * s / (1 + s / 40.0))(1j * w)
    np.testing.assert_allclose(np.asarray(pid_freqresp(3.0, 2.0, 0.5, 40.0, w)), c, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(pid_freqresp(3.0, 2.0, 0.5, None, w)), (3.0 + 2.0 / s + 0.5 * s)(1j * w), rtol=1e-12)


def test_tf2ss_matches_python_control():
    sys = tf2ss([2.0, 1.0], [1.0, 3.0, 3.0, 1.0])
    w = np.logspace(-2, 2, 9)
    np.testing.assert_allclose(np.asarray(siso_freqresp(sys, w)), control.tf([2, 1], [1, 3, 3, 1])(1j * w), rtol=1e-12)


# --------------------------------------------------------------------------------------
# pidtune against the documented values
# --------------------------------------------------------------------------------------


def test_pi_matlab_example():
    """MATLAB doc / METRICS_AND_TUNING.md: 1/(s+1)^3, wc = 0.5205, PM = 60 -> Kp 1.1366, Ki 0.4541."""
    g, info = pidtune(([1.0], [1.0, 3.0, 3.0, 1.0]), 0.5205, 60.0, "PI")
    assert g.kp == pytest.approx(1.1366, abs=1e-4)
    assert g.ki == pytest.approx(0.4541, abs=1e-4)
    assert g.kd == 0.0
    assert info.crossover == pytest.approx(0.5205, rel=1e-9)
    assert info.phase_margin == pytest.approx(60.0, abs=1e-7)
    assert info.stable


def test_gap_plant_reproduces_table1_mode1(params):
    """The paper's gap-mode plant (Table 3 anti-drive, K1a = K2a = 0.01, m = 1 kg, l = 0.3 m),
    unfiltered double-zero PID at Table 2's (23.4867 rad/s, 75.082 deg) -> Table 1 row 1."""
    paper = dataclasses.replace(params, m=jnp.asarray(1.0), l=jnp.asarray(0.3))
    sys = mode_plant(paper, 1)  # V_a -> theta1 in the gap
    g, info = pidtune(sys, 23.4867, 75.082, "PID2Z", N=None)
    for got, want in zip((g.kp, g.ki, g.kd), (5149.0, 6388.0, 1037.0)):
        assert abs(got / want - 1) < 0.01
    assert math.isinf(g.N)
    assert g.kp ** 2 == pytest.approx(4 * g.ki * g.kd, rel=1e-10)
    assert info.stable and info.phase_margin == pytest.approx(75.082, abs=1e-6)


def test_default_gains_are_pidtune_output(params):
    """Provenance of Gains.default(): PID2Z with N = 100, 60 deg at 8.36 / 23.4867 / 8.36 rad/s."""
    gains, infos = pidtune_modes(params, (8.36, 23.4867, 8.36), (60.0, 60.0, 60.0), form="PID2Z", N=100.0)
    ref = Gains.default(dtype=jnp.float64)
    for k in ("kp", "ki", "kd", "N"):
        np.testing.assert_allclose(np.asarray(getattr(gains, k)), np.asarray(getattr(ref, k)), rtol=1e-4)
    assert all(i.stable for i in infos)


# python-control's polynomial method compares a NaN response at a spurious root; harmless here.
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("scale", [1.0, 0.7, 1.6])
def test_margins_agree_with_python_control(params, scale):
    """Achieved crossover, PM and gain margins equal stability_margins on the same loops,
    including detuned loops whose margins are not the requested ones."""
    loops = []
    for k in (0, 1):
        sys = mode_plant(params, k)
        g, _ = pidtune(sys, (8.36, 23.4867)[k], 60.0, "PID2Z", N=100.0)
        loops.append((sys, g._replace(kp=scale * g.kp, ki=scale * g.ki, kd=scale * g.kd)))
    sys = tf2ss([1.0], [1.0, 3.0, 3.0, 1.0])
    g, _ = pidtune(sys, 0.5205, 60.0, "PI")
    loops.append((sys, g._replace(kp=scale * g.kp, ki=scale * g.ki)))
    for sys, g in loops:
        m = loop_margins(sys, g)
        gm, pm, sm, wpc, wgc, wms = control.stability_margins(_ctrl_loop(sys, g), returnall=True)
        assert m.gain_crossovers.size == np.size(wgc)
        np.testing.assert_allclose(m.gain_crossovers, np.sort(wgc), rtol=1e-6)
        np.testing.assert_allclose(m.phase_margins, np.asarray(pm)[np.argsort(wgc)], atol=1e-5)
        _, pm_min, _, _, wgc_min, _ = control.stability_margins(_ctrl_loop(sys, g))
        assert m.phase_margin == pytest.approx(pm_min, abs=1e-5)
        assert m.crossover == pytest.approx(wgc_min, rel=1e-6)
        # gain margins at the finite phase crossovers python-control finds below 1e4 rad/s
        keep = (np.asarray(wpc) < 1e4) & np.isfinite(gm)
        ref = np.asarray(gm)[keep][np.argsort(np.asarray(wpc)[keep])]
        np.testing.assert_allclose(m.gain_margins[m.phase_crossovers < 1e4], ref, rtol=1e-5)


def test_closed_loop_poles_match_python_control_feedback(params):
    """The loop matrix (controller states included) has python-control's feedback poles,
    and the stability verdict flips where the lower gain margin says it must."""
    sys = mode_plant(params, 0)
    g, info = pidtune(sys, 8.36, 60.0, "PID2Z", N=100.0)
    ref = control.feedback(_ctrl_loop(sys, g), 1).poles()
    mine = np.linalg.eigvals(closed_loop_matrix(sys, g))
    assert mine.size == ref.size == 8
    for p in ref:
        assert np.min(np.abs(mine - p)) < 1e-6 * max(1.0, abs(p))
    assert info.stable
    gm_low = info.margins.gain_margins[0]  # < 1: the gain may only be reduced by this factor
    assert gm_low < 1
    for factor, stable in ((0.9 * gm_low, False), (1.1 * gm_low, True)):
        gs = g._replace(kp=factor * g.kp, ki=factor * g.ki, kd=factor * g.kd)
        poles, _ = closed_loop_poles(sys, gs)
        assert bool(np.all(poles.real < 0)) is stable
        assert bool(np.all(control.feedback(_ctrl_loop(sys, gs), 1).poles().real < 0)) is stable


def test_gap_loop_hidden_modes(params):
    """The gap loop V_a -> theta1 cannot move the drive's poles; they are reported apart."""
    sys = mode_plant(params, 1)
    g, info = pidtune(sys, 23.4867, 60.0, "PID2Z", N=100.0)
    drive = np.linalg.eigvals(np.asarray(sys.A)[2:5, 2:5])
    assert info.hidden_poles.size == 3
    for p in drive:
        assert np.min(np.abs(info.hidden_poles - p)) < 1e-8 * max(1.0, abs(p))
    assert info.closed_loop_poles.size == 6 + 2 - 3
    assert info.open_loop_unstable_poles.size == 1
    assert info.open_loop_unstable_poles[0].real == pytest.approx(
        math.sqrt(float(params.m * params.g * params.l / params.I1)), rel=2e-3)


def test_pid2z_closed_form_hits_the_target(params):
    """With the filter in the loop, L(j wc) = exp(j(-180 + PM)) exactly, and kp^2 = 4 ki kd."""
    sys = mode_plant(params, 0)
    for wc, pm, n in ((8.36, 60.0, 100.0), (5.0, 45.0, 30.0), (12.0, 70.0, None)):
        p_wc = siso_freqresp(sys, jnp.asarray([wc]))[0]
        kp, ki, kd = (float(v) for v in pid2z_gains(p_wc, wc, pm, n))
        l = complex(pid_freqresp(kp, ki, kd, n, wc) * p_wc)
        assert abs(l - np.exp(1j * np.deg2rad(-180 + pm))) < 1e-10
        assert kp ** 2 == pytest.approx(4 * ki * kd, rel=1e-12)


def test_pid2z_gains_differentiable(params):
    """Gains as a function of a plant parameter: jax.grad equals a central difference."""

    def kp_of(m):
        sys = mode_plant(dataclasses.replace(params, m=m), 0)
        p_wc = siso_freqresp(sys, jnp.asarray([8.36]))[0]
        return pid2z_gains(p_wc, 8.36, 60.0, 100.0)[0]

    m0 = jnp.asarray(0.09)
    grad = float(jax.grad(kp_of)(m0))
    h = 1e-6
    fd = (float(kp_of(m0 + h)) - float(kp_of(m0 - h))) / (2 * h)
    assert grad == pytest.approx(fd, rel=1e-6)


def test_pidf_search_meets_constraints_and_beats_pid2z(params):
    """PIDF: |L(j wc)| = 1, PM >= target, stable, and a score no worse than the filtered
    double-zero PID at the same crossover (which lies in its search space)."""
    sys = mode_plant(params, 0)
    g, info = pidtune(sys, 8.36, 60.0, "PIDF")
    assert info.stable
    assert info.phase_margin >= 60.0 - 1e-6
    assert info.crossover == pytest.approx(8.36, rel=1e-9)
    assert min(g.kp, g.ki, g.kd) >= 0 and math.isfinite(g.N)
    g2, info2 = pidtune(sys, 8.36, 60.0, "PID2Z", N=10 * 8.36)
    assert info.objective <= pidf_objective(sys, g2, 8.36) + 1e-12
    assert info.objective == pytest.approx(pidf_objective(sys, g, 8.36), rel=1e-9)


def test_automatic_crossover():
    """wc=None: the chosen loop is stable, keeps the margin and Ms <= 2, and the rule is stated."""
    g, info = pidtune(([1.0], [1.0, 3.0, 3.0, 1.0]), None, 60.0, "PI")
    assert info.crossover_source != "given" and "highest" in info.crossover_source
    assert info.stable and info.phase_margin >= 60.0 - 1e-6 and info.margins.sensitivity_peak <= 2.0
    # the next grid point up (x 10^0.05) is out of reach or violates one of the conditions
    try:
        _, up = pidtune(([1.0], [1.0, 3.0, 3.0, 1.0]), info.requested_crossover * 10 ** 0.05, 60.0, "PI")
    except ValueError:
        return
    assert not (up.stable and up.phase_margin >= 60 - 1e-6 and up.margins.sensitivity_peak <= 2.0)


def test_errors():
    with pytest.raises(ValueError, match="form"):
        pidtune(([1.0], [1.0, 1.0]), 1.0, 60.0, "PIDX")
    with pytest.raises(ValueError, match="cannot reach"):
        # 1/(s+1)^3 at 5 rad/s lags by 235 deg: a PI (phase in (-90, 0)) cannot give 60 deg
        pidtune(([1.0], [1.0, 3.0, 3.0, 1.0]), 5.0, 60.0, "PI")
    with pytest.raises(ValueError, match="SISO"):
        pidtune(linearize(Params.default(dtype=jnp.float64), 0), 8.36, 60.0)
    # A NaN coefficient or matrix entry (was blamed on the phase margin, or a LinAlgError).
    with pytest.raises(ValueError, match=r"denominator coefficients must be finite, got \[1.0, nan, 1.0\]"):
        pidtune(([1.0], [1.0, np.nan, 1.0]))
    good = mode_plant(Params.default(dtype=jnp.float64), 0)
    bad = dataclasses.replace(good, A=np.where(np.asarray(good.A) != 0, np.nan, 0.0))
    with pytest.raises(ValueError, match="matrix must be finite"):
        pidtune(bad, 8.36)


# --------------------------------------------------------------------------------------
# Lightly damped loops: no crossing may be missed (docs/reliability.md)
# --------------------------------------------------------------------------------------


def _res(zeta, wn=1.0):
    """Denominator of a resonance: s^2 + 2 zeta wn s + wn^2."""
    return [1.0, 2.0 * zeta * wn, wn * wn]


# (label, num, den, PID, python-control's Ms is trusted). Each loop crosses |L| = 1 or
# -180 deg inside a resonance (or an anti-resonance) far narrower than any fixed grid's
# step at the smaller dampings.
LIGHT_LOOPS = [
    ("issue: 1/(s^2+0.002s+1), PI", [1.0], _res(1e-3), PID(0.004, 4e-6, 0.0), True),
] + [
    (f"resonance zeta={z:g}", [1.0], _res(z), PID(4 * z, 4e-3 * z, 0.0), True) for z in (1e-2, 1e-4)
] + [
    (f"integrator x resonance zeta={z:g}", [100.0], np.polymul([1.0, 0.0], _res(z, 10.0)), PID(0.5, 0.05, 0.0),
     False) for z in (1e-3, 1e-4)
] + [
    (f"two resonances zeta={z:g}", [1.0], np.polymul(_res(z), _res(z, 3.0)), PID(20 * z, 2 * z, 2 * z), True)
    for z in (1e-3, 1e-4)
] + [
    (f"non-minimum-phase zero, zeta={z:g}", [-0.2, 1.0], _res(z), PID(4 * z, 4e-3 * z, 0.0, 50.0), True)
    for z in (1e-3, 1e-4)
] + [
    ("anti-resonance (zeros zeta=1e-4)", _res(1e-4, 2.0), np.polymul([1.0, 1.0], _res(0.3)),
     PID(0.8, 0.3, 0.05, 100.0), True),
]


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("label, num, den, g, ms_trusted", LIGHT_LOOPS, ids=[c[0] for c in LIGHT_LOOPS])
def test_margins_of_lightly_damped_loops_match_python_control(label, num, den, g, ms_trusted):
    """Every gain and phase crossover of python-control's stability_margins (its exact
    polynomial method), with the same margins; Ms against python-control's response."""
    m = loop_margins((num, den), g)
    loop = _ctrl_loop(tf2ss(num, den), g)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(loop, returnall=True)
    order = np.argsort(wgc)
    assert m.gain_crossovers.size == np.size(wgc) >= 1
    np.testing.assert_allclose(m.gain_crossovers, np.asarray(wgc)[order], rtol=1e-9)
    np.testing.assert_allclose(m.phase_margins, np.asarray(pm)[order], atol=1e-5)
    # Far above every pole and zero the phase of some of these loops creeps towards -180
    # deg (as -180 + 1e-3/w for the first); python-control's polynomial roots then put
    # round-off "crossings" at ~1e6 rad/s. Compare below 1e4 rad/s.
    keep = (np.asarray(wpc) > 0) & (np.asarray(wpc) < 1e4)
    assert np.all(m.phase_crossovers < 1e4)
    np.testing.assert_allclose(m.phase_crossovers, np.sort(np.asarray(wpc)[keep]), rtol=1e-9)
    np.testing.assert_allclose(m.gain_margins, np.asarray(gm)[keep][np.argsort(np.asarray(wpc)[keep])], rtol=1e-7)
    _, pm_min, sm_min, _, wgc_min, wms_min = control.stability_margins(loop)
    assert m.phase_margin == pytest.approx(pm_min, abs=1e-5)
    assert m.crossover == pytest.approx(wgc_min, rel=1e-9)
    # Ms: python-control's own L at our peak frequency gives our Ms, and no frequency of
    # a dense grid across the resonances (python-control's evaluation) exceeds it.
    assert 1.0 / abs(1.0 + loop(1j * m.sensitivity_peak_frequency)) == pytest.approx(m.sensitivity_peak, rel=1e-9)
    w = np.concatenate([np.linspace(0.5, 3.5, 20001), np.linspace(9.0, 11.0, 2001), np.logspace(-3, 3, 2001)])
    assert np.max(1.0 / np.abs(1.0 + loop(1j * w))) <= m.sensitivity_peak * (1 + 1e-9)
    if ms_trusted:
        assert m.sensitivity_peak == pytest.approx(1.0 / sm_min, rel=1e-6)
        assert m.sensitivity_peak_frequency == pytest.approx(wms_min, rel=1e-6)


def test_issue_example_phase_margin_is_30_degrees():
    """The reported case: a fixed log grid stepped over both resonance crossings (PM 90.2
    deg); python-control says 30.0 deg at 1.0017 rad/s, with Ms = 1 / 0.41421."""
    m = loop_margins(([1.0], _res(1e-3)), PID(0.004, 4e-6, 0.0))
    assert m.gain_crossovers.size == 3
    assert m.phase_margin == pytest.approx(30.0, abs=1e-3)
    assert m.crossover == pytest.approx(1.00173, rel=1e-5)
    assert m.sensitivity_peak == pytest.approx(1 / 0.41421, rel=1e-4)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_pidtune_screens_lightly_damped_loops_robustly():
    """pidtune's automatic crossover and PIDF search judge candidates with the robust
    margins: whatever they return, python-control confirms PM >= target, Ms <= 2 (auto)
    and closed-loop stability. (A fixed grid accepted PI at wc = 1 rad/s on the
    resonance below, whose Ms is 2.73.)"""
    returned = 0
    cases = [(([1.0], _res(1e-3)), None, "PI"), (([1.0], np.polymul([0.1, 1.0], _res(1e-3))), None, "PID2Z"),
             (([1.0], np.polymul([1.0, 1.0], _res(3e-4))), None, "PID2Z"),
             (([1.0], np.polymul([0.1, 1.0], _res(1e-4))), 4.0, "PIDF")]
    for plant, wc, form in cases:
        try:
            g, info = pidtune(plant, wc, 60.0, form)
        except ValueError as err:
            assert "no crossover" in str(err)
            continue
        returned += 1
        loop = _ctrl_loop(tf2ss(*plant), g)
        _, pm, sm, _, _, _ = control.stability_margins(loop)
        assert pm >= 60.0 - 1e-3
        assert info.phase_margin == pytest.approx(pm, abs=1e-5)
        if wc is None:
            assert 1.0 / sm <= 2.0 + 1e-9 and info.margins.sensitivity_peak <= 2.0
        assert np.all(control.feedback(loop, 1).poles().real < 0)
    assert returned >= 2
