"""Sweeps: definitions, sampling, per-sample metrics, resume, shards, devices, Dask, CLI.

References: scipy.stats (distributions, Wilson interval), the trajectory-level metric
functions of jaxsim._metrics applied to a direct ``simulate`` run, brute-force CVaR, and
bit-for-bit equality of interrupted / sharded / multi-device runs with one plain run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxsim
from jaxsim import Gains, Params, paper_reference, simulate, stepinfo
from jaxsim import sweep as sw

ROOT = Path(__file__).resolve().parents[1]

# A short scenario (2 s, reversal at 1 s) keeps compiles and runs quick; every test that
# runs it shares the compiled chunk functions (one per controller).
SPEC = sw.Sweep(
    dimensions=(
        sw.grid("B", [0.0, 1e-3]),
        sw.random(["m", "l"], sw.uniform(0.8, 1.2), relative=True),
        sw.random(["K1d", "K2d"], sw.uniform(0.8, 1.2), relative=True, shared=True),
    ),
    n=16, seed=3, controllers=("switched", "drive_only"), t_final=2.0,
    reference={"kind": "paper", "t_reverse": 1.0}, name="test",
)
CHUNK = 16
TOML = textwrap.dedent("""
        name = "test"
        controllers = [{controllers}]
        n = 16
        seed = 3
        [simulation]
        t_final = 2.0
        [reference]
        kind = "paper"
        t_reverse = 1.0
        [[grid]]
        field = "B"
        values = [0.0, 1e-3]
        [[random]]
        fields = ["m", "l"]
        dist = "uniform"
        low = 0.8
        high = 1.2
        relative = true
        [[random]]
        fields = ["K1d", "K2d"]
        dist = "uniform"
        low = 0.8
        high = 1.2
        relative = true
        shared = true
