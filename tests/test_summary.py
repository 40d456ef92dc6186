"""Trajectory-level metrics against numpy computations on the same samples."""

import numpy as np

import jaxsim
from jaxsim import Gains, Params, simulate


def test_summary_matches_numpy_and_batches():
    traj = simulate(Params.default(), Gains.default(), t_final=16.0, save_every=5)
    s = jaxsim.summarize(traj)
    t, th, ref = (np.asarray(a) for a in (traj.t, traj.x[:, 0], traj.ref))
    assert np.isclose(float(s["rmse"]), np.sqrt(np.mean((th - ref) ** 2)), rtol=1e-12)
    p_d = np.abs(np.asarray(traj.u[:, 0]) * np.asarray(traj.x[:, 4]))
    p_a = np.abs(np.asarray(traj.u[:, 1]) * np.asarray(traj.x[:, 5]))
    e_d = np.sum(0.5 * (p_d[1:] + p_d[:-1]) * np.diff(t))
    e_a = np.sum(0.5 * (p_a[1:] + p_a[:-1]) * np.diff(t))
    assert np.isclose(float(s["energy_d"]), e_d, rtol=1e-12)
    assert np.isclose(float(s["energy_a"]), e_a, rtol=1e-12)
    assert set(s) == set(jaxsim.metric_names(2))
    mode = np.asarray(traj.mode)
    assert int(s["mode_switches"]) == np.count_nonzero(np.diff(mode))
    assert int(s["gap_entries"]) == np.count_nonzero((mode[1:] == 1) & (mode[:-1] != 1))
    # Segment 1 (after the reversal at 10 s) equals stepinfo on that slice, times from 10 s.
    k = np.searchsorted(t, 10.0 - 1e-9)
    assert np.isfinite(float(s["seg1_settling_time"]))
    info = jaxsim.stepinfo(t[k:] - 10.0, th[k:], yinit=th[k], yfinal=ref[-1])
    assert np.isclose(float(s["seg1_settling_time"]), float(info.settling_time), rtol=1e-9)
    assert np.isclose(float(s["seg1_overshoot"]), float(info.overshoot), rtol=1e-9)
    # A batch gives the per-sample values.
    import dataclasses
    import jax.numpy as jnp

    batch = simulate(dataclasses.replace(Params.default(), B=jnp.array([1e-4, 5e-4])), Gains.default(),
                     t_final=16.0, save_every=5)
    sb = jaxsim.summarize(batch)
    assert sb["rmse"].shape == (2,) and sb["seg1_settling_time"].shape == (2,)
    np.testing.assert_allclose(sb["rmse"][0], s["rmse"], rtol=1e-9)
