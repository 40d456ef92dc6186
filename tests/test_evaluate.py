"""Streaming metrics: ``evaluate`` gives ``summarize(simulate(...))``'s numbers without the trajectory.

Independent references: ``summarize`` on the stored trajectory (masked reductions over
whole arrays, a different algorithm from the streamed accumulators), python-control's
``step_info`` on a segment normalised to a 0 -> 1 step, and XLA's compiled memory size
(which must not grow with the horizon).
"""

import dataclasses

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim

P = jaxsim.Params.default()
G = jaxsim.Gains.default()
TIME_KEYS = {"time_in_gap"} | {f"seg{k}_{f}" for k in range(64) for f in ("rise_time", "transient_time",
                                                                         "settling_time", "peak_time")}


def assert_same_metrics(streamed, stored):
    """Every key, every run: counts and flags equal, floats to 1e-9 relative (times 1e-9 s)."""
    assert list(streamed) == list(stored)
    for k in stored:
        a, b = np.asarray(stored[k]), np.asarray(streamed[k])
        assert a.shape == b.shape and a.dtype == b.dtype, (k, a.shape, b.shape, a.dtype, b.dtype)
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(b, a, err_msg=k)
            continue
        assert np.array_equal(np.isnan(a), np.isnan(b)), (k, a, b)
        tol = 1e-9 + (0.0 if k in TIME_KEYS else 1e-9 * np.abs(a))
        ok = np.isnan(a) | (np.abs(a - b) <= tol)
        assert ok.all(), (k, a[~ok], b[~ok])


def _random_params(n, seed):
    """n parameter sets, every physical parameter within +-20 % of the preset (log-uniform)."""
    rng = np.random.default_rng(seed)
    over = {}
    for f in ("m", "l", "J_p", "K", "C", "B", "R_d", "L_d", "K1d", "R_a", "K2a"):
        over[f] = jnp.asarray(float(getattr(P, f)) * np.exp(rng.uniform(np.log(0.8), np.log(1.2), n)))
    over["B"] = jnp.asarray(rng.uniform(0.0, 2e-3, n))  # include the no-backlash limit's neighbourhood
    return dataclasses.replace(P, **over)


REFERENCES = {
    "paper": (jaxsim.paper_reference(t_reverse=1.5), 3.0),
    # A jump at an odd sample: blocks straddle it (MetricsObserver's masked path).
    "paper_odd_jump": (jaxsim.paper_reference(t_reverse=1.203), 2.5),
    "step": (jaxsim.step(0.5, t_step=0.2), 2.0),
    "steps": (jaxsim.steps([0.0, 0.7, 1.4, 2.2], [0.4, -0.3, 0.6, 0.0]), 3.0),
    "square_wave": (jaxsim.square_wave(0.3, period=1.0), 3.0),
    "sine": (jaxsim.sine(0.4, frequency=0.5), 3.0),
    "samples": (jaxsim.samples(np.where(np.arange(2000) < 900, 0.8, -0.2), dt=1e-3), 2.0),
}


# The default tier runs two reference kinds (a sampled staircase, a smooth sine); --full runs all.
@pytest.mark.parametrize("name", [n if n in ("samples", "sine") else pytest.param(n, marks=pytest.mark.slow)
                                  for n in REFERENCES])
def test_every_reference_kind_random_parameters(name):
    ref, tf = REFERENCES[name]
    params = _random_params(6, seed=len(name))
    starts = jaxsim.reference_segments(ref, tf)
    stored = jaxsim.summarize(jaxsim.simulate(params, G, ref, t_final=tf), starts)
    assert_same_metrics(jaxsim.evaluate(params, G, ref, t_final=tf), stored)


SLOW = pytest.mark.slow  # the full tier (--full)


@pytest.mark.parametrize("options", [
    pytest.param(dict(controller="drive_only"), marks=SLOW),
    pytest.param(dict(controller_period=5e-3), marks=SLOW),
    pytest.param(dict(controller_period=4e-3, controller="drive_only", save_every=8), marks=SLOW),
    pytest.param(dict(save_every=7, t_final=2.8), marks=SLOW),
    pytest.param(dict(method="heun", contact_law="no_pull"), marks=SLOW),
    pytest.param(dict(mode_temperature=1e-3), marks=SLOW),
    # 2801 samples in blocks of 4: 701 blocks, a prime, so the checkpointed loop runs 27
    # segments of 26 blocks and leaves the one past the end out of the metrics.
    pytest.param(dict(checkpoint=True), marks=SLOW),
    # 2004 samples: whole blocks, the only case whose last block is not padded.
    pytest.param(dict(t_final=2.003), marks=SLOW),
], ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()))
def test_controllers_and_options(options):
    ref = jaxsim.paper_reference(t_reverse=1.2)
    kw = dict(t_final=2.8, **options) if "t_final" not in options else options
    params = _random_params(5, seed=11)
    stored = jaxsim.summarize(jaxsim.simulate(params, G, ref, **kw), jaxsim.reference_segments(ref, kw["t_final"]))
    assert_same_metrics(jaxsim.evaluate(params, G, ref, **kw), stored)


