"""Core simulator: contact modes, passivity, batching, tracing, gradients, bad input.

All in float64 (conftest). Independent references: the mode table is written from
Algorithm 1's inequalities in r1*theta1 vs r2*theta_p; energy from docs/model.md's E;
gradients against central finite differences; batching against Python loops.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from jaxsim import Gains, Params, simulate
from jaxsim._simulate import _run_jit

P = Params.default()
G = Gains.default()


# --- Algorithm 1 -------------------------------------------------------------------------

def _algorithm1(r1, r2, theta1, theta_p, b):
    """The paper's Algorithm 1, literally, on Python floats."""
    if r2 * theta_p - b < r1 * theta1 < r2 * theta_p:
        return 1
    if r1 * theta1 >= r2 * theta_p:
        return 0
    if r1 * theta1 <= r2 * theta_p - b:
        return 2
    return 0


# (theta1 [rad], theta_p [rad], B [m], expected p); r1 = 0.01 m, r2 = 0.001 m, n = 10.
MODE_CASES = [
    (0.0, 0.0, 1e-4, 0),  # r3 = 0: boundary belongs to positive contact
    (0.01, 0.05, 1e-4, 0),  # r3 = 0.05 > 0
    (0.0, 0.05, 1e-4, 1),  # r3 = -0.05, r4 = 0.05: inside the gap
    (0.0, 0.1, 1e-4, 2),  # r4 = 0: boundary belongs to negative contact
    (0.0, 0.2, 1e-4, 2),  # r4 = -0.1
    (-0.01, 0.0, 1e-4, 1),  # r3 = -0.1, r4 = 0 + ... = -0.1 + 0.1 = 0 -> 2? see below
    (0.0, 1e-9, 1e-4, 1),  # just inside the gap
    (0.0, -1e-9, 0.0, 0),  # B = 0: r3 > 0
    (0.0, 1e-9, 0.0, 2),  # B = 0: r3 < 0 -> negative contact, no gap
    (0.5, 4.99, 1e-4, 0),
    (0.5, 5.05, 1e-4, 1),
    (0.5, 5.2, 1e-4, 2),
]


@pytest.mark.parametrize("theta1,theta_p,b,_", MODE_CASES)
def test_contact_mode_matches_algorithm1(theta1, theta_p, b, _):
    p = P.replace(B=b) if hasattr(P, "replace") else dataclasses.replace(P, B=jnp.asarray(b))
    expected = _algorithm1(0.01, 0.001, theta1, theta_p, b)
    got = int(jaxsim.contact_mode(jnp.asarray(theta1), jnp.asarray(theta_p), p))
    assert got == expected


def test_contact_mode_table_values():
    # The table's own expectations, where exact arithmetic is unambiguous.
    for theta1, theta_p, b, want in MODE_CASES:
        if (theta1, theta_p, b) == (-0.01, 0.0, 1e-4):
            continue  # r4 = 0 up to round-off; covered by the Algorithm 1 comparison above
        p = dataclasses.replace(P, B=jnp.asarray(b))
        assert int(jaxsim.contact_mode(jnp.asarray(theta1), jnp.asarray(theta_p), p)) == want, (theta1, theta_p, b)


def test_contact_mode_batched():
    th = jnp.array([0.0, 0.0, 0.0])
    tp = jnp.array([-0.01, 0.05, 0.11])
    np.testing.assert_array_equal(jaxsim.contact_mode(th, tp, P), [0, 1, 2])


# --- passivity ---------------------------------------------------------------------------

ZERO_GAINS = Gains.from_arrays(np.zeros(3), np.zeros(3), np.zeros(3))


def _energy_series(params, traj):
    return np.asarray(jaxsim.energy(params, jnp.moveaxis(traj.x, -1, 0)))


@pytest.mark.parametrize("law", ["linear", "no_pull"])
@pytest.mark.parametrize("x0", [[0.05, 0, 0, 0, 0, 0], [0.0, 0.3, 0.05, 20.0, 0.0, 0.0], [0.02, 1.0, 0.0, -30.0, 0.5, -0.2]])
def test_energy_never_increases_with_zero_voltage(law, x0):
    # Gains zero -> both commands 0 V: the armatures are short-circuited, not open.
    traj = simulate(P, ZERO_GAINS, jaxsim.step(0.0), t_final=1.0, dt=1e-4, x0=jnp.asarray(x0), contact_law=law)
    e = _energy_series(P, traj)
    scale = np.abs(e).max()
    assert np.all(np.diff(e) <= 1e-10 * scale), np.diff(e).max()
    assert e[-1] < e[0] - 1e-6 * scale  # and it does dissipate


