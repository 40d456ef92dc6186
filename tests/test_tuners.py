"""The structured tuners and the robustness constraint.

float64 (conftest). Independent references: ``jaxsim.loop_margins`` (numpy, certified
crossing isolation, itself checked against python-control in tests/test_pidtune.py) for
the differentiable margins, central differences of ``loop_margins`` and of the residuals
for their derivatives, numpy re-computations of the Levenberg-Marquardt step and of the
mean square error, the strong Wolfe conditions for the L-BFGS steps.

Scenarios are short (0.5 s) and avoid contact-mode switches where derivatives are
compared (STYLE.md, pitfall 7): the hold-at-0.5-rad scenario of tests/test_tuning.py.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from jaxsim import Gains, Params, simulate, tuning

P = Params.default()
G = Gains.default()
# Gain sets from docs/tuning.md's study: Adam's (PM 45-49 deg) and Nelder-Mead's near
# bang-bang drive (PM 4.0 deg, Ms 16.5 in mode 0), with the default's 60 deg loops.
ADAM = Gains.from_arrays([172.31, 14972, 104.62], [92.869, 2917.6, 5.9175], [21.908, 2593.6, 14.374])
NM = Gains.from_arrays([1015.4, 1810.3, 137.21], [240.97, 1207, 0.74882], [114.68, 97.907, 19.396])


@pytest.fixture(scope="module")
def plants():
    return tuning.margin_plants(P)


@pytest.fixture(scope="module")
def margins_fn():
    return jax.jit(tuning.mode_margins)


def _reference_margins(gains, modes=(0, 1, 2)):
    return [jaxsim.loop_margins(jaxsim.mode_plant(P, k), jaxsim.PID.from_gains(gains, k)) for k in modes]


def _row(history, k):
    """Row k of a TuneHistory's gains, as one Gains set."""
    g = history.gains
    return dataclasses.replace(g, kp=g.kp[k], ki=g.ki[k], kd=g.kd[k])


# --- differentiable margins ---------------------------------------------------------------

def _random_gains(seed):
    # Default gains scaled by factors in [1/3, 3] (log-uniform): detuned loops, some with
    # small or negative phase margins.
    f = np.exp(np.random.default_rng(seed).uniform(-1.1, 1.1, (3, 3)))
    return Gains.from_arrays(np.asarray(G.kp) * f[0], np.asarray(G.ki) * f[1], np.asarray(G.kd) * f[2])


@pytest.mark.parametrize("name", ["default", "adam", "nelder-mead", "random0", "random1", "random2"])
def test_margins_match_loop_margins(plants, margins_fn, name):
    """PM to 1e-6 deg, crossover and Ms to 1e-7 relative, on tuned and detuned loops."""
    gains = {"default": G, "adam": ADAM, "nelder-mead": NM}.get(name) or _random_gains(int(name[-1]))
    m = margins_fn(plants, gains)
    for k, ref in enumerate(_reference_margins(gains)):
        assert int(m.n_crossovers[k]) == ref.gain_crossovers.size
        np.testing.assert_allclose(float(m.phase_margin[k]), ref.phase_margin, rtol=0, atol=1e-6)
        np.testing.assert_allclose(float(m.crossover[k]), ref.crossover, rtol=1e-7)
        np.testing.assert_allclose(float(m.sensitivity_peak[k]), ref.sensitivity_peak, rtol=1e-7)
        # The peak is flat: its frequency is only located to ~sqrt(round-off).
        np.testing.assert_allclose(float(m.sensitivity_peak_frequency[k]), ref.sensitivity_peak_frequency, rtol=1e-4)


