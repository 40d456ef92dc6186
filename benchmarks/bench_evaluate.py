"""Streaming metrics: ``jaxsim.evaluate`` against the final-state ``simulate`` and the stored trajectory.

Workload: the default scenario (``_common.default_scenario``: preset, gain sweep over the
batch, paper reference, 20 s at dt = 1 ms, 20 000 RK4 steps), float64, the default
device setup (one host device per core). Measured in one process, each call compiled
ahead of time, then all of them timed in alternation, round after round (the minimum
over the rounds; alternating keeps a slow spell of the shared machine off the ratios):

* ``simulate(..., save_every=n)``: the final state only, the floor every metric path is
  compared with;
* ``evaluate`` with every metric of ``jaxsim.METRICS`` (stepinfo per segment, RMSE,
  switches, energies, failure flags), and with the RMSE alone;
* ``simulate(..., save_every=1)``: the whole stored trajectory, and the same followed by
  ``summarize`` (the path every metric took before ``evaluate``);
* the scipy loop a user would write instead (``solve_ivp`` LSODA at rtol 1e-5, the
  fastest setting at least as accurate as dt = 1 ms, see bench_work_precision.py): one
  run's wall time, as simulations per second against ``evaluate``'s.

Then, each in a child process (its own peak RSS, compile included): ``evaluate`` of
4096 runs with every metric, and a ``jaxsim sweep``-equivalent process (``run_sweep`` of
the Monte Carlo definition, 1024 samples, one controller) against a bare process that
only simulates the same 1024 parameter sets to the final state: first cold (no
compilation cache), then warm (``jaxsim.enable_compilation_cache`` in a fresh folder, the
processes after the first that fills it: what the command line does on a rerun). The
sweep and bare processes alternate, ``process_repeats`` of each, and each figure is the
fastest of its repeats.

    python benchmarks/bench_evaluate.py            # full sizes (~5 min on 2 cores)
    python benchmarks/bench_evaluate.py --smoke
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

FULL = dict(batch=1024, t_final=20.0, repeats=5, rss_batch=4096, sweep_n=1024, scipy_runs=2, process_repeats=3)
SMOKE = dict(batch=16, t_final=0.05, repeats=1, rss_batch=32, sweep_n=16, scipy_runs=1, process_repeats=1)


def child(what: str, cfg: dict) -> dict:
    """One end-to-end process: wall time from process start (imports and compiles included) and peak RSS."""
    import tempfile

    t0 = time.perf_counter()
    import _common as C  # noqa: I001  (float64)

    import dataclasses

    import jax
    import numpy as np

    import jaxsim
    from jaxsim import sweep as sw

    jaxsim.enable_compilation_cache()  # JAXSIM_CACHE_DIR, set by main: "off" for the cold runs
    tf = cfg["t_final"]
    if what == "evaluate_rss":
        params, gains = C.default_scenario(cfg["rss_batch"], "float64")
        m = jaxsim.evaluate(params, gains, jaxsim.paper_reference(), t_final=tf, dt=C.DT)
        jax.block_until_ready(m)
        out = {"batch": cfg["rss_batch"], "n_metrics": len(m), "rmse_mean": float(np.mean(m["rmse"]))}
    else:
        spec = sw.load_toml(str(C.ROOT / "studies" / "configs" / "monte_carlo.toml"))
        spec = dataclasses.replace(spec, n=cfg["sweep_n"], controllers=("switched",), t_final=tf, name="bench")
        if what == "sweep":
            with tempfile.TemporaryDirectory() as d:
                res = sw.run_sweep(spec, out_dir=d, progress=False)
                out = {"rows": len(res), "rmse_mean": float(np.nanmean(res["rmse"]))}
        elif what == "bare":  # the same parameter sets, final state only
            table = sw.sample_table(spec)
            params = dataclasses.replace(jaxsim.Params.default(), **{k: jax.numpy.asarray(table[k])
                                                                     for k in table if k in jaxsim.PARAM_FIELDS})
            gains = jaxsim.Gains.default()
            n = round(tf / C.DT)
            x = jaxsim.simulate(params, gains, jaxsim.paper_reference(), t_final=tf, dt=C.DT, save_every=n).x
            out = {"rows": int(x.shape[0]), "final_theta1_mean": float(np.mean(np.asarray(x)[:, -1, 0]))}
        else:
            raise ValueError(what)
    out["wall_s"] = time.perf_counter() - t0
    out["peak_rss_mib"] = _peak_rss_mib()
    return out


def _peak_rss_mib() -> float:
    """This process's peak resident set [MiB]: VmHWM, which starts afresh at exec (Linux's
    ``ru_maxrss`` keeps the parent's peak across fork + exec, so it would report the parent's)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv=None) -> dict:
    import _common as C  # noqa: I001

    import jax
    import numpy as np

    import jaxsim

    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg_name = "SMOKE" if args.smoke else "FULL"
    cfg = dict(SMOKE if args.smoke else FULL)
    if args.repeats:
        cfg["repeats"] = args.repeats
    b, tf = cfg["batch"], cfg["t_final"]
    n = round(tf / C.DT)
    params, gains = C.default_scenario(b, "float64")
    ref = jaxsim.paper_reference()
    segs = jaxsim.reference_segments(ref, tf)  # static segment starts: summarize under jit
    rows = []

    compiled = {}

    def add(label, fn):
        C.say(f"{label}: compiling ...")
        compiled[label], lower_s, compile_s = C.lower_and_compile(fn, params, gains)
        rows.append({"path": label, "batch": b, "steps": n, "compile_s": compile_s, "lower_s": lower_s})

    run = dict(t_final=tf, dt=C.DT, _features=C.PRESET_FEATURES)  # the eager preset's program (C.PRESET_FEATURES)
    add("simulate, final state only",
        lambda p, g: jaxsim.simulate(p, g, ref, **run, save_every=n).x[..., -1, 0])
    add("evaluate, every metric", lambda p, g: jaxsim.evaluate(p, g, ref, **run))
    add("evaluate, rmse only", lambda p, g: jaxsim.evaluate(p, g, ref, **run, metrics=["rmse"]))
    add("simulate, save_every=1", lambda p, g: jaxsim.simulate(p, g, ref, **run, save_every=1).x)
    add("simulate save_every=1 + summarize",
        lambda p, g: jaxsim.summarize(jaxsim.simulate(p, g, ref, **run, save_every=1), segs))
    C.say(f"timing the {len(rows)} paths in alternation, {cfg['repeats']} rounds ...")
    timed = C.time_interleaved({k: (lambda c=c: c(params, gains)) for k, c in compiled.items()}, cfg["repeats"])
    for r in rows:
        t = timed[r["path"]]
        r.update(run_s=t["min_s"], median_s=t["median_s"], steps_per_s=b * n / t["min_s"],
                 cpu_over_wall=t["cpu_s"] / t["min_s"])
    every = compiled["evaluate, every metric"](params, gains)
    only = compiled["evaluate, rmse only"](params, gains)
    full = compiled["simulate save_every=1 + summarize"](params, gains)
    compiled.clear()  # the programs (and their buffers) are not needed after this
    base = rows[0]["run_s"]
    for r in rows:
        r["over_final_state"] = r["run_s"] / base
    # The streamed metrics are summarize's numbers.
    diffs = []
    for k in (k for k in every if k in full):
        a, f = np.asarray(every[k], float), np.asarray(full[k], float)
        assert np.array_equal(np.isnan(a), np.isnan(f)), k
        ok = ~np.isnan(f)
        if ok.any():
            diffs.append(float(np.max(np.abs(a[ok] - f[ok]) / np.maximum(1.0, np.abs(f[ok])))))
    agree = max(diffs)
    np.testing.assert_array_equal(np.asarray(only["rmse"]), np.asarray(every["rmse"]))

    C.say("scipy loop (LSODA rtol 1e-5) ...")
    import _scipy_loop

    pv, gv = C.param_vector(params), C.gain_vector(C.gains_row(gains, 0))
    t_eval = np.arange(n + 1) * C.DT
    best = float("inf")
    for _ in range(cfg["scipy_runs"]):
        t0 = time.perf_counter()
        _scipy_loop.solve(pv, gv, t_eval, method="LSODA", rtol=1e-5, t_final=tf)
        best = min(best, time.perf_counter() - t0)
    ev = next(r for r in rows if r["path"] == "evaluate, every metric")
    scipy_row = {"path": "scipy solve_ivp loop, LSODA rtol 1e-5 (one run)", "batch": 1, "steps": n, "run_s": best,
                 "sims_per_s": 1.0 / best}
    ev["sims_per_s"] = b / ev["run_s"]
    rows.append(scipy_row)

    C.say("child processes: evaluate at the RSS batch, sweep and bare processes ...")
    import os
    import tempfile

    cold = dict(os.environ, JAXSIM_CACHE_DIR="off")
    rss = C.run_child(__file__, "evaluate_rss", cfg_name, env=cold)
    k = cfg["process_repeats"]

    def fastest(runs):
        best = dict(min(runs, key=lambda r: r["wall_s"]))
        best["walls_s"] = [round(r["wall_s"], 3) for r in runs]
        return best

    def alternate(envs):  # k processes of each kind, sweep and bare in turn
        runs = {what: [] for what in envs}
        for _ in range(k):
            for what, env in envs.items():
                runs[what].append(C.run_child(__file__, what, cfg_name, env=env))
        return {what: fastest(r) for what, r in runs.items()}

    got = alternate({"sweep": cold, "bare": cold})
    sweep, bare = got["sweep"], got["bare"]
    procs = [{"process": f"evaluate, every metric, batch {rss['batch']}", **rss},
             {"process": f"run_sweep, Monte Carlo, {sweep['rows']} samples", **sweep},
             {"process": f"bare simulate, the same {bare['rows']} parameter sets", **bare}]
    warm = {}
    if not args.smoke:  # warm: the processes after the first, which fills a fresh cache folder
        with tempfile.TemporaryDirectory() as c1, tempfile.TemporaryDirectory() as c2:
            envs = {"sweep": dict(os.environ, JAXSIM_CACHE_DIR=c1), "bare": dict(os.environ, JAXSIM_CACHE_DIR=c2)}
            first = {what: C.run_child(__file__, what, cfg_name, env=env) for what, env in envs.items()}
            warm = alternate(envs)
            for what in warm:
                warm[what]["first_wall_s"] = first[what]["wall_s"]
        procs += [{"process": "run_sweep, warm compilation cache", **warm["sweep"]},
                  {"process": "bare simulate, warm compilation cache", **warm["bare"]}]
    summary = {
        "evaluate_all_over_final_state": ev["over_final_state"],
        "evaluate_rmse_over_final_state": next(r for r in rows if r["path"] == "evaluate, rmse only")["over_final_state"],
        "save_every_1_over_final_state": next(r for r in rows if r["path"] == "simulate, save_every=1")["over_final_state"],
        "trajectory_and_summarize_over_evaluate": next(r for r in rows if r["path"].endswith("summarize"))["run_s"]
        / ev["run_s"],
        "max_rel_difference_evaluate_vs_summarize": agree,
        "evaluate_vs_scipy_sims_per_s": ev["sims_per_s"] / scipy_row["sims_per_s"],
        "evaluate_rss_batch_peak_mib": rss["peak_rss_mib"],
        "sweep_process_over_bare_process": sweep["wall_s"] / bare["wall_s"],
        "sweep_process_over_bare_process_warm_cache": (warm["sweep"]["wall_s"] / warm["bare"]["wall_s"]
                                                        if warm else None),
        "devices": len(jax.local_devices()),
        "dtype": "float64",
    }
    md = (f"Default scenario, float64, {summary['devices']} host device(s); batch {b}, {n} steps unless noted; "
          f"compiled ahead of time, then timed in alternation ({cfg['repeats']} rounds): run_s the fastest "
          "round, median_s the median; ratios are to the final-state simulate measured in this run.\n\n"
          + C.md_table(rows, ["path", "batch", "steps", "run_s", "median_s", "compile_s", "steps_per_s", "cpu_over_wall",
                              "over_final_state", "sims_per_s"])
          + f"\nWhole processes (imports and compiles included; the sweep and bare processes alternate, {k} of "
          "each, wall_s the fastest, walls_s all of them):\n\n"
          + C.md_table(procs, ["process", "wall_s", "walls_s", "first_wall_s", "peak_rss_mib"])
          + "\nSummary: " + json.dumps(summary, default=str) + "\n")
    payload = {"smoke": bool(args.smoke), "config": cfg, "rows": rows, "processes": procs, "summary": summary}
    C.write_results("bench_evaluate", payload, args.out, md)
    print(md)
    return payload


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        print("@@" + json.dumps(child(sys.argv[2], globals()[sys.argv[3]])))
    else:
        main()