@pytest.mark.slow
def test_unbatched_and_multi_axis_batches():
    ref = jaxsim.paper_reference(t_reverse=1.0)
    one = jaxsim.evaluate(P, G, ref, t_final=2.0)
    assert all(np.ndim(v) == 0 for v in one.values())
    assert_same_metrics(one, jaxsim.summarize(jaxsim.simulate(P, G, ref, t_final=2.0), (0.0, 1.0)))
    # (2, 3) batch: backlash on one axis, gains scaled on the other.
    params = dataclasses.replace(P, B=jnp.asarray([[1e-4], [2e-3]]))
    s = jnp.asarray([0.8, 1.0, 1.25])[:, None]
    gains = jaxsim.Gains(kp=G.kp * s, ki=G.ki * s, kd=G.kd * s, N=G.N)
    grid = jaxsim.evaluate(params, gains, ref, t_final=2.0)
    assert grid["rmse"].shape == (2, 3)
    assert_same_metrics(grid, jaxsim.summarize(jaxsim.simulate(params, gains, ref, t_final=2.0), (0.0, 1.0)))


@pytest.mark.slow
def test_diverged_failed_and_subsets():
    # Positive feedback on the drive without a voltage limit diverges; the others fail to
    # settle or are lost: every failure cause and the NaN / -1 masking.
    ref = jaxsim.paper_reference(t_reverse=1.0)
    kp0 = jnp.asarray([25.87, -2000.0, 2.0, 25.87])
    gains = jaxsim.Gains(kp=jnp.stack([kp0, jnp.full(4, G.kp[1]), jnp.full(4, G.kp[2])], -1), ki=G.ki, kd=G.kd, N=G.N)
    params = dataclasses.replace(P, V_max_d=jnp.asarray([24.0, jnp.inf, 24.0, 24.0]))
    stored = jaxsim.summarize(jaxsim.simulate(params, gains, ref, t_final=2.0), (0.0, 1.0))
    streamed = jaxsim.evaluate(params, gains, ref, t_final=2.0)
    assert_same_metrics(streamed, stored)
    assert bool(streamed["diverged"][1]) and int(streamed["mode_switches"][1]) == -1
    assert streamed["failed"].sum() >= 2
    sub = jaxsim.evaluate(params, gains, ref, t_final=2.0, metrics=["rmse", "seg1_settling_time", "failed"])
    assert list(sub) == ["rmse", "seg1_settling_time", "failed"]
    np.testing.assert_array_equal(sub["rmse"], streamed["rmse"])
    with pytest.raises(ValueError, match="unknown metric"):
        jaxsim.evaluate(params, gains, ref, t_final=2.0, metrics=["rmse", "seg2_overshoot"])
    with pytest.raises(ValueError, match="settling_threshold"):
        jaxsim.evaluate(P, G, ref, t_final=2.0, settling_threshold=0.0)


def test_segment_metrics_agree_with_python_control():
    """The paper run's two segments, normalised to 0 -> 1 steps (python-control has no
    yinit): overshoot and peak time exactly, rise and settling within one sample (MATLAB
    interpolates, python-control reports sample times)."""
    ref = jaxsim.paper_reference()
    traj = jaxsim.simulate(P, G, ref)
    m = jaxsim.evaluate(P, G, ref)
    t, y = np.asarray(traj.t), np.asarray(traj.x[:, 0])
    k = int(np.searchsorted(t, 10.0 - 1e-9))
    for s, (lo, hi, yfinal) in enumerate(((0, k, 1.0), (k, t.size, 0.0))):
        ynorm = (y[lo:hi] - y[lo]) / (yfinal - y[lo])
        pc = control.step_info(ynorm, T=t[lo:hi] - t[lo], yfinal=1.0)
        assert float(m[f"seg{s}_overshoot"]) == pytest.approx(pc["Overshoot"], rel=1e-9)
        assert float(m[f"seg{s}_peak_time"]) == pytest.approx(pc["PeakTime"], abs=1e-12)
        assert abs(float(m[f"seg{s}_settling_time"]) - pc["SettlingTime"]) <= 1e-3 + 1e-12
        assert abs(float(m[f"seg{s}_rise_time"]) - pc["RiseTime"]) <= 2e-3 + 1e-12