@pytest.mark.slow
def test_margin_gradients_match_central_differences_of_loop_margins(plants):
    """d(PM, Ms)/d log-gain of all three loops: reverse and forward mode against central
    differences (h = 1e-5) of the numpy loop_margins; measured agreement 1e-8 of the largest."""
    gmap = tuning.make_gain_map(ADAM, "all", "log")

    def f(theta):
        m = tuning.mode_margins(plants, gmap.to_gains(theta))
        return jnp.concatenate([m.phase_margin, m.sensitivity_peak])

    theta = jnp.zeros(9)
    j_rev = np.asarray(jax.jit(jax.jacrev(f))(theta))
    j_fwd = np.asarray(jax.jit(jax.jacfwd(f))(theta))

    # Central differences of loop_margins; gain (row i, mode k) moves loop k only, so only
    # that loop is measured (the zeros elsewhere are checked on the AD Jacobian below).
    h = 1e-5
    j_fd = np.zeros((6, 9))
    for j, name in enumerate(gmap.names):
        k = int(name[2])
        e = np.zeros(9)
        e[j] = h
        (mp,), (mm,) = (_reference_margins(gmap.to_gains(jnp.asarray(s * e)), (k,)) for s in (1, -1))
        j_fd[k, j] = (mp.phase_margin - mm.phase_margin) / (2 * h)
        j_fd[3 + k, j] = (mp.sensitivity_peak - mm.sensitivity_peak) / (2 * h)
    scale = np.max(np.abs(j_fd), axis=1, keepdims=True)  # per output: deg or 1 per unit theta
    np.testing.assert_allclose(j_rev / scale, j_fd / scale, rtol=0, atol=1e-6)
    np.testing.assert_allclose(j_fwd, j_rev, rtol=1e-10, atol=1e-12)
    # Mode k's margins depend on mode k's gains only (columns kp_k, ki_k, kd_k).
    own = np.zeros((6, 9), bool)
    for k in range(3):
        own[[k, 3 + k], k::3] = True
    assert np.all(j_rev[~own] == 0) and np.all(np.abs(j_rev[own]) > 0)


def test_margin_penalty_values_and_a_loop_without_crossover():
    m = tuning.SmoothMargins(phase_margin=jnp.asarray([25.0, 45.0, jnp.inf]), crossover=jnp.ones(3),
                             sensitivity_peak=jnp.asarray([2.5, 1.5, 3.0]), sensitivity_peak_frequency=jnp.ones(3),
                             n_crossovers=jnp.asarray([1, 1, 0]))
    # (30 - 25)^2 + (2.5 - 2)^2 + (3 - 2)^2; the loop without crossover has no PM term.
    np.testing.assert_allclose(float(tuning.margin_penalty(m)), 25.0 + 0.25 + 1.0, rtol=1e-15)
    np.testing.assert_allclose(float(tuning.margin_penalty(m, 50.0, 1.4)), 625 + 25 + 1.1**2 + 0.1**2 + 1.6**2,
                               rtol=1e-14)
    g = jax.grad(lambda pm: tuning.margin_penalty(m._replace(phase_margin=pm)))(m.phase_margin)
    np.testing.assert_array_equal(np.asarray(g), [-10.0, 0.0, 0.0])  # finite: no inf reaches it


def test_nominal_plant_and_grid_options():
    batch = dataclasses.replace(P, B=jnp.asarray([1e-5, 2e-4, 3e-4]), m=jnp.asarray([0.08, 0.09, 0.12]))
    nom = tuning.nominal_params(batch)
    assert float(nom.B) == 2e-4 and float(nom.m) == 0.09 and np.ndim(nom.K) == 0
    with pytest.raises(ValueError, match="modes"):
        tuning.margin_plants(P, modes=(3,))
    with pytest.raises(ValueError, match="w_lo < w_hi"):
        tuning.margin_plants(P, w_lo=10.0, w_hi=1.0)
    with pytest.raises(ValueError, match="per_decade"):
        tuning.margin_plants(P, per_decade=5)


# --- the constrained loss -------------------------------------------------------------------

def _hold_scenario():
    theta = 0.5
    tau2 = float(P.m * P.g * P.l * np.sin(theta))
    i_d = -tau2 / (float(P.n) * float(P.K2d))
    x0 = jnp.asarray([theta, 0.0, float(P.n) * theta - tau2 / float(P.Kbar), 0.0, i_d, 0.0])
    c0 = jnp.asarray([float(P.R_d) * i_d / float(G.ki[0]), 0.0])
    return dict(t_final=0.5, x0=x0, controller_state0=c0, save_every=10), jaxsim.sine(0.05, 0.5, theta)


HOLD, HOLD_REF = _hold_scenario()


