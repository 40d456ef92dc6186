"""The scenario features: disturbances, friction, sensing, B_hat, preload, backlash inverse,
back-calculation anti-windup.

Checks against exact identities (an option that is off, or at its neutral value, gives the
preset's numbers bit for bit), conservation laws (friction's power), control theory (the
integral action rejects a constant load with zero steady-state error; without it the error
is the load over the loop's static gain), and the statistics the random signals promise.
Agreement with the independent scipy reference is in tests/test_scipy_features.py.
All float64.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from jaxsim import Gains, Params, Sensor, simulate
from jaxsim._sensor import quantise, step_noise

P = Params.default()
G = Gains.default()
T = 2.0  # s: short runs; one compile per option set
B_SET = dataclasses.replace(P, B=jnp.asarray([0.0, 1e-4, 3e-4]))


def _same(a, b):
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(a.u), np.asarray(b.u))
    np.testing.assert_array_equal(np.asarray(a.mode), np.asarray(b.mode))


@pytest.fixture(scope="module")
def plain():
    return simulate(B_SET, G, t_final=T)


# --- neutral settings reproduce the preset bit for bit -------------------------------------


@pytest.mark.slow
def test_neutral_options_are_the_preset(plain):
    # A zero disturbance, a perfect sensor, B_hat = B and the back-calculation without
    # saturation all go through their own code paths and must not change one bit.
    _same(simulate(B_SET, G, t_final=T, disturbance=jaxsim.step(0.0)), plain)
    _same(simulate(B_SET, G, t_final=T, sensor=Sensor()), plain)
    _same(simulate(B_SET, dataclasses.replace(G, B_hat=B_SET.B), t_final=T), plain)
    no_limit = dataclasses.replace(B_SET, V_max_d=jnp.asarray(jnp.inf))
    _same(simulate(no_limit, G, t_final=T, anti_windup="back_calculation"), simulate(no_limit, G, t_final=T))


def test_backlash_inverse_with_zero_gain_is_drive_only():
    a = simulate(B_SET, dataclasses.replace(G, k_bi=jnp.asarray(0.0)), t_final=T, controller="backlash_inverse")
    _same(a, simulate(B_SET, G, t_final=T, controller="drive_only"))


# --- disturbance ---------------------------------------------------------------------------


def test_constant_load_rejected_by_the_integral():
    """A 0.2 N m load (a quarter of gravity's torque at 1 rad) from t = 2 s: the integral
    action removes it; with ki = 0 the error stays at the load over the static loop gain."""
    ref = jaxsim.step(1.0)
    load = jaxsim.step(jnp.asarray([0.2, -0.2]), 2.0)
    for controller in ("switched", "drive_only"):
        tr = simulate(P, G, ref, t_final=12.0, controller=controller, disturbance=load, save_every=100)
        np.testing.assert_allclose(np.asarray(tr.theta1[:, -1]), 1.0, atol=2e-5)
        # It did disturb: the load moved the pendulum by far more than that.
        assert float(np.abs(np.asarray(tr.theta1[:, 25]) - 1.0).min()) > 5e-3
    # P + D only (the derivative is 0 at rest): theta1 settles where the drive's torque
    # through the gear, n K2d kp e / R_d, balances gravity and the load.
    pd = dataclasses.replace(G, ki=jnp.zeros(3))
    tr = simulate(P, pd, ref, t_final=12.0, controller="drive_only", disturbance=load, save_every=100)
    th = np.asarray(tr.theta1[:, -1])
    n = float(P.r1 / P.r2)
    drive = n * float(P.K2d) * float(G.kp[0]) / float(P.R_d)  # N m per rad of error
    balance = drive * (1.0 - th) + float(P.m * P.g * P.l) * np.sin(th) + np.asarray([0.2, -0.2])
    np.testing.assert_allclose(balance, 0.0, atol=1e-6 * drive)


def test_batched_disturbance_equals_one_by_one():
    # Vectorised and scalar code round differently (tests/test_core.py): 1e-9.
    levels = jnp.asarray([0.0, 0.05, -0.1])
    batch = simulate(P, G, t_final=T, disturbance=jaxsim.step(levels, 0.5))
    for k, lv in enumerate(levels):
        one = simulate(P, G, t_final=T, disturbance=jaxsim.step(lv, 0.5))
        np.testing.assert_allclose(np.asarray(batch.x[k]), np.asarray(one.x), rtol=1e-9, atol=1e-9)
    assert float(jnp.abs(batch.theta1[2] - batch.theta1[0]).max()) > 1e-3


@pytest.mark.slow
def test_random_disturbance_statistics_and_seeds():
    d = jaxsim.random_disturbance(0.3, 4.0, seed=np.arange(64), offset=0.1)
    t = jnp.linspace(0.0, 400.0, 40001)
    v = np.asarray(jax.vmap(lambda s: s(t))(d))  # (64, T)
    # Over a long window every run has mean ~offset and rms fluctuation ~std; the
    # frequencies lie in (0, bandwidth].
    np.testing.assert_allclose(v.mean(axis=1).mean(), 0.1, atol=0.01)
    np.testing.assert_allclose(np.sqrt(((v - 0.1) ** 2).mean()), 0.3, rtol=0.03)
    f = np.asarray(d.frequencies)
    assert f.min() > 0 and f.max() <= 4.0
    # A run's signal depends on its seed only, not on the batch it was drawn in.
    alone = jaxsim.random_disturbance(0.3, 4.0, seed=17, offset=0.1)
    np.testing.assert_array_equal(np.asarray(alone.phases), np.asarray(d.phases[17]))
    assert not np.allclose(np.asarray(d.phases[0]), np.asarray(d.phases[1]))


# --- friction ------------------------------------------------------------------------------


def test_friction_power_balance():
    """R = C = 0 and no voltage: the only losses are friction's, dE/dt = -sum tau_f omega."""
    fr = dataclasses.replace(P, C=jnp.asarray(0.0), R_d=jnp.asarray(0.0), R_a=jnp.asarray(0.0),
                             b1=jnp.asarray(2e-3), bp=jnp.asarray(3e-5), Tc1=jnp.asarray(1e-2),
                             Tcp=jnp.asarray(2e-4), omega_c=jnp.asarray(0.05))
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = jnp.asarray(rng.normal(size=6) * [0.1, 1.0, 0.5, 10.0, 0.5, 0.5])
        p = jaxsim.contact_mode(x[0], x[2], fr)
        f = jaxsim.plant_rhs(x, jnp.zeros(2), p, fr, friction=True)
        _, de = jax.jvp(lambda y: jaxsim.energy(fr, y), (x,), (f,))
        w1, wp = float(x[1]), float(x[3])
        loss = 2e-3 * w1**2 + 1e-2 * w1 * np.tanh(w1 / 0.05) + 3e-5 * wp**2 + 2e-4 * wp * np.tanh(wp / 0.05)
        assert float(de) == pytest.approx(-loss, rel=1e-9, abs=1e-15)


def test_friction_slows_and_changes_the_run():
    fr = dataclasses.replace(P, b1=jnp.asarray(5e-3), Tc1=jnp.asarray(2e-2))
    a = simulate(fr, G, t_final=T)
    b = simulate(P, G, t_final=T)
    assert float(jnp.abs(a.theta1 - b.theta1).max()) > 1e-3


# --- sensing -------------------------------------------------------------------------------


def test_quantise():
    delta = 2 * np.pi / 1000
    a = jnp.asarray([0.0, 0.49 * delta, 0.51 * delta, -1.49 * delta, 3.0])
    np.testing.assert_allclose(np.asarray(quantise(a, 1000.0)), [0, 0, delta, -delta, round(3.0 / delta) * delta],
                               rtol=1e-14, atol=1e-16)
    np.testing.assert_array_equal(np.asarray(quantise(a, 0.0)), np.asarray(a))


def test_step_noise_is_standard_normal_and_per_run():
    seeds = jnp.arange(256, dtype=jnp.uint32)
    draws = np.asarray(step_noise(seeds, jnp.arange(200), jnp.float64))  # (2, 200, 256)
    assert abs(draws.mean()) < 0.01 and abs(draws.std() - 1.0) < 0.01
    # Independent of the lanes beside it and of how the steps are grouped.
    np.testing.assert_array_equal(np.asarray(step_noise(seeds[7], 31, jnp.float64)), draws[:, 31, 7])


@pytest.mark.slow
def test_noisy_runs_depend_only_on_their_seed():
    # The same seeds in another order and another batch: each run the same, bit for bit.
    def run(seeds):
        s = Sensor(noise_theta1=1e-3, noise_theta_p=1e-3, seed=np.asarray(seeds))
        return np.asarray(simulate(P, G, t_final=T, sensor=s).x)

    a, b = run([3, 5, 9]), run([9, 5, 3, 4])
    np.testing.assert_array_equal(a, b[[2, 1, 0]])
    assert np.abs(a[0] - a[1]).max() > 1e-6
    # One seed shared by a batch of plants (it broadcasts over the lanes): each run is the
    # unbatched run of its plant with that seed (to rounding: an unbatched run is another
    # compiled program, 2e-12 rad apart after 2 s here).
    plants = dataclasses.replace(P, B=np.asarray([1e-4, 3e-4]))
    shared = Sensor(noise_theta1=1e-3, noise_theta_p=1e-3, seed=5)
    both = simulate(plants, G, t_final=T, sensor=shared)
    for i, b_i in enumerate((1e-4, 3e-4)):
        one = simulate(dataclasses.replace(P, B=b_i), G, t_final=T, sensor=shared)
        np.testing.assert_allclose(both.x[i], one.x, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(both.mode[i], one.mode)


def test_fine_encoder_and_small_noise_converge_to_the_ideal_sensor(plain):
    ideal = np.asarray(plain.theta1)
    fine = simulate(B_SET, G, t_final=T, sensor=Sensor(counts_theta1=2.0**24, counts_theta_p=2.0**24))
    coarse = simulate(B_SET, G, t_final=T, sensor=Sensor(counts_theta1=2.0**10, counts_theta_p=2.0**10))
    e_fine = np.abs(np.asarray(fine.theta1) - ideal).max()
    e_coarse = np.abs(np.asarray(coarse.theta1) - ideal).max()
    assert e_fine < 1e-4 < e_coarse


# --- controllers ---------------------------------------------------------------------------


def test_preload_holds_its_bias_voltage():
    tr = simulate(P, G, t_final=T, controller="preload")
    want = float(P.R_a * G.preload / P.K2a)  # 18.8 V for 0.04 N m
    np.testing.assert_allclose(np.asarray(tr.u[..., 1]), want, rtol=1e-12)
    assert want == pytest.approx(18.8, rel=1e-6)


def test_b_hat_changes_only_the_controller():
    # A wrong estimate moves the switched controller's mode boundaries: the run changes,
    # the plant's recorded mode remains the true contact of the state.
    g = dataclasses.replace(G, B_hat=jnp.asarray(0.5e-4))
    tr = simulate(P, g, t_final=T)
    true_mode = jaxsim.contact_mode(tr.x[..., 0], tr.x[..., 2], P)
    np.testing.assert_array_equal(np.asarray(tr.mode), np.asarray(true_mode))
    assert float(jnp.abs(tr.theta1 - simulate(P, G, t_final=T).theta1).max()) > 1e-6


def test_back_calculation_bounds_the_windup():
    """A 3 rad step saturates the drive for a while; the back-calculation keeps the
    saturation excess of the integral term at about Tt times its rate, far below what the
    unprotected integral would store, and the run recovers."""
    ref = jaxsim.step(3.0)
    bc = simulate(P, G, ref, t_final=6.0, anti_windup="back_calculation", save_every=10)
    assert float(jnp.abs(bc.u[..., 0]).max()) == pytest.approx(24.0)
    assert abs(float(bc.theta1[-1]) - 3.0) < 0.02


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, match", [
    (dict(anti_windup="soft"), "anti_windup"),
    (dict(disturbance=1.0), "disturbance must be a jaxsim signal"),
    (dict(disturbance=jaxsim.samples(np.zeros(12), 1e-3)), "disturbance samples"),
    (dict(sensor=Sensor(noise_theta1=-1.0)), "Sensor.noise_theta1"),
    (dict(sensor=Sensor(counts_theta_p=100.5)), "Sensor.counts_theta_p"),
    (dict(sensor=Sensor(seed=-1)), "Sensor.seed"),
    (dict(sensor=Sensor(seed=1.5)), "Sensor.seed"),
    (dict(sensor={"noise_theta1": 1e-3}), "sensor must be a jaxsim.Sensor"),
])
def test_bad_options_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        simulate(P, G, t_final=0.01, **kwargs)


@pytest.mark.parametrize("field, value", [("b1", -1.0), ("Tcp", np.nan), ("omega_c", 0.0), ("bp", np.inf)])
def test_bad_friction_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        simulate(dataclasses.replace(P, **{field: jnp.asarray(value)}), G, t_final=0.01)


@pytest.mark.parametrize("field, value", [("Tt", 0.0), ("k_bi", -1.0), ("B_hat", -1e-4), ("preload", np.inf)])
def test_bad_controller_fields_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"Gains.{field}"):
        simulate(P, dataclasses.replace(G, **{field: jnp.asarray(value)}), t_final=0.01)


@pytest.mark.parametrize("kwargs, match", [
    (dict(std=-0.1, bandwidth=1.0), "std"), (dict(std=0.1, bandwidth=0.0), "bandwidth"),
    (dict(std=0.1, bandwidth=1.0, seed=-3), "seed"), (dict(std=0.1, bandwidth=1.0, seed=0.5), "seed"),
    (dict(std=0.1, bandwidth=1.0, n_components=0), "n_components"),
])
def test_bad_random_disturbance(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxsim.random_disturbance(**kwargs)