@pytest.mark.slow
def test_memory_does_not_grow_with_the_horizon():
    """No (batch, T) array: XLA's temporaries grow with the batch and not with batch x T."""

    def temp(n, tf):
        f = jax.jit(lambda p: jaxsim.evaluate(p, G, t_final=tf))
        return f.lower(_random_params(n, seed=2)).compile().memory_analysis().temp_size_in_bytes

    short, long, wide = temp(64, 2.0), temp(64, 20.0), temp(256, 20.0)
    # 18 000 more samples: at most a few time vectors (8 bytes per sample), no batch factor.
    assert long - short < 4 * 8 * 18000, (short, long)
    # 192 more runs: at most ~1000 words each, against 20001 x 11 words of trajectory.
    assert wide - long < 192 * 1000 * 8, (long, wide)


@pytest.mark.slow
def test_evaluate_under_jit_and_grad():
    """Traced parameters (a sweep chunk, a tuning loss): segments come from the default
    reference; the RMSE gradient equals the stored trajectory's."""
    ref = jaxsim.paper_reference(t_reverse=1.0)

    def streamed(kp):
        g = dataclasses.replace(G, kp=kp)
        return jaxsim.evaluate(P, g, ref, t_final=2.0, segment_starts=(0.0, 1.0), metrics=["rmse"])["rmse"]

    def stored(kp):
        return jaxsim.rmse(jaxsim.simulate(P, dataclasses.replace(G, kp=kp), ref, t_final=2.0))

    np.testing.assert_allclose(jax.jit(streamed)(G.kp), stored(G.kp), rtol=1e-12)
    np.testing.assert_allclose(jax.grad(streamed)(G.kp), jax.grad(stored)(G.kp), rtol=1e-9)
    # The default reference needs no segment_starts, even under jit.
    out = jax.jit(lambda p: jaxsim.evaluate(p, G, t_final=20.0, metrics=["seg1_settling_time"]))(P)
    assert np.isfinite(out["seg1_settling_time"])
    # Traced, the last formulas run in the caller's program; concrete, on the host: the
    # same keys (in order on the host; a dict through jit comes back sorted), the same
    # dtypes, the same numbers to an ulp (XLA may divide by a constant as a product with
    # its reciprocal, and round a sample's time differently), subsets included.
    params = _random_params(4, seed=3)
    for metrics in (None, ["failed", "seg0_peak", "rmse"], ["energy_a"], []):
        kw = dict(t_final=2.0, metrics=metrics)
        host = jaxsim.evaluate(params, G, ref, **kw)
        traced = jax.jit(lambda p: jaxsim.evaluate(p, G, ref, **kw))(params)
        expected = jaxsim.metric_names(2) if metrics is None else metrics
        assert list(host) == expected and sorted(traced) == sorted(expected)
        for k in host:
            a, b = np.asarray(host[k]), np.asarray(traced[k])
            assert a.dtype == b.dtype and a.shape == b.shape == (4,), k
            # Times (sample index x spacing - segment start) to a few ulp of the run's
            # time: a rise time is a difference of two such times.
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-14 if k in TIME_KEYS else 0, err_msg=k)


@pytest.mark.slow
def test_float32_runs_stay_float32():
    """A float32 run: every float metric is float32 on the host and traced (numpy would
    promote an int32 sample index times a float32 spacing to float64), within float32
    rounding of each other and of ``summarize`` on the float32 trajectory."""
    f32 = jnp.float32
    params = jaxsim.Params.default(dtype=f32, B=jnp.asarray([2e-4, 1e-3, 3e-3], f32))
    gains = jaxsim.Gains.default(dtype=f32)
    ref = jaxsim.paper_reference(t_reverse=1.0, dtype=f32)
    kw = dict(t_final=2.0, dt=1e-3)
    host = jaxsim.evaluate(params, gains, ref, **kw)
    traced = jax.jit(lambda p: jaxsim.evaluate(p, gains, ref, **kw))(params)
    stored = jaxsim.summarize(jaxsim.simulate(params, gains, ref, **kw), (0.0, 1.0))
    assert list(host) == list(stored)
    for k in host:
        a, b, c = np.asarray(host[k]), np.asarray(traced[k]), np.asarray(stored[k])
        assert a.dtype == b.dtype == c.dtype, (k, a.dtype, b.dtype, c.dtype)
        if a.dtype.kind != "f":
            np.testing.assert_array_equal(a, c, err_msg=k)
            continue
        assert a.dtype == np.float32, k
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(a, c, rtol=1e-4, atol=1e-5, err_msg=k)