@pytest.mark.slow
def test_margin_term_of_the_loss():
    """loss = mean RMSE + w * sum(max(0, 65 - PM)^2 + max(0, Ms - 1.2)^2), PM and Ms from loop_margins."""
    gmap = tuning.make_gain_map(G, "all", "log")
    con = tuning.make_loss(P, HOLD_REF, gain_map=gmap, margin_weight=0.01, min_phase_margin=65.0,
                           max_sensitivity=1.2, **HOLD)
    theta = jnp.asarray([0.3, 0.0, 0.2, 0.0, 0.0, 0.1, 0.1, 0.0, -0.2])
    v1, terms = jax.jit(con)(theta)
    v0 = np.mean(np.asarray(terms.loss))  # the unconstrained loss: the mean per-plant RMSE
    ref = _reference_margins(gmap.to_gains(theta))
    pen = sum(max(0.0, 65.0 - m.phase_margin) ** 2 + max(0.0, m.sensitivity_peak - 1.2) ** 2 for m in ref)
    assert pen > 1.0  # every loop of this set violates PM >= 65 deg
    np.testing.assert_allclose(float(v1), float(v0) + 0.01 * pen, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(terms.phase_margin), [m.phase_margin for m in ref], atol=1e-6)
    np.testing.assert_allclose(float(terms.margin_penalty), pen, rtol=1e-8)


@pytest.mark.parametrize("kwargs,match", [
    (dict(margin_weight=-1.0), "margin_weight"),
    (dict(margin_weight=1.0, min_phase_margin=0.0), "min_phase_margin"),
    (dict(margin_weight=1.0, min_phase_margin=180.0), "min_phase_margin"),
    (dict(margin_weight=1.0, max_sensitivity=1.0), "max_sensitivity"),
    (dict(max_time=0.0), "max_time"),
    (dict(forward_time=-1.0), "forward_time"),
])
def test_bad_constraint_and_budget_options_raise_before_tracing(kwargs, match):
    for tuner in (tuning.tune, tuning.tune_lbfgs, tuning.tune_levenberg_marquardt):
        with pytest.raises(ValueError, match=match):
            tuner(P, G, jaxsim.step(0.5), steps=1, t_final=0.1, **kwargs)
    with pytest.raises(ValueError, match=match):
        tuning.tune_gradient_free(P, G, jaxsim.step(0.5), max_evals=1, t_final=0.1, **kwargs)


# --- Levenberg-Marquardt -----------------------------------------------------------------------

@pytest.mark.slow
def test_residuals_mean_square_and_jacobian():
    """||r||^2 is the mean over plants of the MSE on the save_every grid (numpy from simulate);
    the aux loss is make_loss's value on that grid; J^T r from forward mode matches central
    differences of ||r||^2 / 2 (no switches in this scenario)."""
    params = dataclasses.replace(P, K=jnp.asarray([1e6, 7e5]))
    gmap = tuning.make_gain_map(G, "mode0", "log")
    res = tuning.make_residuals(params, HOLD_REF, gain_map=gmap, **HOLD)
    theta = jnp.asarray([0.2, -0.1, 0.1])
    res_c = jax.jit(res)
    r, aux = res_c(theta)
    traj = simulate(params, gmap.to_gains(theta), HOLD_REF, **HOLD)
    assert np.all(np.asarray(traj.mode) == 0)
    e = np.asarray(traj.x[..., 0] - traj.ref)
    assert r.shape == (e.size,) and e.shape == (2, 51)  # 0.5 s every 10 ms, both ends
    np.testing.assert_allclose(float(r @ r), np.mean(np.mean(e**2, axis=-1)), rtol=1e-12)
    loss = tuning.make_loss(params, HOLD_REF, gain_map=gmap, **HOLD)
    np.testing.assert_allclose(float(aux["loss"]), float(loss(theta)[0]), rtol=1e-12)
    np.testing.assert_allclose(float(aux["loss"]), np.mean(np.sqrt(np.mean(e**2, axis=-1))), rtol=1e-12)
    jac = np.asarray(jax.jit(jax.jacfwd(lambda th: res(th)[0]))(theta))
    F = lambda th: float(jnp.sum(res_c(th)[0] ** 2))  # the compiled residuals again
    h = 1e-6
    fd = np.array([(F(theta + h * v) - F(theta - h * v)) / (2 * h) for v in jnp.eye(3)])
    np.testing.assert_allclose(2 * jac.T @ np.asarray(r), fd, rtol=1e-6)