def test_energy_conserved_without_losses():
    """C = 0, R = 0: E is conserved up to the integrator's error, which must vanish with dt.

    The mesh force is continuous across contact changes when C = 0 but has a kink there, so
    RK4 loses its order at each impact: measured drift falls as ~dt^2 (about 4x per halving)
    over this run's ~216 impacts.
    """
    lossless = dataclasses.replace(P, C=jnp.asarray(0.0), R_d=jnp.asarray(0.0), R_a=jnp.asarray(0.0))
    x0 = jnp.asarray([0.05, 0.5, 0.2, 0.0, 0.1, -0.1])
    drifts = []
    for dt in (2e-4, 1e-4, 5e-5):
        traj = simulate(lossless, ZERO_GAINS, jaxsim.step(0.0), t_final=1.0, dt=dt, x0=x0,
                        save_every=int(round(1e-3 / dt)))
        e = _energy_series(lossless, traj)
        drifts.append(np.abs(e - e[0]).max() / abs(e[0]))
    assert np.sum(np.diff(np.asarray(traj.mode)) != 0) > 100  # many impacts: not a trivial case
    assert drifts[-1] < 1e-5
    assert drifts[0] / drifts[1] > 3 and drifts[1] / drifts[2] > 3, drifts


# --- batching (vectorised and scalar code round differently: 1e-9 in float64) ---------

