"""Run every benchmark, then write ``summary.md``: each issue target against the measured value.

Each script runs in its own process (a fresh JAX, its memory returned at the end), in an
order where bench_work_precision.py can pick up bench_diffrax.py's adaptive points. The
load average is printed before each script: the numbers are only as good as the machine
is quiet.

    python benchmarks/run_all.py                 # full sizes, results in benchmarks/results/
    python benchmarks/run_all.py --smoke --out /tmp/bench   # seconds per script
    python benchmarks/run_all.py --summary-only  # rebuild summary.md from the JSON files
    python benchmarks/run_all.py --only bench_numba bench_diffrax
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = ["bench_compile", "bench_throughput", "bench_numba", "bench_diffrax", "bench_work_precision",
           "bench_gradient", "bench_roofline", "bench_parallel", "bench_mode_select", "bench_evaluate", "bench_features",
           "bench_sweep"]


def _load(out: Path, name: str) -> dict | None:
    path = out / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _fmt(v, spec: str = ".3g") -> str:
    return "n/a" if v is None else format(v, spec)


def summarize(out: Path) -> str:
    """The targets table from the results JSON files in ``out``."""
    data = {n: _load(out, n) for n in SCRIPTS}
    tp, cp, nb, dx, wp, gr, rf, pl = (data[n] for n in ("bench_throughput", "bench_compile", "bench_numba",
                                                         "bench_diffrax", "bench_work_precision", "bench_gradient",
                                                         "bench_roofline", "bench_parallel"))
    big = 4096
    rows = []
    if wp:
        m = wp["summary"]
        ratio = m.get("ratio_vs_fastest_matched_scipy")
        detail = "; ".join(f"{k} {v['setting']}: {v['jaxsim_sims_per_s_ratio']:.0f}x" for k, v in m["matched"].items()
                           if v and k.startswith("scipy"))
        rows.append(("simulations/s vs the scipy loop at matched accuracy", ">= 1000x", _fmt(ratio, ".0f") + "x",
                     ratio is not None and ratio >= 1000,
                     f"jaxsim float64 dt = 1 ms, batch {m['jaxsim']['batch']}, error {m['jaxsim']['error_rad']:.1e} rad, "
                     f"against the fastest scipy setting at least as accurate ({detail})"))
    if nb:
        r = [x for x in nb["rows"] if x["impl"].startswith("jaxsim") and x["batch"] == big]
        ratio = r[0]["ratio_to_numba"] if r else None
        rows.append(("steps/s vs the numba scalar loop", ">= 5x", _fmt(ratio, ".2f") + "x",
                     ratio is not None and ratio >= 5,
                     f"plain `simulate`, batch {big}: {(r[0]['steps_per_s'] / 1e6 if r else float('nan')):.1f} M steps/s; "
                     f"numba {nb['rows'][0]['steps_per_s'] / 1e6:.1f} M steps/s (1 thread)"))
    if pl and "summary" in pl and "default_vs_numba_prange" in pl["summary"]:
        m = pl["summary"]
        d = next(r for r in pl["rows"] if r["config"] == "default path")
        rows.append(("default path steps/s vs numba, 1 thread / prange on all cores", ">= 2.7x / >= 1.3x",
                     f"{m['default_vs_numba_1thread']:.2f}x / {m['default_vs_numba_prange']:.2f}x",
                     m["default_vs_numba_1thread"] >= 2.7 and m["default_vs_numba_prange"] >= 1.3,
                     f"bench_parallel: {d['devices']} devices, {d['steps_per_s'] / 1e6:.1f} M steps/s; "
                     f"float32 / float64 {m['float32_over_float64']:.2f}x; per-lane spread 1024-65536 "
                     f"{_fmt(m.get('scaling_spread'), '.2f')}x; unbatched default / one device "
                     f"{m['unbatched_default_over_one_device']:.2f}x"))
    ev = data.get("bench_evaluate")
    if ev:
        m = ev["summary"]
        rows.append(("evaluate (every metric) / final-state simulate, 1024 x 20 s", "<= 1.3x",
                     f"{m['evaluate_all_over_final_state']:.2f}x", m["evaluate_all_over_final_state"] <= 1.3,
                     f"RMSE alone {m['evaluate_rmse_over_final_state']:.2f}x; agrees with summarize to "
                     f"{m['max_rel_difference_evaluate_vs_summarize']:.1e}"))
        rows.append(("simulate(save_every=1) / final-state simulate", "<= 2.5x",
                     f"{m['save_every_1_over_final_state']:.2f}x", m["save_every_1_over_final_state"] <= 2.5,
                     "1024 x 20 s, float64"))
        rows.append(("peak RSS, evaluate of 4096 x 20 s, every metric", "< 1 GB",
                     f"{m['evaluate_rss_batch_peak_mib']:.0f} MiB", m["evaluate_rss_batch_peak_mib"] < 1000,
                     "whole process, compile included"))
        rows.append(("sweep process / bare simulating process, 1024 x 20 s", "<= 1.5x",
                     f"{m['sweep_process_over_bare_process']:.2f}x", m["sweep_process_over_bare_process"] <= 1.5,
                     "wall time of whole processes, imports and compiles included, no compilation cache; the "
                     "fastest of alternating processes"))
        if m.get("sweep_process_over_bare_process_warm_cache") is not None:
            w = m["sweep_process_over_bare_process_warm_cache"]
            rows.append(("the same, warm compilation cache (a rerun of the command line)", "<= 1.5x", f"{w:.2f}x",
                         w <= 1.5, "both processes load their programs from a cache folder the first run filled"))
        sw = data.get("bench_sweep")
        study = {r["cpu_devices"]: r["wall_s"] for r in (sw or {}).get("study", [])}
        if 1 in study and 2 in study:
            rows.append(("the monte_carlo.toml study (2 x 4096 x 20 s), whole `jaxsim sweep` process",
                         "<= 15 s (2 devices) / <= 25 s (1)", f"{study[2]:.1f} s / {study[1]:.1f} s",
                         study[2] <= 15 and study[1] <= 25, "bench_sweep: imports, compile, run and files included"))
        rows.append(("metric runs/s vs the scipy loop (LSODA rtol 1e-5)", ">= 1000x",
                     f"{m['evaluate_vs_scipy_sims_per_s']:.0f}x", m["evaluate_vs_scipy_sims_per_s"] >= 1000,
                     "evaluate with every metric, batch 1024"))
    if dx:
        f = [x for x in dx["fixed"] if x["batch"] == big]
        ratio = f[0]["jaxsim_over_diffrax"] if f else None
        rows.append(("steps/s vs diffrax, same step count", ">= 3x", _fmt(ratio, ".2f") + "x",
                     ratio is not None and ratio >= 3,
                     f"RK4 tableau, dt = 1 ms, batch {big}; adaptive Tsit5 at matched accuracy: "
                     f"{_fmt(dx['summary'].get('matched_ratio'), '.2f')}x"))
    if tp or gr:
        # The hand-written adjoint (bench_gradient's "grad, adjoint") where it was measured;
        # JAX's own reverse mode (bench_throughput, checkpoint=True) beside it.
        g = [x for x in tp["rows"] if x["kind"] == "forward+grad" and x["batch"] == big
             and x["dtype"] == "float64"] if tp else []
        autodiff = g[0].get("grad_over_forward") if g else None
        ratios = gr["summary"]["grad_over_forward"] if gr else {}
        ratio = ratios.get("grad, adjoint", autodiff)
        how = []
        if "grad, adjoint" in ratios:
            how.append(f"the hand-written adjoint (evaluate(gradient='adjoint')), batch {gr['summary']['batch']}")
        if gr:
            how.append("bench_gradient: " + ", ".join(f"{k} " + (f"{v:.2f}x" if v is not None else "not run (memory)")
                                                      for k, v in ratios.items() if k != "forward"))
        if autodiff is not None:
            how.append(f"bench_throughput, JAX's reverse mode with checkpoint=True, batch {big}: {autodiff:.2f}x")
        rows.append(("value-and-grad time / forward time", "<= 4x", _fmt(ratio, ".2f") + "x",
                     ratio is not None and ratio <= 4, "; ".join(how)))
    if cp:
        # "forward+grad, adjoint": the tuners' gradient (wanted under 3 s); "forward+grad":
        # JAX's reverse mode with checkpoint=True, the alternative.
        for kind, limit in (("forward", 5.0), ("forward+grad, adjoint", 3.0), ("forward+grad", 5.0)):
            c = [r["compile_s"] for r in cp["rows"] if r["kind"] == kind]
            if not c:
                continue
            flat = max(v["max_over_min"] for k, v in cp["summary"].items() if k.startswith(kind + "/"))
            lower = [r["lower_s"] for r in cp["rows"] if r["kind"] == kind]

            def series(sweep, key, unit, kind=kind):
                rs = [r for r in cp["rows"] if r["kind"] == kind and r["sweep"] == sweep]
                return (", ".join(f"{r[key]:g}" for r in rs) + f" {unit}: "
                        + ", ".join(f"{r['compile_s']:.2f}" for r in rs) + " s")

            rows.append((f"compile time ({kind}), flat in horizon and batch", f"< {limit:g} s, flat",
                         f"{min(c):.2f}-{max(c):.2f} s", max(c) < limit and flat < 2,
                         f"largest max/min within a sweep {flat:.2f}; horizon {series('horizon', 't_final', 's')} "
                         f"(batch {cp['config']['horizon_batch']}); batch {series('batch', 'batch', 'runs')} "
                         f"({cp['config']['batch_horizon']:g} s); tracing and lowering "
                         f"{min(lower):.2f}-{max(lower):.2f} s apart"))
    lines = ["# Benchmark summary: the performance targets", "",
             "At batch 4096 (unless stated), float64, dt = 1 ms; every number from the results files in this "
             "folder."]
    lines.append("")
    lines += ["| target | wanted | measured | met | how |", "|---|---|---|---|---|"]
    for name, want, got, ok, how in rows:
        lines.append(f"| {name} | {want} | {got} | {'yes' if ok else 'no'} | {how} |")
    if rf:
        r64 = next(r for r in rf["rows"] if r["dtype"] == "float64")
        lines += ["", f"The limit: {r64['hand_flops_per_step']} flops per RK4 step (by hand; XLA counts "
                      f"{r64['xla_flops_per_step']:.0f} elementwise operations), {r64['steps_per_s'] / 1e6:.1f} M steps/s = "
                      f"{r64['achieved_gflops']:.2f} GFLOP/s = {100 * r64['fraction_of_peak']:.2f}% of the "
                      f"{r64['peak_gflops']:.0f} GFLOP/s float64 peak ({r64['peak_formula']}); "
                      f"{100 * r64['fraction_of_256bit_peak']:.2f}% of the 256-bit peak XLA's code can reach; "
                      f"{r64['kernels_per_step']} kernels per step."]
        d = next((r for r in (pl or {}).get("rows", []) if r.get("config") == "default path"), None)
        if d:
            g = r64["hand_flops_per_step"] * d["steps_per_s"] / 1e9
            lines.append(f"The default path on every core (bench_parallel): {d['steps_per_s'] / 1e6:.1f} M steps/s = "
                         f"{g:.2f} GFLOP/s = {100 * g / r64['peak_gflops']:.2f}% of peak.")
    lines += ["", "Each script's run (ratios are only ever taken within one run; runs made at other "
                  "times may be on another machine):", ""]
    lines += [f"- {n}: {d['machine'].get('timestamp', '?')}, {d['machine'].get('cpu_model', '?')}, "
              f"{d['machine'].get('clock_ghz', float('nan')):.2f} GHz, load average (1/5/15 min) at the end "
              f"{d['machine'].get('load_average_1_5_15')}" for n, d in data.items() if d]
    commits = sorted({d["machine"].get("git_commit") for d in data.values() if d} - {None})
    # A run made on a working tree that differed from its commit under jaxsim/, by script.
    changes = [f"{n} ({', '.join(d['machine']['jaxsim_uncommitted_changes'])})" for n, d in data.items()
               if d and d["machine"].get("jaxsim_uncommitted_changes")]
    lines += ["", f"Commit(s): {', '.join(commits)}" + (f"; runs made with uncommitted changes under jaxsim/: "
                                                          f"{'; '.join(changes)}" if changes else "") + "."]
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="tiny sizes")
    p.add_argument("--out", type=Path, default=HERE / "results", help="results folder")
    p.add_argument("--only", nargs="*", default=None, help="run only these scripts (names without .py)")
    p.add_argument("--summary-only", action="store_true", help="only rebuild summary.md")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.summary_only:
        import os

        for name in args.only or SCRIPTS:
            cmd = [sys.executable, str(HERE / f"{name}.py"), "--out", str(args.out)] + (["--smoke"] if args.smoke else [])
            print(f"== {name} (load average {[round(v, 2) for v in os.getloadavg()]})", flush=True)
            t0 = time.perf_counter()
            rc = subprocess.call(cmd)
            print(f"== {name}: exit {rc}, {time.perf_counter() - t0:.0f} s", flush=True)
            if rc:
                return rc
    print(summarize(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
