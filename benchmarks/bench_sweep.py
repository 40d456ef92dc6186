"""Sweep throughput and memory: a 4096-sample Monte Carlo of the full default scenario.

Workload: the Monte Carlo study's definition (studies/configs/monte_carlo.toml: every
physical parameter uniform within +-20 % of the preset, one motor constant per motor),
switched controller, paper reference (1 rad, 0 rad from 10 s), 20 s at dt = 1 ms (20 000
RK4 steps), float64, metrics on every step, results written chunk by chunk to a
temporary directory as ``jaxsim sweep`` does.

Each configuration runs in its own process, so its peak RSS (``ru_maxrss``) is its own:

* 4096 samples at the default 512 MiB chunk budget (the headline number);
* 1024 samples at the same budget: the peak RSS should not grow with the sample count;
* 4096 samples at 128 MiB: the peak RSS should follow the budget;
* 4096 samples at 512 MiB on two host CPU devices (``jax_num_cpu_devices = 2``): each
  chunk is split over both cores.

And the whole study as a user runs it: ``jaxsim sweep studies/configs/monte_carlo.toml``
(both controllers, 2 x 4096 runs), wall time of the process from start to exit (imports,
both compiles, the results written), with ``--cpu-devices 2`` and ``--cpu-devices 1``.

Compile time is reported apart from run time: the first chunk includes the compile, so
compile ~= first chunk - median of the other chunks, and the steady rate is measured
over the chunks after the first.

Usage: ``python benchmarks/bench_sweep.py`` (about 3 minutes on 2 cores), or ``--smoke``.
Writes benchmarks/results/bench_sweep.json and .md.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

from _common import ROOT, base_parser, md_table, say, write_results  # noqa: E402


def _spec(n: int, t_final: float):
    from jaxsim import sweep as sw

    spec = sw.load_toml(str(ROOT / "studies" / "configs" / "monte_carlo.toml"))
    import dataclasses

    return dataclasses.replace(spec, n=n, controllers=("switched",), t_final=t_final, name="bench")


def child(n: int, budget_mb: float, devices: int, t_final: float) -> dict:
    """One configuration, in this process; returns the measurements."""
    import jax

    jax.config.update("jax_num_cpu_devices", devices)
    jax.config.update("jax_enable_x64", True)
    from jaxsim import sweep as sw

    spec = _spec(n, t_final)
    stamps = []
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        res = sw.run_sweep(spec, out, memory_budget=int(budget_mb * 2**20), progress=False,
                           on_chunk=lambda j, a: stamps.append((time.perf_counter(), len(a["sample"]))))
        wall = time.perf_counter() - t0
        chunk_size = json.loads((Path(out) / "sweep.json").read_text())["chunk_size"]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = [s - p for (s, _), p in zip(stamps, [t0] + [s for s, _ in stamps[:-1]])]
    rest = times[1:]
    steady = statistics.median(rest) if rest else float("nan")
    rest_samples = sum(k for _, k in stamps[1:])
    return {
        "samples": n, "budget_mib": budget_mb, "devices": len(jax.devices()), "chunk_size": chunk_size,
        "chunks": len(stamps), "steps": spec.n_steps, "dtype": spec.dtype, "t_final_s": spec.t_final,
        "wall_s": wall, "first_chunk_s": times[0], "compile_s": times[0] - steady if rest else float("nan"),
        "run_s_excl_compile": wall - (times[0] - steady) if rest else float("nan"),
        "samples_per_s_steady": rest_samples / sum(rest) if rest else float("nan"),
        "samples_per_s_overall": n / wall,
        "peak_rss_mib": rss / 1024, "rss_after_import_mib": rss0 / 1024,
        "estimated_chunk_mib": sw.bytes_per_sample(spec) * chunk_size / 2**20,
        "failed": res.n_failed(), "diverged": res.n_diverged(),
        "rmse_mean": float(res["rmse"][~res["diverged"]].mean()),
    }


def main() -> None:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--child", nargs=4, metavar=("N", "BUDGET_MB", "DEVICES", "T_FINAL"), help=argparse_help())
    args = p.parse_args()
    if args.child:
        n, budget, dev, tf = args.child
        print("RESULT " + json.dumps(child(int(n), float(budget), int(dev), float(tf))), flush=True)
        return
    if args.smoke:
        configs, t_final = [(32, 64, 1), (64, 64, 1)], 2.0
    else:
        configs, t_final = [(4096, 512, 1), (1024, 512, 1), (4096, 128, 1), (4096, 512, 2)], 20.0
    rows = []
    for n, budget, dev in configs:
        say(f"bench_sweep: {n} samples, budget {budget} MiB, {dev} device(s) ...")
        proc = subprocess.run([sys.executable, __file__, "--child", str(n), str(budget), str(dev), str(t_final)],
                              capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        row = json.loads(next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))[7:])
        say("  " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
        rows.append(row)
    study = study_rows(args.smoke)
    cols = ["samples", "budget_mib", "devices", "chunk_size", "chunks", "steps", "wall_s", "compile_s",
            "samples_per_s_steady", "samples_per_s_overall", "peak_rss_mib", "estimated_chunk_mib", "failed"]
    md = ("Monte Carlo sweep (+-20 % on every physical parameter), switched controller, paper reference, "
          f"{t_final:g} s at dt = 1 ms (RK4), float64, metrics on every step, chunks written to disk.\n\n"
          + md_table(rows, cols) + "\n"
          + "\nThe whole study, `jaxsim sweep studies/configs/monte_carlo.toml --out DIR --cpu-devices D` "
          "(both controllers), wall time of the process:\n\n" + md_table(study) + "\n")
    path = write_results("bench_sweep" + ("_smoke" if args.smoke else ""), {"rows": rows, "study": study}, args.out,
                         markdown=md)
    say(f"wrote {path}")


def study_rows(smoke: bool) -> list[dict]:
    """Wall time of whole ``jaxsim sweep`` processes of the Monte Carlo study (smoke: 32 runs of 0.2 s)."""
    config = ROOT / "studies" / "configs" / "monte_carlo.toml"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if smoke:
            text = config.read_text().replace("n = 4096", "n = 32").replace("t_final = 20.0", "t_final = 0.2")
            config = Path(tmp) / "monte_carlo_smoke.toml"
            config.write_text(text)
        for devices in (2, 1):
            out = Path(tmp) / f"out{devices}"
            say(f"bench_sweep: jaxsim sweep {config.name} --cpu-devices {devices} ...")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "jaxsim", "sweep", str(config), "--out", str(out),
                            "--cpu-devices", str(devices)], capture_output=True, text=True, check=True)
            wall = time.perf_counter() - t0
            n = json.loads((out / "sweep.json").read_text()).get("n_samples")
            rows.append({"study": config.name, "cpu_devices": devices, "samples": n, "wall_s": wall})
            say(f"  {wall:.2f} s")
    return rows


def argparse_help() -> str:
    return "internal: run one configuration in this process"


if __name__ == "__main__":
    main()