@pytest.mark.slow
def test_levenberg_marquardt_steps_and_history():
    gmap = tuning.make_gain_map(G, "mode0", "log")
    res = tuning.make_residuals(P, HOLD_REF, gain_map=gmap, **HOLD)
    out = tuning.tune_levenberg_marquardt(P, G, HOLD_REF, steps=8, mask="mode0", damping=1e-2, **HOLD)
    h, info = out.history, out.info
    assert out.method == "levenberg-marquardt" and h.loss.shape == info["accepted"].shape
    # The first trial is theta0 + delta with (J^T J + mu diag(J^T J)) delta = -J^T r, J by
    # central differences of the residuals (numpy).
    res_c = jax.jit(res)
    f = lambda th: res_c(th)[0]
    r0 = np.asarray(f(jnp.zeros(3)))
    hh = 1e-6
    J = np.stack([(np.asarray(f(hh * v)) - np.asarray(f(-hh * v))) / (2 * hh) for v in jnp.eye(3)], axis=1)
    A, g = J.T @ J, J.T @ r0
    delta = np.linalg.solve(A + 1e-2 * np.diag(np.diag(A)), -g)
    delta *= min(1.0, 1.0 / np.max(np.abs(delta)))
    np.testing.assert_allclose(gmap.from_gains(_row(h, 1)), delta, rtol=1e-5)
    # Only descent is accepted; the objective of the accepted points falls strictly.
    obj = info["objective"][info["accepted"]]
    assert np.all(np.diff(obj) < 0) and obj[-1] < 0.5 * obj[0], obj
    assert np.all(np.isfinite(h.grad_norm[info["accepted"]])) and np.all(np.isnan(h.grad_norm[~info["accepted"]]))
    # Damping follows the gain ratio: down after an acceptance, doubled-up after rejections.
    mu = info["damping"]
    assert np.all((mu[1:] < mu[:-1]) | ~info["accepted"][1:])
    # The reported loss is the residuals' (make_loss's on the same grid, see
    # test_residuals_mean_square_and_jacobian) at the best gains; costs / clocks are monotone.
    np.testing.assert_allclose(out.loss, float(res_c(gmap.from_gains(out.gains))[1]["loss"]), rtol=1e-12)
    assert np.all(np.diff(h.cpu_time) >= 0) and np.all(np.diff(h.n_simulations) >= 1) and h.cost[-1] > 0
    assert out.compile_time > 0 and out.stop_reason in ("steps", "gtol", "xtol", "damping")


# --- L-BFGS, CMA-ES, budgets -------------------------------------------------------------------

@pytest.mark.slow
def test_lbfgs_steps_satisfy_the_wolfe_conditions():
    gmap = tuning.make_gain_map(G, "mode0", "log")
    out = tuning.tune_lbfgs(P, G, HOLD_REF, steps=3, mask="mode0", forward_time=1.0, **HOLD)
    h = out.history
    assert out.method == "lbfgs" and h.loss.shape == (4,)
    assert h.n_simulations[-1] == 1 + out.info["linesearch_steps"].sum()
    # The loss and its slopes along each step from an independent forward program: central
    # differences (no switches in this scenario, so they are accurate to ~1e-8).
    loss = tuning.make_loss(P, HOLD_REF, gain_map=gmap, **HOLD)
    f = jax.jit(lambda th: loss(th)[0])
    thetas = [gmap.from_gains(_row(h, i)) for i in range(4)]
    eps = 1e-5

    def slope(th, d):
        u = d / np.linalg.norm(d)
        return float(f(th + eps * u) - f(th - eps * u)) / (2 * eps) * np.linalg.norm(d)

    for a, b in zip(thetas[:-1], thetas[1:]):
        fa, fb = float(f(a)), float(f(b))
        d = np.asarray(b - a)
        sa, sb = slope(a, d), slope(b, d)
        assert sa < 0
        assert fb <= fa + 1e-4 * sa  # sufficient decrease (optax's slope_rtol)
        assert abs(sb) <= 0.9 * abs(sa) + 1e-9  # curvature (curv_rtol)
    np.testing.assert_allclose(h.loss, [float(f(t)) for t in thetas], rtol=1e-12)
    assert np.isfinite(h.rmse_mean[-1]) and h.loss[-1] < h.loss[0]


