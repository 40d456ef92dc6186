"""Gain tuning: free-gain maps, risk measures, loss terms, gradients, the optimiser loops.

float64 (conftest). Independent references: numpy re-computations of every loss term and
of the CVaR (Rockafellar-Uryasev's minimisation form, by brute force), central finite
differences of the closed-loop loss, forward mode against reverse mode, and the
event-located scipy integrator ``jaxsim.scipy_sim`` for gradients across switches.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxsim
from jaxsim import Gains, Params, Trajectory, simulate, tuning

P = Params.default()
G = Gains.default()


def _hold_scenario(params=P):
    """Hold 0.5 rad from equilibrium and track a slow +-0.05 rad sine: the positive flank
    stays loaded by gravity, so the contact mode never changes (no switch anywhere)."""
    theta = 0.5
    tau2 = float(params.m * params.g * params.l * np.sin(theta))
    r3 = tau2 / float(params.Kbar)
    i_d = -tau2 / (float(params.n) * float(params.K2d))
    x0 = jnp.asarray([theta, 0.0, float(params.n) * theta - r3, 0.0, i_d, 0.0])
    c0 = jnp.asarray([float(params.R_d) * i_d / float(G.ki[0]), 0.0])
    return x0, c0, jaxsim.sine(amplitude=0.05, frequency=0.5, offset=theta)


# --- free gains ---------------------------------------------------------------------------

def test_gain_mask_parsing():
    np.testing.assert_array_equal(tuning.gain_mask("all"), np.ones((3, 3), bool))
    np.testing.assert_array_equal(tuning.gain_mask("drive"), [[1, 0, 1]] * 3)
    np.testing.assert_array_equal(tuning.gain_mask("anti_drive"), [[0, 1, 0]] * 3)
    m = tuning.gain_mask("kp0, kd1,ki2")
    assert m.sum() == 3 and m[0, 0] and m[2, 1] and m[1, 2]
    gm = Gains(kp=np.array([True, False, False]), ki=np.zeros(3, bool), kd=np.array([False, False, True]))
    np.testing.assert_array_equal(tuning.gain_mask(gm), [[1, 0, 0], [0, 0, 0], [0, 0, 1]])
    for bad in ("kq0", "kp3", "everything"):
        with pytest.raises(ValueError, match="unknown entry"):
            tuning.gain_mask(bad)
    with pytest.raises(ValueError, match="selects no gain"):
        tuning.gain_mask(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="shape"):
        tuning.gain_mask(np.ones((2, 3)))


def test_gain_map_roundtrip_sign_and_projection():
    gmap = tuning.make_gain_map(G, "drive", "log")
    assert gmap.size == 6 and gmap.names == ("kp0", "kp2", "ki0", "ki2", "kd0", "kd2")
    theta = jnp.asarray([0.3, -0.2, 1.0, -40.0, 0.0, 2.0])
    g = gmap.to_gains(theta)
    np.testing.assert_allclose(g.kp, [G.kp[0] * np.exp(0.3), G.kp[1], G.kp[2] * np.exp(-0.2)], rtol=1e-14)
    assert float(g.ki[2]) > 0  # exp(-40) keeps the sign however far theta goes
    np.testing.assert_allclose(gmap.from_gains(g), theta, rtol=1e-12, atol=1e-12)
    rel = tuning.make_gain_map(G, "all", "relative")
    th = rel.project(jnp.full((9,), -3.0))
    g = rel.to_gains(th)
    assert np.all(np.asarray(jnp.stack([g.kp, g.ki, g.kd])) == 0.0)  # projected onto gain >= 0
    zero_kd = Gains(kp=G.kp, ki=G.ki, kd=jnp.zeros(3))
    with pytest.raises(ValueError, match="log parameterization needs free gains > 0"):
        tuning.make_gain_map(zero_kd, "all", "log")
    tuning.make_gain_map(zero_kd, "kp0,ki0", "log")  # fixed zero gains are fine


# --- risk measures and loss terms -------------------------------------------------------------

def _cvar_ru(values, alpha):
    """Rockafellar-Uryasev: CVaR = min_c c + E[max(0, v - c)] / alpha; the minimum of this
    piecewise-linear convex function is at one of the sample values."""
    v = np.asarray(values)
    return min(c + np.mean(np.maximum(0.0, v - c)) / alpha for c in v)


@pytest.mark.parametrize("n,tail", [(8, 1.0), (8, 0.25), (10, 0.3), (10, 0.35), (7, 0.5), (5, 0.2), (5, 0.01)])
def test_cvar_matches_rockafellar_uryasev(n, tail):
    """jaxsim.cvar at level alpha = 1 - tail: the worst ``tail`` fraction, on JAX and on host data."""
    v = np.random.default_rng(n).normal(size=n)
    np.testing.assert_allclose(float(jaxsim.cvar(jnp.asarray(v), 1.0 - tail)), _cvar_ru(v, tail), rtol=1e-12)
    np.testing.assert_allclose(jaxsim.cvar(v, 1.0 - tail), _cvar_ru(v, tail), rtol=1e-12)


def test_cvar_limits_and_gradient():
    v = jnp.asarray([0.3, 0.1, 0.7, 0.2])
    np.testing.assert_allclose(jaxsim.cvar(v, 0.0), 0.325, rtol=1e-14)  # level 0: the mean
    np.testing.assert_allclose(jaxsim.cvar(v, 0.75), 0.7, rtol=1e-14)
    np.testing.assert_allclose(jaxsim.cvar(v, 0.9), 0.7, rtol=1e-14)  # tail < 1/n: the maximum
    # (1 - alpha) n = 1.5: worst in full, second worst with weight 1/2, over 1.5.
    np.testing.assert_allclose(jax.grad(lambda x: jaxsim.cvar(x, 0.625))(v), [1 / 3, 0, 2 / 3, 0], rtol=1e-14)
    with pytest.raises(ValueError, match="alpha"):
        jaxsim.cvar(v, 1.0)


def _fake_traj(y, u, ref, diverged):
    n, t = y.shape
    x = jnp.zeros((n, t, 6)).at[..., 0].set(y)
    return Trajectory(t=jnp.arange(t) * 1e-3, x=x, mode=jnp.zeros((n, t), jnp.int32),
                      u=jnp.asarray(u), ref=jnp.asarray(ref), controller_state=jnp.zeros((n, t, 2)),
                      diverged=jnp.asarray(diverged))


@pytest.mark.slow
def test_per_plant_loss_terms_against_numpy():
    rng = np.random.default_rng(3)
    t = 200
    ref = np.where(np.arange(t) < 120, 1.0, 0.2)  # up from y0 = 0, then down at sample 120
    y = np.stack([ref + 0.1 * rng.normal(size=t), 0.5 * ref + 0.05 * np.sin(np.arange(t)), np.full(t, np.nan)])
    y[:, 0] = 0.0
    y[2, :50] = 0.3  # a run that diverged at sample 50: NaN afterwards, as simulate reports
    u = 30.0 * rng.normal(size=(3, t, 2))
    u[2, 50:] = np.nan
    traj = _fake_traj(y, u, ref, [False, False, True])
    kw = dict(overshoot_weight=0.7, effort_weight=1e-4, voltage_weight=2e-3, voltage_limit=20.0, divergence_penalty=5.0)
    terms = tuning.per_plant_loss(traj, **kw)
    for b in range(2):
        e = y[b] - ref
        rmse = np.sqrt(np.mean(e**2))
        direction = np.where(np.arange(t) < 120, 1.0, -1.0)  # sign of the last reference jump
        over = np.sqrt(np.mean(np.maximum(0.0, direction * e) ** 2) + 1e-12) - 1e-6
        tt = np.arange(t) * 1e-3
        effort = (np.trapezoid(u[b, :, 0] ** 2, tt) + np.trapezoid(u[b, :, 1] ** 2, tt)) / tt[-1]
        volt = np.mean(np.sum(np.maximum(0.0, np.abs(u[b]) - 20.0) ** 2, axis=-1))
        np.testing.assert_allclose(terms.rmse[b], rmse, rtol=1e-12)
        np.testing.assert_allclose(terms.overshoot[b], over, rtol=1e-10)
        np.testing.assert_allclose(terms.effort[b], effort, rtol=1e-12)
        np.testing.assert_allclose(terms.voltage[b], volt, rtol=1e-12)
        np.testing.assert_allclose(terms.loss[b], rmse + 0.7 * over + 1e-4 * effort + 2e-3 * volt, rtol=1e-12)
    assert float(terms.loss[2]) == 5.0 and bool(terms.diverged[2])
    # The NaN samples of the diverged run must not reach the gradient of the batch.
    g = jax.grad(lambda yy: jnp.sum(tuning.per_plant_loss(_fake_traj(yy, u, ref, [False, False, True]), **kw).loss))(
        jnp.asarray(y))
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g[2]) == 0)


# --- gradients ------------------------------------------------------------------------------

@pytest.mark.slow
def test_reverse_forward_and_finite_differences_agree_without_switches():
    """Two plants (K differs), CVaR with a fractional weight, all nine log-gains."""
    x0, c0, ref = _hold_scenario()
    params = dataclasses.replace(P, K=jnp.asarray([1e6, 7e5]))
    gmap = tuning.make_gain_map(G, "all", "log")
    loss = tuning.make_loss(params, ref, gain_map=gmap, risk="cvar", cvar_alpha=0.25, t_final=1.0,
                            x0=x0, controller_state0=c0)
    traj = simulate(params, G, ref, t_final=1.0, x0=x0, controller_state0=c0)
    assert np.all(np.asarray(traj.mode) == 0), "scenario must stay in positive contact"
    theta = jnp.asarray([0.1, -0.2, 0.05, 0.0, 0.3, -0.1, -0.05, 0.2, 0.1])
    (v_r, _), g_r = jax.jit(tuning.value_and_grad_fn(loss, "reverse"))(theta, params)
    (v_f, _), g_f = jax.jit(tuning.value_and_grad_fn(loss, "forward"))(theta, params)
    g_r, g_f = np.asarray(g_r), np.asarray(g_f)
    np.testing.assert_allclose(float(v_f), float(v_r), rtol=1e-14)
    np.testing.assert_allclose(g_f, g_r, rtol=1e-9, atol=1e-15)
    # Without switches only the mode-0 controller acts: the other six gains have no effect.
    assert np.all(g_r[[1, 2, 4, 5, 7, 8]] == 0) and np.all(g_f[[1, 2, 4, 5, 7, 8]] == 0)
    f = jax.jit(lambda th: loss(th)[0])
    for i in (0, 3, 6):
        h = 1e-6
        fd = (f(theta.at[i].add(h)) - f(theta.at[i].add(-h))) / (2 * h)
        np.testing.assert_allclose(g_r[i], float(fd), rtol=1e-6)
    assert abs(g_r[0]) > 1e-4 and abs(g_r[6]) > 1e-4  # not a vacuous check


@pytest.mark.slow
def test_smoothed_gradient_matches_its_finite_difference_across_switches():
    """With the mode blend (T = 1e-3 rad) and no drive limit (so no anti-windup clamp, the
    other discontinuity), the loss is smooth through the contact changes of a reversal."""
    params = Params.default(V_max_d=jnp.inf)
    ref = jaxsim.paper_reference(1.0, 1.0)
    kw = dict(t_final=2.0, mode_temperature=1e-3)
    traj = simulate(params, G, ref, t_final=2.0)
    assert int(jaxsim.count_switches(traj.mode)) >= 3, "the reversal must cross the gap"
    gmap = tuning.make_gain_map(G, "all", "log")
    loss = tuning.make_loss(params, ref, gain_map=gmap, **kw)
    theta = jnp.zeros(9)
    g = np.asarray(jax.jit(jax.grad(lambda th: loss(th)[0]))(theta))
    f = jax.jit(lambda th: loss(th)[0])
    for i in (0, 1, 2, 6, 8):  # drive in both contacts and the anti-drive in the gap
        h = 1e-5
        fd = float((f(theta.at[i].add(h)) - f(theta.at[i].add(-h))) / (2 * h))
        np.testing.assert_allclose(g[i], fd, rtol=2e-4, atol=1e-9)
    assert abs(g[1]) > 1e-7 and abs(g[2]) > 1e-3  # the gap gain and the negative-contact gain act here


@pytest.mark.slow
def test_hard_gradient_against_the_event_located_reference():
    """Without the drive limit the only discontinuities are the contact switches; the hard
    gradient then agrees with central differences of the event-located scipy integrator
    (the continuous-time loss) to well under 1 % in norm (docs/tuning.md has the 20 s case)."""
    from jaxsim.scipy_sim import simulate_scipy

    params = Params.default(V_max_d=jnp.inf)
    ref = jaxsim.paper_reference(1.0, 2.0)
    tf = 4.0
    gmap = tuning.make_gain_map(G, "drive", "log")
    loss = tuning.make_loss(params, ref, gain_map=gmap, t_final=tf)
    g = np.asarray(jax.grad(lambda th: loss(th)[0])(jnp.zeros(gmap.size)))

    def ref_loss(theta):
        r = simulate_scipy(params, gmap.to_gains(jnp.asarray(theta)), ref, t_final=tf)
        return np.sqrt(np.mean((r.x[:, 0] - r.ref) ** 2))

    h = 3e-3
    truth = np.array([(ref_loss(h * e) - ref_loss(-h * e)) / (2 * h) for e in np.eye(gmap.size)])
    err = np.linalg.norm(g - truth) / np.linalg.norm(truth)
    assert err < 0.01, (err, g, truth)  # measured 1.6e-3


@pytest.mark.slow
def test_divergent_plant_gets_the_penalty_and_a_finite_gradient():
    params = dataclasses.replace(P, K=jnp.asarray([1e6, 1e10]))  # RK4 unstable on the stiff mesh
    gmap = tuning.make_gain_map(G, "mode0", "log")
    loss = tuning.make_loss(params, gain_map=gmap, t_final=0.5, divergence_penalty=3.0)
    (value, terms), grad = jax.value_and_grad(loss, has_aux=True)(jnp.zeros(3))
    np.testing.assert_array_equal(terms.diverged, [False, True])
    assert float(terms.loss[1]) == 3.0
    np.testing.assert_allclose(float(value), (float(terms.loss[0]) + 3.0) / 2, rtol=1e-14)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)


def test_loss_does_not_retrace_for_new_plants():
    gmap = tuning.make_gain_map(G, "all", "log")
    p1 = dataclasses.replace(P, B=jnp.asarray([5e-5, 2e-4]))
    f = jax.jit(tuning.make_loss(p1, gain_map=gmap, t_final=0.2))
    f(jnp.zeros(9), p1)
    n = f._cache_size()
    theta = jnp.full((9,), 0.1, dtype=jnp.float64)  # (a plain jnp.full(..., 0.1) is weakly typed)
    v2, _ = f(theta, dataclasses.replace(p1, B=jnp.asarray([3e-4, 1e-5])))
    assert f._cache_size() == n
    direct = simulate(dataclasses.replace(p1, B=jnp.asarray([3e-4, 1e-5])), gmap.to_gains(theta),
                      t_final=0.2)
    np.testing.assert_allclose(float(v2), float(jnp.mean(jaxsim.rmse_arrays(direct.x[..., 0], direct.ref))),
                               rtol=1e-12)


@pytest.mark.slow
def test_traced_plants_skip_friction_they_do_not_have():
    """Friction is decided on the plants the loss is built with: the jitted loss, plants
    traced, has no friction torque (no tanh in its program) and equals the eager loss;
    plants with friction given later are refused (concrete) or give NaN (traced); a loss
    built on plants with friction runs it."""
    gmap = tuning.make_gain_map(G, "all", "log")
    p1 = dataclasses.replace(P, B=jnp.asarray([5e-5, 2e-4]))
    theta = jnp.full((9,), 0.1, dtype=jnp.float64)
    for gradient in ("autodiff", "adjoint"):
        loss = tuning.make_loss(p1, gain_map=gmap, t_final=0.2, gradient=gradient)
        f = jax.jit(lambda th, pl: loss(th, pl)[0])
        assert "tanh" not in f.lower(theta, p1).as_text()
        np.testing.assert_allclose(float(f(theta, p1)), float(loss(theta, p1)[0]), rtol=1e-12)
        rough = dataclasses.replace(p1, Tc1=jnp.asarray(0.05))
        assert np.isnan(float(f(theta, rough)))
        with pytest.raises(ValueError, match="friction"):
            loss(theta, rough)
        loss_f = tuning.make_loss(rough, gain_map=gmap, t_final=0.2, gradient=gradient)
        g = jax.jit(lambda th, pl: loss_f(th, pl)[0])
        assert "tanh" in g.lower(theta, rough).as_text()
        direct = simulate(rough, gmap.to_gains(theta), t_final=0.2)
        np.testing.assert_allclose(float(g(theta, rough)),
                                   float(jnp.mean(jaxsim.rmse_arrays(direct.x[..., 0], direct.ref))), rtol=1e-12)


# --- the optimiser loops --------------------------------------------------------------------

SHORT = dict(t_final=1.0)
STEP_REF = jaxsim.step(0.5)


def test_tune_lowers_the_loss_and_keeps_fixed_gains():
    res = tuning.tune(P, G, STEP_REF, steps=6, learning_rate=0.1, mask="kp0,kd0", **SHORT)
    h = res.history
    assert h.loss.shape == (7,) and h.gains.kp.shape == (7, 3) and h.n_simulations[-1] == 7
    np.testing.assert_array_equal(h.gains.kp[int(np.argmin(h.loss))], res.gains.kp)
    assert np.all(np.isfinite(h.grad_norm[:-1])) and np.isnan(h.grad_norm[-1])
    assert res.loss < res.initial_loss - 1e-3, (res.initial_loss, res.loss)
    # Each row's loss is the loss of that row's gains.
    direct = simulate(P, res.gains, STEP_REF, **SHORT)
    np.testing.assert_allclose(res.loss, float(jaxsim.rmse_arrays(direct.x[:, 0], direct.ref)), rtol=1e-12)
    g = np.stack([np.asarray(res.gains.kp), np.asarray(res.gains.ki), np.asarray(res.gains.kd)])
    g0 = np.stack([np.asarray(G.kp), np.asarray(G.ki), np.asarray(G.kd)])
    free = tuning.gain_mask("kp0,kd0")
    np.testing.assert_array_equal(g[~free], g0[~free])
    assert np.all(g[free] != g0[free]) and np.all(g > 0)


@pytest.mark.slow
def test_forward_mode_tuning_follows_the_reverse_mode_path():
    kw = dict(steps=3, optimizer=optax.sgd(2.0), mask="mode0", **SHORT)
    rev = tuning.tune(P, G, STEP_REF, gradient="reverse", **kw)
    fwd = tuning.tune(P, G, STEP_REF, gradient="forward", **kw)
    for name in ("kp", "ki", "kd"):
        np.testing.assert_allclose(getattr(fwd.history.gains, name), getattr(rev.history.gains, name), rtol=1e-9)
    np.testing.assert_allclose(fwd.history.grad_norm[:-1], rev.history.grad_norm[:-1], rtol=1e-8)
    assert np.abs(rev.history.gains.kp[-1] - rev.history.gains.kp[0]).max() > 1e-3  # it moved


@pytest.mark.parametrize("method", ["nelder-mead", "random"])
def test_gradient_free_baseline_spends_exactly_its_budget(method):
    res = tuning.tune_gradient_free(P, G, STEP_REF, max_evals=12, method=method, mask="mode0", **SHORT)
    assert res.history.loss.shape == (12,) and res.history.n_simulations[-1] == 12
    assert res.loss == res.history.loss.min() and res.loss < res.initial_loss
    direct = simulate(P, res.gains, STEP_REF, **SHORT)
    np.testing.assert_allclose(res.loss, float(jaxsim.rmse_arrays(direct.x[:, 0], direct.ref)), rtol=1e-12)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(risk="median"), "risk must be one of"),
        (dict(parameterization="exp"), "parameterization must be one of"),
        (dict(gradient="sideways"), "gradient mode"),
        (dict(voltage_weight=1.0), "voltage_limit"),
        (dict(steps=-1), "steps must be"),
        (dict(dt=0.0), "dt must be"),
        (dict(t_final=1.0005), "whole number of steps"),
    ],
)
def test_bad_tuning_options_raise_before_tracing(kwargs, match):
    kw = dict(steps=1, t_final=0.1)
    kw.update(kwargs)
    with pytest.raises(ValueError, match=match):
        tuning.tune(P, G, STEP_REF, **kw)


def test_overshoot_penalty_needs_a_staircase_and_gains_one_set():
    with pytest.raises(ValueError, match="staircase"):
        tuning.make_loss(P, jaxsim.sine(), overshoot_weight=1.0)
    batched = Gains(kp=jnp.ones((2, 3)), ki=jnp.ones((2, 3)), kd=jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="one gain set"):
        tuning.tune(P, batched, STEP_REF, steps=1, t_final=0.1)