""")
"""The CLI form of SPEC (controllers to fill in)."""


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype.kind == "U" and b.dtype.kind == "U":
        return bool(np.array_equal(a, b))
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    return bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))


def _assert_same(r1: sw.SweepResult, r2: sw.SweepResult) -> None:
    assert r1.names == r2.names
    for k in r1.names:
        assert _equal(r1[k], r2[k]), k


@pytest.fixture(scope="module")
def plain(tmp_path_factory) -> tuple[sw.SweepResult, Path]:
    out = tmp_path_factory.mktemp("plain")
    return sw.run_sweep(SPEC, str(out), chunk_size=CHUNK, progress=False), out


# --------------------------------------------------------------------------------------
# Definitions and sampling (no compute)
# --------------------------------------------------------------------------------------


def test_sample_table_order_relative_shared_and_reproducible():
    t = sw.sample_table(SPEC)
    n_draws, n_points = 16, 2
    assert len(t["sample"]) == SPEC.n_samples == 2 * n_points * n_draws
    # Controller outermost, then grid point, then draw; the same draws at every grid point
    # and under both controllers (common random numbers).
    assert list(t["controller"][:32]) == ["switched"] * 32 and list(t["controller"][32:]) == ["drive_only"] * 32
    np.testing.assert_array_equal(t["B"][:32], np.repeat([0.0, 1e-3], n_draws))
    np.testing.assert_array_equal(t["m"][:16], t["m"][16:32])
    np.testing.assert_array_equal(t["m"][:32], t["m"][32:])
    base = Params.default(dtype=np.float64)
    assert np.all((t["m"] >= 0.8 * 0.09) & (t["m"] <= 1.2 * 0.09))
    assert not np.array_equal(t["m"] / 0.09, t["l"] / 1.0)  # independent draws
    np.testing.assert_array_equal(t["K1d"], t["K2d"])  # shared draw: one motor constant
    assert float(base.K1d) == 0.01 and np.all(np.abs(t["K1d"] / 0.01 - 1) <= 0.2)
    # Same seed, same table; another seed, other draws; adding a dimension leaves the
    # existing fields' draws unchanged (each field's stream is keyed by its name).
    again = sw.sample_table(SPEC)
    for k in t:
        np.testing.assert_array_equal(t[k], again[k])
    other = sw.sample_table(dataclasses.replace(SPEC, seed=4))
    assert not np.array_equal(other["m"], t["m"])
    more = dataclasses.replace(SPEC, dimensions=SPEC.dimensions + (sw.random("R_d", sw.uniform(0.9, 1.1), relative=True),))
    np.testing.assert_array_equal(sw.sample_table(more)["m"], t["m"])


def test_distributions_match_scipy():
    stats = pytest.importorskip("scipy.stats")
    n = 20000

    def draw(dist):
        spec = sw.Sweep(dimensions=(sw.random("kp0", dist),), n=n, seed=11)
        return sw.sample_table(spec)["kp0"]

    cases = [
        (sw.uniform(-1.0, 3.0), stats.uniform(-1.0, 4.0)),
        (sw.normal(2.0, 0.5), stats.norm(2.0, 0.5)),
        (sw.normal(0.0, 1.0, low=-0.5, high=2.0), stats.truncnorm(-0.5, 2.0)),
        (sw.normal(0.0, 1.0, low=1.5), stats.truncnorm(1.5, np.inf)),  # upper tail, by symmetry
        (sw.lognormal(0.1, 0.3), stats.lognorm(s=0.3, scale=math.exp(0.1))),
    ]
    for dist, ref in cases:
        x = draw(dist)
        assert stats.kstest(x, ref.cdf).pvalue > 1e-3, dist
        assert abs(x.mean() - ref.mean()) < 5 * ref.std() / math.sqrt(n), dist
        lo, hi = dist.support()
        assert x.min() >= lo and x.max() <= hi
    # Truncated log-normal: log(x) is a truncated normal.
    x = draw(sw.lognormal(0.0, 0.5, low=0.8, high=1.5))
    ref = stats.truncnorm(math.log(0.8) / 0.5, math.log(1.5) / 0.5, scale=0.5)
    assert stats.kstest(np.log(x), ref.cdf).pvalue > 1e-3
    assert x.min() >= 0.8 and x.max() <= 1.5


BAD = [
    (dict(dimensions=(sw.grid("Bx", [1e-4]),)), "unknown sweep field 'Bx'"),
    (dict(dimensions=(sw.grid("b", [1e-4]),)), "did you mean 'B'"),
    (dict(dimensions=(sw.grid("B", []),)), "empty list of values"),
    (dict(dimensions=(sw.grid("B", [1e-4, -1e-4]),)), "B must be >= 0"),
    (dict(dimensions=(sw.random("B", sw.uniform(-1e-4, 1e-4)),), n=4), "B must be >= 0"),
    (dict(dimensions=(sw.random("m", sw.normal(0.09, 0.01)),), n=4), "m must be > 0"),
    (dict(dimensions=(sw.random("m", sw.uniform(-0.2, 1.2), relative=True),), n=4), "m must be > 0"),
    (dict(dimensions=(sw.random("L_d", sw.uniform(2.0, 1.0)),), n=4), "low <= high"),
    (dict(dimensions=(sw.random("kp0", sw.normal(1.0, -1.0)),), n=4), "std >= 0"),
    (dict(dimensions=(sw.random("kp0", sw.normal(0.0, 1.0, low=1.0, high=0.5)),), n=4), "low < high"),
    (dict(dimensions=(sw.random("kp0", sw.lognormal(0.0, -0.1)),), n=4), "sigma >= 0"),
    (dict(dimensions=(sw.random("kp0", sw.uniform(0, 1)),)), "need the number of draws n"),
    (dict(dimensions=(sw.grid("B", [1e-4]),), n=4), "no random or explicit"),
    (dict(dimensions=(sw.values("B", [1e-4, 2e-4]),), n=3), "2 values but n = 3"),
    (dict(dimensions=(sw.grid("J_B", [0.5, 2.0], relative=True),)), "base value 0"),
    (dict(dimensions=(sw.grid("kp", [1.0]), sw.grid("kp1", [2.0]))), "already swept"),
    (dict(dimensions=(sw.grid("N", [100.0, 0.0]),)), "N must be > 0"),
    (dict(controllers=("switched", "pid")), "controllers must be"),
    (dict(t_final=1.0005), "whole number of steps"),
    (dict(base={"Bb": 1.0}), "unknown Params field"),
    (dict(reference={"kind": "ramp"}), "reference kind"),
]


@pytest.mark.parametrize("changes,message", BAD, ids=[m for _, m in BAD])
def test_bad_definitions_fail_before_compute(changes, message, monkeypatch, tmp_path):
    from jaxsim import _sweep_run

    def no_compute(*args, **kwargs):
        raise AssertionError("compute started for an invalid sweep")

    monkeypatch.setattr(_sweep_run, "_compiled", no_compute)
    spec = sw.Sweep(**{"t_final": 0.1, **changes})
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        sw.run_sweep(spec, str(tmp_path / "out"), progress=False)
    assert not (tmp_path / "out").exists()  # nothing written either


def test_bad_toml_definitions():
    with pytest.raises(ValueError, match="unknown key"):
        sw.from_toml_dict({"grids": []})
    with pytest.raises(ValueError, match="exactly one of values, linspace"):
        sw.from_toml_dict({"grid": [{"field": "B"}]})
    with pytest.raises(ValueError, match="dist must be one of"):
        sw.from_toml_dict({"n": 2, "random": [{"field": "B", "dist": "beta"}]})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['mean'\]"):
        sw.from_toml_dict({"n": 2, "random": [{"field": "B", "dist": "uniform", "low": 0, "high": 1, "mean": 0}]})
    spec = sw.from_toml_dict({"n": 4, "grid": [{"fields": ["K1d", "K2d"], "linspace": [0.5, 1.5, 3], "relative": True}],
                              "random": [{"field": "B", "dist": "lognormal", "mu": -9.2, "sigma": 0.1}]})
    assert spec.n_samples == 12
    assert sw.Sweep.from_dict(json.loads(json.dumps(spec.to_dict()))).fingerprint() == spec.fingerprint()


# --------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------


def test_metrics_match_trajectory_functions(plain):
    res, _ = plain
    assert len(res) == SPEC.n_samples
    table = sw.sample_table(SPEC)
    for i in (16 + 9,):  # B = 1 mm, switched (one direct run keeps the test quick)
        ctrl = str(res["controller"][i])
        over = {k: float(table[k][i]) for k in ("B", "m", "l", "K1d", "K2d")}
        p = Params.default(**over)
        tr = simulate(p, Gains.default(), paper_reference(t_reverse=1.0), t_final=2.0, controller=ctrl)
        t, y, ref = np.asarray(tr.t), np.asarray(tr.x[:, 0]), np.asarray(tr.ref)
        u, x, mode = np.asarray(tr.u), np.asarray(tr.x), np.asarray(tr.mode)
        # One run against a batch: the same arithmetic up to vector-lane rounding.
        close = lambda a, b, tol=1e-9: np.testing.assert_allclose(a, b, rtol=tol, atol=1e-12)
        close(res["rmse"][i], np.sqrt(np.mean((y - ref) ** 2)))
        close(res["max_abs_error"][i], np.max(np.abs(y - ref)))
        close(res["peak_V_d"][i], np.max(np.abs(u[:, 0])))
        close(res["peak_i_a"][i], np.max(np.abs(x[:, 5])))
        close(res["energy_d"][i], np.trapezoid(np.abs(u[:, 0] * x[:, 4]), t))
        close(res["energy_a"][i], np.trapezoid(np.abs(u[:, 1] * x[:, 5]), t))
        close(res["effort_d"][i], np.trapezoid(u[:, 0] ** 2, t))
        close(res["effort_a"][i], np.trapezoid(u[:, 1] ** 2, t))
        assert res["mode_switches"][i] == np.sum(mode[1:] != mode[:-1])
        gap = mode == 1
        assert res["gap_entries"][i] == int(np.sum(gap[1:] & ~gap[:-1]))
        close(res["time_in_gap"][i], 1e-3 * np.sum(gap[:-1]))
        # Segment step metrics: MATLAB stepinfo on each constant piece, times from its start.
        for k, (lo, hi) in enumerate([(0.0, 1.0), (1.0, 3.0)]):
            sel = (t >= lo - 1e-12) & (t < hi - 1e-12)
            si = jax.jit(stepinfo)(t[sel] - lo, y[sel], yinit=y[sel][0], yfinal=ref[sel][-1])
            for name in jaxsim.STEP_FIELDS:
                a, b = res[f"seg{k}_{name}"][i], float(getattr(si, name))
                assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-9 * max(1.0, abs(b)), (k, name, a, b)
        assert np.isfinite(res["seg0_rise_time"][i]) and np.isfinite(res["seg1_overshoot"][i])
    # The anti-drive acts only in the gap of the switched runs: never without backlash.
    sw_b = res.where(controller="switched") & (res["B"] > 0)
    assert np.all(res["peak_V_a"][sw_b] > 0) and np.all(res["energy_a"][sw_b] > 0)
    assert np.all(res["peak_V_a"][~sw_b] == 0)
    # Drive-only leaves the anti-drive open-circuit; switched, it is shorted at V_a = 0
    # outside the gap, so its back-EMF drives a (small) current.
    assert np.all(res["peak_i_a"][res.where(controller="drive_only")] == 0)
    assert np.all(res["peak_i_a"][res.where(controller="switched")] > 0)
    assert np.all(res["gap_entries"][res["B"] == 0] == 0)  # no backlash, no gap


@pytest.mark.slow
def test_diverged_samples_flagged_counted_never_dropped():
    # Positive feedback on the drive without a voltage limit grows without bound.
    kp0 = [25.8667, -2000.0, 25.8667, -20000.0, 25.8667]
    spec = sw.Sweep(dimensions=(sw.values("kp0", kp0),), n=5, t_final=2.0,
                    base={"V_max_d": math.inf, "V_max_a": math.inf}, reference={"kind": "paper", "t_reverse": 1.0})
    res = sw.run_sweep(spec, chunk_size=CHUNK, progress=False, trajectories_every=100)
    assert len(res) == 5 and list(res["sample"]) == list(range(5))
    # Decimated trajectories on request: every 100th step, NaN once a run has diverged.
    tr = res.trajectories
    assert tr["x"].shape == (5, 21, 6) and tr["u"].shape == (5, 21, 2) and tr["mode"].shape == (5, 21)
    np.testing.assert_allclose(tr["t"], np.arange(21) * 0.1)
    np.testing.assert_allclose(np.abs(tr["x"][[0, 2, 4], -1, 0] - 0.0), res["final_abs_error"][[0, 2, 4]], rtol=1e-12)
    assert np.isnan(tr["x"][[1, 3], -1]).all() and np.isfinite(tr["x"][[0, 2, 4]]).all()
    np.testing.assert_array_equal(res["diverged"], [False, True, False, True, False])
    assert res.n_diverged() == 2
    assert np.isnan(res["rmse"][[1, 3]]).all() and np.isfinite(res["rmse"][[0, 2, 4]]).all()
    assert (res["mode_switches"][[1, 3]] == -1).all()
    assert res["failed"][[1, 3]].all() and not res["lost"][[1, 3]].any()  # causes are exclusive
    s = sw.risk_summary(res)
    assert s["n"] == 5 and s["n_diverged"] == 2 and s["n_failed"] >= 2


def test_cvar_and_wilson_against_references():
    x = np.random.default_rng(0).lognormal(size=1000)
    assert jaxsim.cvar(x, 0.95) == pytest.approx(np.mean(np.sort(x)[-50:]), rel=1e-12)
    assert jaxsim.cvar(x[:999], 0.95) >= np.quantile(x[:999], 0.95)
    stats = pytest.importorskip("scipy.stats")
    ci = stats.binomtest(7, 200).proportion_ci(method="wilson")
    assert sw.wilson_interval(7, 200) == pytest.approx((ci.low, ci.high), rel=1e-9)


# --------------------------------------------------------------------------------------
# Nothing lost: resume, shards, devices, Dask
# --------------------------------------------------------------------------------------


def test_resume_after_interruption_is_bit_identical(plain, tmp_path):
    res, out_plain = plain
    out = tmp_path / "resumed"
    seen = []
    assert sw.run_sweep(SPEC, str(out), chunk_size=CHUNK, max_chunks=1, progress=False,
                        on_chunk=lambda j, a: seen.append(j)) is None
    assert seen == [0] and sw.sweep_status(str(out))["missing"] == [1, 2, 3]
    # A crash mid-write leaves only a temporary file (never a half chunk); a damaged chunk
    # file is recomputed.
    (out / "chunks" / "chunk_000001.npz.tmp-999").write_bytes(b"partial")
    (out / "chunks" / "chunk_000002.npz").write_bytes(b"damaged")
    with pytest.raises(ValueError, match="chunk_size 16"):
        sw.run_sweep(SPEC, str(out), chunk_size=32, progress=False)
    resumed = sw.run_sweep(SPEC, str(out), progress=False, on_chunk=lambda j, a: seen.append(j))
    assert seen == [0, 1, 2, 3]
    _assert_same(res, resumed)
    assert (out / "results.csv").read_bytes() == (out_plain / "results.csv").read_bytes()
    # A different sweep is refused in the same directory.
    with pytest.raises(ValueError, match="different sweep"):
        sw.run_sweep(dataclasses.replace(SPEC, seed=9), str(out), progress=False)


def test_shards_merge_equals_one_run(plain, tmp_path):
    res, _ = plain
    dirs = [tmp_path / f"shard{i}" for i in range(3)]
    for i, d in enumerate(dirs):
        assert sw.run_sweep(SPEC, str(d), chunk_size=CHUNK, shard=f"{i}/3", progress=False) is None
    with pytest.raises(ValueError, match="chunks missing"):
        sw.merge_shards(SPEC, str(tmp_path / "partial"), dirs[:2])
    merged = sw.merge_shards(SPEC, str(tmp_path / "merged"), dirs)
    _assert_same(res, merged)


def test_results_open_with_numpy_and_csv(plain):
    res, out = plain
    with np.load(out / "results.npz") as z:
        assert set(z.files) == set(res.names)
        np.testing.assert_array_equal(z["rmse"], res["rmse"])
    rows = np.genfromtxt(out / "results.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert len(rows) == len(res)
    np.testing.assert_array_equal(rows["rmse"], res["rmse"])  # 17 digits: exact round trip
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["n_samples"] == len(res) and meta["chunk_size"] == CHUNK


@pytest.mark.slow
def test_two_host_devices_equal_one_device(plain, tmp_path):
    """`jaxsim sweep --cpu-devices 2` in a fresh process: each chunk of 32 is split over two
    host devices (16 each), where the one-device run had chunks of 16; same bits."""
    res, _ = plain
    toml = tmp_path / "one.toml"
    toml.write_text(TOML.format(controllers='"switched"'))  # one controller: one compile
    out = tmp_path / "two"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, "-m", "jaxsim.cli", "sweep", str(toml), "--out", str(out), "--cpu-devices",
                           "2", "--chunk-size", "32", "--no-progress"], check=True, env=env, timeout=300,
                          capture_output=True, text=True)
    assert "computed on 2 device(s)" in proc.stdout
    got = sw.load_results(str(out))
    for k in res.names:
        assert _equal(got[k], res[k][:32]), k


@pytest.mark.slow
def test_dask_shards_equal_one_run(plain, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    res, _ = plain
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    from distributed import Client, LocalCluster

    one = dataclasses.replace(SPEC, controllers=("switched",))
    out = tmp_path / "dask"
    # Two shards (two Dask tasks) on one worker process: one compile, the same merge.
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        got = sw.run_dask(one, str(out), n_shards=2, client=client, chunk_size=CHUNK, progress=False)
    assert len(got) == 32 and sw.sweep_status(str(out))["complete"]
    for k in res.names:
        if k != "sample":
            assert _equal(got[k], res[k][:32]), k


def test_both_controllers_share_one_compiled_chunk(plain):
    """The drive-only runs go through the switched controller's program (one compile per
    sweep); their rows are the drive-only controller's numbers: against a direct
    ``evaluate(controller="drive_only")`` of the same rows, equal to rounding (XLA may
    contract a multiply-add differently in another program)."""
    from jaxsim import _sweep_run

    res, _ = plain
    table = sw.sample_table(SPEC)
    static = {_sweep_run._static(SPEC, c, None, table) for c in SPEC.controllers}
    assert static == {_sweep_run._static(SPEC, "switched", None, table)}
    rows = np.flatnonzero(res["controller"] == "drive_only")[16:32]  # B = 1 mm
    p = Params.default(**{k: jax.numpy.asarray(table[k][rows]) for k in ("B", "m", "l", "K1d", "K2d")})
    direct = jaxsim.evaluate(p, Gains.default(), paper_reference(t_reverse=1.0), t_final=2.0, controller="drive_only")
    for k in direct:
        a, b = np.asarray(direct[k]), res[k][rows]
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-15, err_msg=k)
        else:
            np.testing.assert_array_equal(b, a, err_msg=k)
    assert np.all(res["peak_V_a"][rows] == 0) and np.all(res["energy_a"][rows] == 0)


@pytest.mark.slow
def test_drive_only_inside_the_switched_program_is_the_drive_only_controller():
    """simulate's internal _drive_only flag: the drive-only trajectory to rounding (the
    continuous and the sampled controller, clamp and back-calculation), the switched one
    when False; only with the switched controller and the hard switch."""
    p = Params.default(B=jax.numpy.asarray([3e-4, 1e-3, 2e-3]))
    ref = paper_reference(t_reverse=0.5)
    for opts in (dict(), dict(anti_windup="back_calculation"), dict(controller_period=4e-3)):
        run = jax.jit(lambda p, flag: simulate(p, Gains.default(), ref, t_final=1.0, controller="switched",
                                               _drive_only=flag, **opts))
        for flag, ctrl in ((True, "drive_only"), (False, "switched")):
            want = simulate(p, Gains.default(), ref, t_final=1.0, controller=ctrl, **opts)
            got = run(p, flag)
            for f in ("x", "u", "mode", "controller_state"):
                a, b = np.asarray(getattr(want, f)), np.asarray(getattr(got, f))
                # Another program: XLA may contract a multiply-add differently (measured:
                # at most 9e-12 relative over 1 s).
                np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12, err_msg=(opts, f))
    for bad in (dict(controller="drive_only"), dict(mode_temperature=1e-3)):
        with pytest.raises(ValueError, match="_drive_only"):
            simulate(p, Gains.default(), ref, t_final=0.1, _drive_only=True, **bad)


# --------------------------------------------------------------------------------------
# Command line and usability
# --------------------------------------------------------------------------------------


def test_cli_runs_a_toml_sweep(plain, tmp_path, capsys):
    from jaxsim.cli import main

    res, _ = plain
    toml = tmp_path / "s.toml"
    toml.write_text(TOML.format(controllers='"switched", "drive_only"'))
    assert sw.load_toml(str(toml)).fingerprint() == SPEC.fingerprint()
    out = tmp_path / "cli"
    assert main(["sweep", str(toml), "--out", str(out), "--dry-run"]) == 0
    assert "64 samples" in capsys.readouterr().out and not out.exists()
    assert main(["sweep", str(toml), "--out", str(out), "--chunk-size", "16", "--max-chunks", "2", "--no-progress"]) == 0
    assert "2/4 chunks" in capsys.readouterr().out
    assert main(["sweep", str(toml), "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "64 samples" in text and "CVaR95" in text
    _assert_same(res, sw.load_results(str(out)))


def test_progress_line_reports_rate_and_eta():
    import io

    buf = io.StringIO()
    from jaxsim._progress import Progress

    bar = Progress(100, done=20, stream=buf, min_interval=0.0)
    bar.t0 -= 2.0  # 2 s elapsed
    bar.update(40)
    line = buf.getvalue()
    assert "60/100 (60%)" in line and "samples/s" in line and "ETA" in line
    assert "20.0 samples/s" in line or "19." in line  # 40 computed in ~2 s; the 20 resumed are not counted


def test_chunk_size_follows_memory_budget():
    spec = sw.Sweep(dimensions=(sw.random("B", sw.uniform(0, 1e-3)),), n=4096)
    # Streamed metrics: a sample costs a few KiB whatever the horizon, so a chunk reaches
    # the 4096-run cap in a few tens of MiB; stored trajectories cost per kept step.
    small = sw.auto_chunk_size(spec, 1 << 20)
    big = sw.auto_chunk_size(spec, 4 << 20)
    assert small % 16 == 0 and big % 16 == 0 and small < big
    assert small * sw.bytes_per_sample(spec) <= 1 << 20
    assert sw.bytes_per_sample(spec) < 8 << 10
    assert sw.auto_chunk_size(spec, 256 << 20) == 4096
    with_traj = sw.auto_chunk_size(spec, 256 << 20, trajectories_every=1)
    assert with_traj < 128 and with_traj * sw.bytes_per_sample(spec, 1) <= 256 << 20
    assert sw.auto_chunk_size(spec, 1 << 30, n_devices=2) % 32 == 0
    assert sw.auto_chunk_size(spec, 1) == 16  # at least one lane block