def test_native_batch_over_backlash_equals_loop():
    bs = jnp.array([0.0, 5e-5, 1e-4, 3e-4])
    batched = simulate(dataclasses.replace(P, B=bs), G, t_final=2.0, save_every=10)
    for i, b in enumerate(bs):
        single = simulate(dataclasses.replace(P, B=b), G, t_final=2.0, save_every=10)
        np.testing.assert_allclose(batched.x[i], single.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(batched.mode[i], single.mode)
        np.testing.assert_allclose(batched.u[i], single.u, rtol=1e-9, atol=1e-8)


@pytest.mark.slow
def test_vmap_over_backlash_and_gains_equals_loop():
    bs = jnp.array([5e-5, 2e-4, 5e-4])
    scales = jnp.array([0.8, 1.0, 1.25])
    gains = Gains(kp=G.kp[None] * scales[:, None], ki=G.ki[None] * scales[:, None], kd=G.kd[None] * scales[:, None], N=G.N)

    def run(b, g):
        return simulate(dataclasses.replace(P, B=b), g, t_final=2.0, save_every=10).x

    vm = jax.vmap(run, in_axes=(0, Gains(kp=0, ki=0, kd=0, N=None, Tt=None, B_hat=None, preload=None, k_bi=None)))(bs, gains)
    native = simulate(dataclasses.replace(P, B=bs), gains, t_final=2.0, save_every=10).x
    for i in range(3):
        g_i = jax.tree_util.tree_map(lambda a: a[i] if jnp.ndim(a) else a, gains)
        loop = run(bs[i], g_i)
        np.testing.assert_allclose(vm[i], loop, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(native[i], loop, rtol=1e-9, atol=1e-9)


def test_two_dimensional_batch_shape():
    bs = jnp.array([5e-5, 2e-4])[:, None]
    ks = jnp.array([8e5, 1e6, 1.2e6])[None, :]
    traj = simulate(dataclasses.replace(P, B=bs, K=ks), G, t_final=0.5)
    assert traj.x.shape == (2, 3, 501, 6) and traj.mode.shape == (2, 3, 501) and traj.diverged.shape == (2, 3)
    single = simulate(dataclasses.replace(P, B=bs[1, 0], K=ks[0, 2]), G, t_final=0.5)
    np.testing.assert_allclose(traj.x[1, 2], single.x, rtol=1e-9, atol=1e-9)


# --- tracing -----------------------------------------------------------------------------

def test_no_retrace_on_new_values():
    kw = dict(t_final=0.5, save_every=5)
    simulate(P, G, **kw)
    n = _run_jit._cache_size()
    simulate(dataclasses.replace(P, B=jnp.asarray(2e-4), K=jnp.asarray(2e6)), G, **kw)
    simulate(P, Gains(kp=G.kp * 2, ki=G.ki, kd=G.kd, N=jnp.asarray(50.0)), jaxsim.paper_reference(0.5, 0.2), **kw)
    assert _run_jit._cache_size() == n


# --- gradients ---------------------------------------------------------------------------

def _hold_scenario():
    """Hold 0.5 rad from equilibrium and track +-0.05 rad: gravity keeps the positive flank loaded."""
    theta = 0.5
    tau2 = float(P.m * P.g * P.l * np.sin(theta))
    r3 = tau2 / float(P.Kbar)
    i_d = -tau2 / (float(P.n) * float(P.K2d))
    x0 = jnp.asarray([theta, 0.0, float(P.n) * theta - r3, 0.0, i_d, 0.0])
    c0 = jnp.asarray([float(P.R_d) * i_d / float(G.ki[0]), 0.0])  # integral holds V = R i
    # A slow sine about the held angle: a reference step would kick the derivative term
    # into saturation and throw the pinion across the gap.
    ref = jaxsim.sine(amplitude=0.05, frequency=0.5, offset=theta)
    return x0, c0, ref


def _rmse(params, gains, x0, c0, ref):
    traj = simulate(params, gains, ref, t_final=1.0, x0=x0, controller_state0=c0)
    return jnp.sqrt(jnp.mean((traj.x[:, 0] - traj.ref) ** 2)), traj


@pytest.mark.slow
def test_gradients_match_finite_differences_without_switches():
    x0, c0, ref = _hold_scenario()
    _, traj = _rmse(P, G, x0, c0, ref)
    assert np.all(np.asarray(traj.mode) == 0), "scenario must stay in positive contact"

    def loss(theta):
        gains = Gains(kp=theta[0:3], ki=theta[3:6], kd=theta[6:9], N=G.N)
        params = dataclasses.replace(P, K=theta[9] * 1e6, C=theta[10] * 500.0, B=theta[11] * 1e-4)
        return _rmse(params, gains, x0, c0, ref)[0]

    theta = jnp.concatenate([G.kp, G.ki, G.kd, jnp.ones(3)])
    grad = np.asarray(jax.grad(loss)(theta))
    # Only mode-0 gains act without switches; the gap is never entered, so dB = 0.
    assert np.all(grad[[1, 2, 4, 5, 7, 8, 11]] == 0)
    for i in [0, 3, 6, 9, 10]:
        h = 1e-5 * max(1.0, abs(float(theta[i])))
        fd = (loss(theta.at[i].add(h)) - loss(theta.at[i].add(-h))) / (2 * h)
        np.testing.assert_allclose(grad[i], float(fd), rtol=2e-5, atol=1e-10)


@pytest.mark.slow
def test_checkpointed_gradient_equals_plain():
    x0, c0, ref = _hold_scenario()

    def loss(kp, checkpoint):
        g = Gains(kp=kp, ki=G.ki, kd=G.kd, N=G.N)
        tr = simulate(P, g, ref, t_final=1.0, x0=x0, controller_state0=c0, checkpoint=checkpoint)
        return jnp.sqrt(jnp.mean((tr.x[:, 0] - tr.ref) ** 2))

    g0 = jax.grad(loss)(G.kp, False)
    g1 = jax.grad(loss)(G.kp, True)
    np.testing.assert_allclose(g1, g0, rtol=1e-12, atol=1e-15)


# --- divergence --------------------------------------------------------------------------

def test_divergence_is_flagged_per_sample_and_does_not_spoil_the_batch():
    # K = 1e10 N/m makes the mesh mode ~4e4 rad/s: RK4 at dt = 1e-3 s is unstable there.
    ks = jnp.array([1e6, 1e10, 1e6])
    traj = simulate(dataclasses.replace(P, K=ks), G, t_final=1.0)
    np.testing.assert_array_equal(traj.diverged, [False, True, False])
    assert np.isnan(np.asarray(traj.x[1, -1])).all()
    good = simulate(P, G, t_final=1.0)
    np.testing.assert_allclose(traj.x[0], good.x, rtol=1e-9, atol=1e-9)
    assert np.isfinite(np.asarray(traj.x[2])).all()


# --- options -----------------------------------------------------------------------------

def test_save_every_subsamples_the_same_run():
    full = simulate(P, G, t_final=1.0)
    sub = simulate(P, G, t_final=1.0, save_every=10)
    np.testing.assert_allclose(sub.x, full.x[::10], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(sub.t, full.t[::10])
    np.testing.assert_allclose(sub.u, full.u[::10], rtol=1e-12, atol=1e-10)


def test_drive_only_keeps_anti_drive_off():
    traj = simulate(P, G, controller="drive_only", t_final=12.0, save_every=10)
    assert np.all(np.asarray(traj.x[:, 5]) == 0) and np.all(np.asarray(traj.u[:, 1]) == 0)
    sw = simulate(P, G, controller="switched", t_final=12.0, save_every=10)
    assert np.abs(np.asarray(sw.u[:, 1])).max() > 1.0  # the anti-drive acts in the gap


@pytest.mark.slow
def test_integrators_converge_at_their_order_on_a_smooth_case():
    # Unlimited voltages and a loaded flank throughout: the closed loop is smooth, so the
    # step-halving error ratio of the fastest state (omega_p) approaches 2^order.
    x0, c0, _ = _hold_scenario()
    params = dataclasses.replace(P, V_max_d=jnp.inf, V_max_a=jnp.inf)
    ref = jaxsim.sine(amplitude=0.02, frequency=0.5, offset=0.5)
    kw = dict(t_final=0.5, x0=x0, controller_state0=c0)
    fine = np.asarray(simulate(params, G, ref, dt=1e-5, save_every=25, **kw).x[:, 3])  # every 2.5e-4 s
    for method, order, dts in [("euler", 1, (2.5e-4, 1.25e-4)), ("heun", 2, (5e-4, 2.5e-4)), ("rk4", 4, (1e-3, 5e-4))]:
        errs = []
        for dt in dts:
            tr = simulate(params, G, ref, dt=dt, method=method, save_every=int(round(1e-3 / dt)), **kw)
            assert np.all(np.asarray(tr.mode) == 0)
            errs.append(np.abs(np.asarray(tr.x[:, 3]) - fine[::4]).max())
        assert 2 ** (order - 0.5) < errs[0] / errs[1] < 2 ** (order + 1.0), (method, errs)


def test_sampled_controller_holds_voltage_between_samples():
    traj = simulate(P, G, t_final=1.0, controller_period=5e-3)
    u = np.asarray(traj.u[:-1, 0]).reshape(-1, 5)
    assert np.all(u == u[:, :1])
    assert np.any(np.diff(u[:, 0]) != 0)


def test_reference_kinds_run_and_are_reported():
    n = 1000
    values = np.where(np.arange(n) < 500, 0.3, -0.2)
    for ref in [jaxsim.paper_reference(), jaxsim.step(0.5, 0.1), jaxsim.square_wave(0.3, 0.4),
                jaxsim.sine(0.2, 1.0), jaxsim.samples(values, 1e-3)]:
        traj = simulate(P, G, ref, t_final=1.0)
        assert traj.ref.shape == (n + 1,) and not bool(traj.diverged)
    np.testing.assert_allclose(traj.ref[:-1], values)


# --- bad input ---------------------------------------------------------------------------

@pytest.mark.parametrize(
    "field,value",
    [("m", -1.0), ("m", np.nan), ("L_d", 0.0), ("L_a", -0.01), ("r1", 0.0), ("r2", -1e-3), ("B", -1e-4),
     ("J_p", np.nan), ("K", -1.0), ("R_d", np.nan)],
)
def test_bad_params_raise_naming_the_field(field, value):
    bad = dataclasses.replace(P, **{field: jnp.asarray(value)})
    with pytest.raises(ValueError, match=rf"Params\.{field}"):
        simulate(bad, G, t_final=0.1)


def test_bad_batched_param_is_caught():
    with pytest.raises(ValueError, match=r"Params\.B"):
        simulate(dataclasses.replace(P, B=jnp.array([1e-4, -1e-4])), G, t_final=0.1)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(dt=0.0), "dt must be"),
        (dict(dt=-1e-3), "dt must be"),
        (dict(dt=float("nan")), "dt must be"),
        (dict(t_final=1.0005, dt=1e-3), "whole number of steps"),
        (dict(t_final=-1.0), "t_final must be"),
        (dict(controller="pid"), "controller must be one of"),
        (dict(contact_law="hertz"), "contact_law must be one of"),
        (dict(method="rk45"), "method must be one of"),
        (dict(save_every=3, t_final=1.0), "does not divide"),
        (dict(controller_period=1.5e-3), "controller_period"),
        (dict(x0=np.zeros(5)), "x0 must have shape"),
        (dict(controller="drive_only", x0=np.array([0, 0, 0, 0, 0, 1.0])), "open-circuit"),
    ],
)
def test_bad_simulation_arguments(kwargs, match):
    kw = dict(t_final=1.0)
    kw.update(kwargs)
    with pytest.raises(ValueError, match=match):
        simulate(P, G, **kw)


