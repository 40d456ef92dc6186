"""Benchmarks: the baselines compute the same closed loop, and every script runs at smoke size.

The timings themselves are not tested (they depend on the machine). What is tested: the
alternatives the benchmarks compare against integrate the same model as jaxsim (the
numba loop and diffrax's RK4 to round-off, the plain solve_ivp loop to its tolerance
against the event-located scipy reference), the mode-selection variants give the same
trajectories, the peak-flops arithmetic, and that each script completes with tiny sizes
and writes its results. pytest puts ``benchmarks/`` on the module path (pyproject.toml).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json

import _common as C
import numpy as np
import pytest

from jaxsim import simulate


def test_numba_loop_matches_simulate_to_round_off():
    from _numba_loop import simulate_numba

    params, gains = C.default_scenario(1, "float64")
    t_final = 0.5  # long enough for contact switches and the saturated start
    n = round(t_final / C.DT)
    zs, diverged = simulate_numba(C.param_vector(params), C.gain_vector(gains), C.paper_reference_steps(n, C.DT),
                                  C.DT, save_every=5)
    traj = simulate(params, gains, t_final=t_final, save_every=5)
    z_jax = np.concatenate([np.asarray(traj.x), np.asarray(traj.controller_state)], axis=-1)
    assert not diverged
    assert np.any(np.asarray(traj.mode) != 0), "the horizon must include mode switches"
    scale = np.max(np.abs(z_jax), axis=0)
    assert np.max(np.abs(zs[:, 0] - z_jax[:, 0])) < 1e-13
    assert np.all(np.max(np.abs(zs - z_jax), axis=0) <= 1e-11 * scale)


def test_plain_solve_ivp_loop_matches_event_located_reference():
    import _scipy_loop

    params, gains = C.default_scenario(1, "float64")
    t_eval = np.arange(31) * 0.01
    theta1, _ = _scipy_loop.solve(C.param_vector(params), C.gain_vector(gains), t_eval, method="LSODA", rtol=1e-9,
                                  t_final=0.3)
    ref = C.tight_reference(params, gains, 0.3)
    # Same equations, switches handled differently (step control vs located events).
    assert np.max(np.abs(theta1 - ref)) < 1e-6
    assert np.max(np.abs(ref)) > 1e-2  # the run moved


def test_peak_flops_factors():
    assert C.simd_lanes(64, {"avx512f", "avx2"})[0] == 8
    assert C.simd_lanes(32, {"avx2"})[0] == 8
    assert C.simd_lanes(64, {"sse2"})[0] == 2
    p = C.peak_flops("float64", simd_bits=256)
    assert p["lanes"] == 4
    assert p["gflops"] == pytest.approx(p["cores"] * 4 * p["fma_units"] * p["flop_per_fma"] * p["clock_ghz"])


def test_hand_flop_count():
    import bench_roofline

    # 48 flops per field evaluation (4 of them divisions), 4 evaluations and 96 flops of
    # stage combinations per RK4 step.
    assert bench_roofline.FIELD_FLOPS == 48
    assert bench_roofline.STEP_FLOPS == 4 * 48 + 8 * 12


SCRIPTS = ["bench_compile", "bench_throughput", "bench_numba", "bench_diffrax", "bench_work_precision",
           "bench_gradient", "bench_roofline", "bench_parallel", "bench_mode_select"]


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("bench")


# The default tier runs the two scripts whose baselines the tests above check (numba,
# scipy); --full runs every script.
@pytest.mark.parametrize("name", [n if n in ("bench_numba", "bench_work_precision")
                                  else pytest.param(n, marks=pytest.mark.slow) for n in SCRIPTS])
def test_script_smoke(name, out_dir):
    module = importlib.import_module(name)
    with contextlib.redirect_stdout(io.StringIO()):
        payload = module.main(["--smoke", "--out", str(out_dir)])
    data = json.loads((out_dir / f"{name}.json").read_text())
    assert data["smoke"] is True and data["machine"]["cores"] >= 1
    assert (out_dir / f"{name}.md").exists()
    if name == "bench_numba":
        assert payload["agreement"]["max_abs_theta1_rad"] < 1e-13
    if name == "bench_diffrax":  # RK4 tableau over 0.3 s (contact switches, saturated start)
        assert payload["agreement_rad"] < 1e-13
        assert all(r["steps"] == 300 for r in payload["fixed"])
    if name == "bench_work_precision":
        assert (out_dir / "work_precision.png").stat().st_size > 1000
    if name == "bench_parallel":  # every device / lane-block layout gives the default path's bits
        compared = [r for r in payload["rows"] if "same_bits_as_default" in r]
        assert len(compared) >= 4 and all(r["same_bits_as_default"] for r in compared)
    if name == "bench_mode_select":  # every variant ran (each asserts bit-identical results)
        assert {r["variant"] for r in payload["rows"]} == {"where", "select_n", "select"}
    times = [r.get("run_s") for r in payload.get("rows", []) if r.get("run_s") is not None]
    assert all(t > 0 for t in times)


def test_summary_from_smoke_results(out_dir):
    import run_all

    if not (out_dir / "bench_numba.json").exists():  # run alone or before test_script_smoke
        with contextlib.redirect_stdout(io.StringIO()):
            importlib.import_module("bench_numba").main(["--smoke", "--out", str(out_dir)])
    text = run_all.summarize(out_dir)
    assert "| steps/s vs the numba scalar loop | >= 5x |" in text
    assert (out_dir / "summary.md").exists()
