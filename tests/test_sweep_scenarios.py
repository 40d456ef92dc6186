"""Sweeps over the scenario: every controller, disturbances, sensors, B_hat, anti-windup.

A sweep row must be the run it names: its metrics equal a direct ``jaxsim.evaluate`` of
the same parameters, gains, disturbance and sensor (the row's seeds), and every
controller of a sweep sees the same disturbance and noise (common random numbers).
float64, short horizons.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from jaxsim import sweep as sw
from jaxsim._sweep_spec import make_disturbance, row_seeds

DOC = {
    "name": "scenarios", "controllers": ["preload", "drive_only"], "n": 2, "seed": 4,
    "simulation": {"t_final": 0.6, "anti_windup": "back_calculation"},
    "reference": {"kind": "step", "level": 1.0},
    "disturbance": {"kind": "random", "std": 0.1, "bandwidth": 3.0, "n_components": 8},
    "sensor": {"noise_theta1": 1e-3, "counts_theta_p": 4096},
    "grid": [{"field": "disturbance_scale", "values": [0.0, 2.0]}, {"field": "B_hat", "values": [5e-5, 2e-4]}],
    "random": [{"field": "m", "dist": "uniform", "low": 0.9, "high": 1.1, "relative": True}],
}


@pytest.fixture(scope="module")
def result():
    return sw.run_sweep(sw.from_toml_dict(DOC), progress=False)


@pytest.mark.slow
def test_rows_are_the_runs_they_name(result):
    spec = sw.from_toml_dict(DOC)
    for c in ("preload",):  # the scheme that uses every input (one compile: the test's cost)
        i = np.flatnonzero(result["controller"] == c)
        p = dataclasses.replace(jaxsim.Params.default(), m=jnp.asarray(result["m"][i]))
        g = dataclasses.replace(jaxsim.Gains.default(), B_hat=jnp.asarray(result["B_hat"][i]))
        point, draw = result["point"][i], result["draw"][i]
        d = make_disturbance(spec, point, draw, result["disturbance_scale"][i])
        s = jaxsim.Sensor(noise_theta1=1e-3, counts_theta_p=4096.0, seed=row_seeds(spec, "sensor", point, draw))
        want = jaxsim.evaluate(p, g, jaxsim.step(1.0), t_final=0.6, controller=c, disturbance=d, sensor=s,
                               anti_windup="back_calculation", metrics=["rmse", "peak_V_a", "energy_d"])
        for k, v in want.items():
            np.testing.assert_allclose(result[k][i], np.asarray(v), rtol=1e-9, atol=1e-12, err_msg=f"{c} {k}")


@pytest.mark.slow
def test_common_random_numbers(result):
    spec = sw.from_toml_dict(DOC)
    # The same (point, draw) has the same seeds under every controller, and different
    # (point, draw) different ones.
    seeds = row_seeds(spec, "disturbance", result["point"], result["draw"])
    per_controller = {c: seeds[result["controller"] == c] for c in spec.controllers}
    for c in spec.controllers:
        np.testing.assert_array_equal(per_controller[c], per_controller["preload"])
    assert len(set(per_controller["preload"].tolist())) == spec.n_points * spec.n_draws
    assert not np.array_equal(seeds, row_seeds(spec, "sensor", result["point"], result["draw"]))
    # The anti-drive voltage says which scheme drove each row.
    va = result["peak_V_a"]
    assert np.all(va[result["controller"] == "drive_only"] == 0)
    np.testing.assert_allclose(va[result["controller"] == "preload"], 18.8, rtol=1e-9)


@pytest.mark.slow
def test_disturbance_changes_the_metrics(result):
    sel = result["controller"] == "drive_only"
    zero = result["rmse"][sel & (result["disturbance_scale"] == 0.0)]
    big = result["rmse"][sel & (result["disturbance_scale"] == 2.0)]
    assert np.all(np.abs(big - zero) > 1e-5)


def test_fingerprint_covers_the_scenario():
    spec = sw.from_toml_dict(DOC)
    other = dict(DOC, disturbance=dict(DOC["disturbance"], std=0.2))
    assert spec.fingerprint() != sw.from_toml_dict(other).fingerprint()
    assert spec.fingerprint() != sw.from_toml_dict(dict(DOC, sensor={"noise_theta1": 2e-3})).fingerprint()
    sim = dict(DOC["simulation"], anti_windup="clamp")
    assert spec.fingerprint() != sw.from_toml_dict(dict(DOC, simulation=sim)).fingerprint()
    # The definition round-trips through its JSON form.
    assert sw.Sweep.from_dict(spec.to_dict()).fingerprint() == spec.fingerprint()


@pytest.mark.parametrize("change, match", [
    (dict(disturbance=None), "disturbance_scale scales the \\[disturbance\\] signal"),
    (dict(disturbance={"kind": "gust"}), "\\[disturbance\\] kind must be one of"),
    (dict(disturbance={"kind": "random", "std": 0.1}), "needs bandwidth"),
    (dict(disturbance={"kind": "random", "std": 0.1, "bandwidth": 1.0, "seed": 3}), "unknown key 'seed'"),
    (dict(disturbance={"kind": "random", "std": -0.1, "bandwidth": 1.0}), "std"),
    (dict(disturbance={"kind": "step", "level": "big"}), "level must be a number"),
    (dict(sensor={"noise": 1e-3}), "unknown sensor field 'noise'"),
    (dict(sensor={"counts_theta1": 100.5}), "counts_theta1 must be a whole number"),
    (dict(sensor={"noise_theta_p": -1e-3}), "noise_theta_p must be >= 0"),
    (dict(controllers=["switched", "feedforward"]), "controllers must be a non-empty list"),
    (dict(simulation={"t_final": 0.6, "anti_windup": "soft"}), "anti_windup must be one of"),
    (dict(grid=[{"field": "Tt", "values": [0.5, 0.0]}]), "Tt must be > 0"),
    (dict(grid=[{"field": "counts_theta1", "values": [1024, 2048.5]}]), "whole number"),
    # Swept fields no run reads would give rows that differ in name only.
    (dict(controllers=["switched"], simulation={"t_final": 0.6}, grid=[{"field": "Tt", "values": [0.5, 1.0]}]),
     'Tt is swept, but no run of this sweep reads it \\(it needs anti_windup = "back_calculation"'),
    (dict(controllers=["switched"], grid=[{"field": "preload", "values": [0.0, 0.5]}]),
     'preload is swept, but no run of this sweep reads it \\(it needs the "preload" controller'),
    (dict(grid=[{"field": "k_bi", "values": [0.0, 1.0]}]), 'k_bi is swept, but no run of this sweep reads it'),
    (dict(simulation={"t_final": 0.6, "controller_period": float("inf")}), "controller_period must be finite"),
])
def test_bad_scenarios_are_refused(change, match):
    doc = {k: v for k, v in {**DOC, **change}.items() if v is not None}
    with pytest.raises(ValueError, match=match):
        sw.sample_table(sw.from_toml_dict(doc))


@pytest.mark.slow
def test_friction_rows_and_the_programs_static_switches():
    """The chunk program traces every value, so the sweep decides friction and B_hat on its
    table: a friction grid runs with friction (rows equal direct runs with it), a sweep
    without either leaves both out of the program (no friction torque, one mode estimate)."""
    from jaxsim._sweep_run import _features

    doc = {"name": "friction", "controllers": ["switched"], "seed": 0,
           "simulation": {"t_final": 0.4}, "reference": {"kind": "step", "level": 1.0},
           "grid": [{"field": "Tc1", "values": [0.0, 0.05]}]}
    spec = sw.from_toml_dict(doc)
    table = sw.sample_table(spec)
    assert _features(spec, table) == (True, False)
    res = sw.run_sweep(spec, progress=False)
    p = dataclasses.replace(jaxsim.Params.default(), Tc1=jnp.asarray(res["Tc1"]))
    want = jaxsim.evaluate(p, jaxsim.Gains.default(), jaxsim.step(1.0), t_final=0.4, metrics=["rmse", "energy_d"])
    for k, v in want.items():
        np.testing.assert_allclose(res[k], np.asarray(v), rtol=1e-9, atol=1e-12, err_msg=k)
    assert res["rmse"][0] != res["rmse"][1]  # friction changed the run
    plain = sw.from_toml_dict(dict(doc, grid=[{"field": "B", "values": [1e-4, 2e-4]}]))
    assert _features(plain, sw.sample_table(plain)) == (False, False)