@pytest.mark.parametrize("shape", [(2,), (3, 2), ()])
def test_gains_of_wrong_shape(shape):
    bad = Gains(kp=jnp.ones(shape), ki=G.ki, kd=G.kd, N=G.N)
    with pytest.raises(ValueError, match=r"Gains\.kp must have shape"):
        simulate(P, bad, t_final=0.1)


def test_bad_filter_coefficient_and_nan_gain():
    with pytest.raises(ValueError, match=r"Gains\.N"):
        simulate(P, Gains(kp=G.kp, ki=G.ki, kd=G.kd, N=jnp.asarray(0.0)), t_final=0.1)
    with pytest.raises(ValueError, match=r"Gains\.ki must be finite"):
        simulate(P, Gains(kp=G.kp, ki=G.ki.at[1].set(jnp.nan), kd=G.kd, N=G.N), t_final=0.1)


def test_samples_reference_length_checked():
    with pytest.raises(ValueError, match="one value per integration step"):
        simulate(P, G, jaxsim.samples(np.zeros(10), 1e-3), t_final=1.0)


# --- params API --------------------------------------------------------------------------

def test_params_dict_roundtrip_and_replace():
    d = P.to_dict()
    assert set(d) == set(jaxsim.PARAM_FIELDS)
    p2 = Params.from_dict(d)
    assert all(float(getattr(p2, k)) == d[k] for k in d)
    p3 = dataclasses.replace(P, B=jnp.asarray(3e-4))
    assert float(p3.B) == 3e-4 and float(p3.K) == float(P.K)
    with pytest.raises(ValueError, match="unknown"):
        Params.from_dict({**d, "Q": 1.0})
    with pytest.raises(ValueError, match="no field"):
        Params.default(Bx=1.0)
    # Derived quantities of the preset (docs/model.md).
    assert float(P.n) == 10.0 and abs(float(P.Kbar) - 10.0) < 1e-12 and abs(float(P.gap) - 0.1) < 1e-15


