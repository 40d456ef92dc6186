"""Using the whole machine from user code: both cores, and a batch that stays in cache.

The profile of the batched run (bench_roofline.py, bench_throughput.py's cpu_over_wall)
shows two things a user can act on without touching the simulator:

* XLA's CPU backend runs the step loop on one core: ``cpu_over_wall`` stays near 1.
  Giving XLA one host device per core (``XLA_FLAGS=--xla_force_host_platform_device_count``)
  and splitting the batch over them with ``jax.shard_map`` runs one loop per core; the
  runs are independent, so no communication is needed.
* Per step, every kernel streams (8, batch) arrays; at batch 4096 the working set of a
  step (a dozen such arrays, 256 KiB each in float64) no longer fits the 2 MiB L2 cache.
  ``jax.lax.map`` over chunks of the batch (whole 20 s runs of ``chunk`` trajectories, one
  chunk after another) keeps it there.

This script re-runs itself in a child process with the device-count flag, then times the
forward run of the default scenario at batch 4096 four ways (plain, chunked, sharded over
the cores, both), checks that all four give the same RMSEs, and times the numba scalar
loop in the same process for the ratio.

    python benchmarks/bench_parallel.py            # full sizes (a few minutes)
    python benchmarks/bench_parallel.py --smoke
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
FLAG = "--xla_force_host_platform_device_count"
FULL = dict(batch=4096, chunks=[256, 512], t_final=20.0, repeats=3, numba_runs=16)
SMOKE = dict(batch=8, chunks=[2], t_final=0.02, repeats=1, numba_runs=2)


def _respawn(argv: list[str]) -> int:
    """Run this script again with one XLA host device per core (the flag must precede JAX)."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" {FLAG}={n}").strip()
    return subprocess.call([sys.executable, str(Path(__file__).resolve()), *argv, "--child"], env=env)


def child(argv: list[str]) -> dict:
    import _common as C  # noqa: I001 (after the flag is in the environment)

    import jax
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec as P

    from _numba_loop import simulate_numba
    from jaxsim import Gains

    parser = C.base_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--child", action="store_true", help=argparse_hidden())
    args = parser.parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    load_start = C.load_average()
    devices = jax.devices()
    batch, t_final = cfg["batch"], cfg["t_final"]
    n_steps = round(t_final / C.DT)
    params, gains = C.default_scenario(batch, "float64")
    one = C.forward_fn(t_final=t_final)

    def chunked(chunk):
        def f(params, gains):
            n = gains.kp.shape[0] // chunk
            ks = [a.reshape(n, chunk, 3) for a in (gains.kp, gains.ki, gains.kd)]
            out = jax.lax.map(lambda k: one(params, Gains(kp=k[0], ki=k[1], kd=k[2], N=gains.N)), ks)
            return out.reshape(-1)
        return f

    mesh = Mesh(np.array(devices), ("batch",))

    def sharded(f):
        specs_p = jax.tree_util.tree_map(lambda _: P(), params)
        specs_g = Gains(kp=P("batch", None), ki=P("batch", None), kd=P("batch", None), N=P())
        # check_vma=False: simulate starts its scan carry from constants (zeros), which
        # shard_map's varying-axis check would want cast to "varying" first; every shard's
        # runs are independent, so there is nothing to check.
        return jax.shard_map(f, mesh=mesh, in_specs=(specs_p, specs_g), out_specs=P("batch"), check_vma=False)

    configs = {"plain": one}
    for chunk in cfg["chunks"]:
        configs[f"chunked {chunk}"] = chunked(chunk)
    if len(devices) > 1:
        configs[f"sharded over {len(devices)} devices"] = sharded(one)
        for chunk in cfg["chunks"]:
            if (batch // len(devices)) % chunk == 0:
                configs[f"sharded over {len(devices)} devices + chunked {chunk}"] = sharded(chunked(chunk))
    rows, ref_out = [], None
    for name, f in configs.items():
        r = C.compile_and_time(f, params, gains, repeats=repeats)
        out = np.asarray(r["compiled"](params, gains))
        ref_out = out if ref_out is None else ref_out
        rows.append({"config": name, "run_s": r["min_s"], "steps_per_s": batch * n_steps / r["min_s"],
                     "cpu_over_wall": r["cpu_s"] / r["min_s"], "compile_s": r["compile_s"],
                     "max_abs_rmse_difference_to_plain": float(np.max(np.abs(out - ref_out)))})
        C.say(f"{name}: {r['min_s']:.3f} s, {rows[-1]['steps_per_s'] / 1e6:.2f} M steps/s, "
              f"cpu/wall {rows[-1]['cpu_over_wall']:.2f}")
    for row in rows:
        row["speedup_over_plain"] = rows[0]["run_s"] / row["run_s"]

    # numba, same process, for the ratio.
    ref_steps = C.paper_reference_steps(n_steps, C.DT)
    pv = C.param_vector(params)
    simulate_numba(pv, C.gain_vector(C.gains_row(gains, 0)), ref_steps, C.DT, save_every=C.SAVE_EVERY)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for j in range(cfg["numba_runs"]):
            simulate_numba(pv, C.gain_vector(C.gains_row(gains, j)), ref_steps, C.DT, save_every=C.SAVE_EVERY)
        times.append(time.perf_counter() - t0)
    numba_sps = cfg["numba_runs"] * n_steps / min(times)
    for row in rows:
        row["ratio_to_numba"] = row["steps_per_s"] / numba_sps
    best = max(rows, key=lambda r: r["steps_per_s"])
    C.say(f"numba {numba_sps / 1e6:.2f} M steps/s; best jaxsim configuration ({best['config']}) "
          f"{best['ratio_to_numba']:.2f}x numba")
    md = (f"Forward run + RMSE, default scenario, batch {batch}, {n_steps} steps, float64, {len(devices)} XLA host "
          f"device(s) ({FLAG}). numba: {numba_sps / 1e6:.2f} M steps/s (1 thread, same process).\n\n"
          + C.md_table(rows, ["config", "run_s", "steps_per_s", "speedup_over_plain", "ratio_to_numba",
                              "cpu_over_wall", "compile_s", "max_abs_rmse_difference_to_plain"]))
    payload = {"config": cfg, "smoke": args.smoke, "load_average_start": load_start, "devices": len(devices),
               "rows": rows, "numba_steps_per_s": numba_sps, "numba_times_s": times, "best": best}
    C.write_results("bench_parallel", payload, args.out, md)
    return payload


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--child" in argv:
        return child(argv)
    rc = _respawn(argv)
    if rc:
        raise RuntimeError(f"bench_parallel child process failed with exit code {rc}")
    out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else HERE / "results"
    return json.loads((out / "bench_parallel.json").read_text())


if __name__ == "__main__":
    main()