def test_cma_es_is_seeded_and_spends_its_budget():
    """From detuned mode-0 gains (kp0 / 2, ki0 x 2, kd0 / 2: the loss is 10x the tuned
    one), 20 evaluations of CMA-ES (population 7) cut the loss by more than half; the same
    seed gives the same history bit for bit, another seed another one."""
    pytest.importorskip("cma")
    detuned = dataclasses.replace(G, kp=G.kp.at[0].multiply(0.5), ki=G.ki.at[0].multiply(2.0),
                                  kd=G.kd.at[0].multiply(0.5))
    kw = dict(max_evals=20, method="cma-es", mask="mode0", initial_step=0.3, forward_time=1.0, **HOLD)
    a = tuning.tune_gradient_free(P, detuned, HOLD_REF, seed=3, **kw)
    b = tuning.tune_gradient_free(P, detuned, HOLD_REF, seed=3, **kw)
    c = tuning.tune_gradient_free(P, detuned, HOLD_REF, seed=4, **kw)
    assert a.method == "cma-es" and a.history.loss.shape == (20,) and a.stop_reason == "max_evals"
    assert a.history.loss[0] == a.initial_loss  # the first row is the starting point
    np.testing.assert_array_equal(a.history.loss, b.history.loss)
    np.testing.assert_array_equal(np.asarray(a.gains.kp), np.asarray(b.gains.kp))
    assert not np.array_equal(a.history.loss[1:], c.history.loss[1:])
    for r in (a, c):
        assert r.loss < 0.5 * r.initial_loss, (r.loss, r.initial_loss)
        assert r.loss == np.min(r.history.loss)
    # Only mode 0's gains move.
    for name in ("kp", "ki", "kd"):
        np.testing.assert_array_equal(np.asarray(getattr(a.gains, name))[1:], np.asarray(getattr(G, name))[1:])


def test_cpu_time_budget_stops_the_tuner():
    # Random search: it never converges, so only the budget can stop it.
    out = tuning.tune_gradient_free(P, G, HOLD_REF, max_evals=10**6, max_time=0.5, method="random", mask="mode0",
                                    **HOLD)
    h = out.history
    assert out.stop_reason == "max_time" and 1 < h.loss.size < 10**6
    # The budget is checked before each evaluation: every row but the last started before it ran out.
    assert np.all(h.cpu_time[:-1] < 0.5)
    np.testing.assert_allclose(h.cost, h.cpu_time / out.info["forward_time"])


# --- gradients through the saturation -----------------------------------------------------------

@pytest.mark.slow
def test_back_calculation_gradient_through_the_saturation_matches_the_event_located_reference():
    """With the preset's ±24 V drive limit saturating on both steps of a 4 s staircase, the
    back-calculation anti-windup's gradient of the RMSE over the three mode-0 gains (the
    contact loop whose gradients the clamp gets most wrong) is within 1 % of central
    differences of the event-located scipy integrator: measured 0.57 %, where the clamp's
    is 8.9 % off. With the switch-time term (make_loss(switch_times=True)) it is 0.24 %, and
    0.08 % at half the step: what is left is of order dt, while the exact derivative of the
    fixed-step loop keeps its 0.6 % (docs/tuning.md has the 20 s case, all nine gains)."""
    from jaxsim.scipy_sim import simulate_scipy

    ref = jaxsim.paper_reference(1.0, 2.0)
    tf = 4.0
    gmap = tuning.make_gain_map(G, "mode0", "log")
    h = 3e-3

    def truth(anti_windup):
        def ref_loss(theta):
            r = simulate_scipy(P, gmap.to_gains(jnp.asarray(theta)), ref, t_final=tf, anti_windup=anti_windup)
            return np.sqrt(np.mean((r.x[:, 0] - r.ref) ** 2))

        return np.array([(ref_loss(h * e) - ref_loss(-h * e)) / (2 * h) for e in np.eye(gmap.size)])

    def relative_error(anti_windup, exact, dt=1e-3, **options):
        loss = tuning.make_loss(P, ref, gain_map=gmap, t_final=tf, anti_windup=anti_windup, dt=dt,
                                save_every=round(1e-3 / dt), **options)
        g = np.asarray(jax.grad(lambda th: loss(th)[0])(jnp.zeros(gmap.size)))
        return np.linalg.norm(g - exact) / np.linalg.norm(exact)

    exact = truth("back_calculation")
    hard = relative_error("back_calculation", exact)
    assert hard < 0.01
    timed = relative_error("back_calculation", exact, switch_times=True)
    assert timed < 0.004 and timed < 0.6 * hard
    assert relative_error("back_calculation", exact, dt=5e-4, switch_times=True) < 0.5 * timed
    assert relative_error("clamp", truth("clamp")) > 0.05  # the same check sees the clamp's switching error