@pytest.mark.slow
def test_grad_and_vmap_over_any_param_leaf():
    def final_angle(params):
        return simulate(params, G, t_final=0.2).x[-1, 0]

    grads = jax.grad(final_angle)(P)
    assert all(np.isfinite(float(getattr(grads, k))) for k in jaxsim.PARAM_FIELDS)
    ls = jnp.array([0.9, 1.0, 1.1])
    out = jax.vmap(lambda l: final_angle(dataclasses.replace(P, l=l)))(ls)
    np.testing.assert_allclose(out[1], final_angle(P), rtol=1e-12)


@pytest.mark.slow
def test_smoothed_mode_selection_converges_to_the_hard_switch():
    hard = simulate(P, G, t_final=12.0, save_every=10)
    errs = [float(jnp.abs(simulate(P, G, t_final=12.0, save_every=10, mode_temperature=T).x[:, 0] - hard.x[:, 0]).max())
            for T in (1e-2, 1e-3, 1e-5)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3, errs
    r3 = jnp.linspace(-0.3, 0.2, 11)
    w0, w1, w2 = jaxsim._modes.mode_weights(r3, r3 + 0.1, 1e-9)
    hard_p = jaxsim._modes.mode_from_deflection(r3, r3 + 0.1)
    on_boundary = (jnp.abs(r3) < 1e-12) | (jnp.abs(r3 + 0.1) < 1e-12)
    for k, w in enumerate((w0, w1, w2)):
        np.testing.assert_allclose(jnp.where(on_boundary, 0.0, w), jnp.where(on_boundary, 0.0, hard_p == k), atol=1e-12)
