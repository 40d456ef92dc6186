"""Using the whole machine: jaxsim's default path (one device per core, lane blocks) against numba.

Measures, in one run of this script (each configuration in its own child process where
the device setup must precede JAX; ratios are of numbers taken minutes apart on the same
machine, so the load of other processes shows in ``load_average``):

* the default scenario (20 s at dt = 1 ms, final state only, float64) at batch 4096:
  - jaxsim's default path (all local devices, one per core since ``import jaxsim``,
    cache-sized lane blocks);
  - one device with XLA's own threads, unblocked (``JAXSIM_CPU_DEVICES=0``), at batch
    4096 and 1024: the path before the devices were split;
  - the same process pinned to one core (``os.sched_setaffinity``);
  - two devices without blocks, at batch 4096 and 2048;
  - the default path in float32;
* numba: the scalar RK4 loop on one thread, and ``prange`` over the runs on all cores;
* per-lane throughput of the default path from batch 1024 to 65536 (5 s runs);
* the lane block size: the default path at batch 8192 with blocks of 256 ... 4096 lanes,
  float64 and float32;
* one unbatched run (the README's first example): the default path against one device.

    python benchmarks/bench_parallel.py            # full sizes (~15 min)
    python benchmarks/bench_parallel.py --smoke
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
FULL = dict(batch=4096, t_final=20.0, repeats=5, numba_runs=16, numba_prange_runs=256,
            scaling=[1024, 4096, 16384, 65536], scaling_t_final=5.0, blocks=[256, 512, 1024, 2048, 4096],
            block_batch=8192, block_t_final=5.0)
# The smoke run checks that every configuration runs and gives the default path's bits:
# one size per sweep is enough (each is a compile).
SMOKE = dict(batch=32, t_final=0.02, repeats=1, numba_runs=2, numba_prange_runs=4, scaling=[32],
             scaling_t_final=0.02, blocks=[16], block_batch=64, block_t_final=0.02)


def measure(cfg: dict, what: str) -> dict:
    """One measurement in this process (the device setup was made by the parent)."""
    import _common as C  # noqa: I001

    import jax
    import numpy as np

    import jaxsim

    def timed(batch, dtype, t_final, **options):
        params, gains = C.default_scenario(batch, dtype)
        n = round(t_final / C.DT)

        def f(params, gains):
            return jaxsim.simulate(params, gains, t_final=t_final, dt=C.DT, save_every=n,
                                   _features=C.PRESET_FEATURES, **options).x[..., -1, 0]

        r = C.compile_and_time(f, params, gains, repeats=cfg["repeats"])
        out = np.asarray(r.pop("compiled")(params, gains))
        return {"batch": batch, "dtype": dtype, "steps": n, "run_s": r["min_s"], "compile_s": r["compile_s"],
                "cpu_over_wall": r["cpu_s"] / r["min_s"], "steps_per_s": batch * n / r["min_s"],
                "devices": len(options.get("devices") or jax.local_devices()), "final_theta1": out.tolist()}

    one = jax.local_devices()[:1]
    b, tf = cfg["batch"], cfg["t_final"]
    if what == "default":
        rows = [dict(config="default path", **timed(b, "float64", tf)),
                dict(config="default path, float32", **timed(b, "float32", tf))]
        rows += [dict(config="default path, no lane blocks", **timed(b, "float64", tf, lane_block=0))]
        rows += [dict(config="default path, two devices, batch / 2", **timed(b // 2, "float64", tf, lane_block=0))]
        for n in cfg["scaling"]:
            rows.append(dict(config="scaling", **timed(n, "float64", cfg["scaling_t_final"])))
        for dtype in ("float64", "float32"):
            for lb in cfg["blocks"]:
                rows.append(dict(config="lane block", lane_block=lb,
                                 **timed(cfg["block_batch"], dtype, cfg["block_t_final"], lane_block=lb)))
        # One unbatched run: the default path and one device (the same path: no lanes).
        p, g = jaxsim.Params.default(), jaxsim.Gains.default()
        for label, opts in (("unbatched, default", {}), ("unbatched, one device", {"devices": one})):
            r = C.compile_and_time(lambda p, g, o=opts: jaxsim.simulate(p, g, t_final=tf, dt=C.DT,
                                                                        _features=C.PRESET_FEATURES, **o).x,
                                   p, g, repeats=cfg["repeats"])
            rows.append({"config": label, "run_s": r["min_s"], "compile_s": r["compile_s"]})
        return {"rows": rows}
    if what in ("one_device", "pinned"):
        rows = [dict(config=f"{what.replace('_', ' ')}, XLA threads" if what == "one_device" else "one device, pinned to one core",
                     **timed(b, "float64", tf, devices=one, lane_block=0))]
        if what == "one_device":
            rows.append(dict(config="one device, XLA threads, batch / 4", **timed(b // 4, "float64", tf, devices=one,
                                                                                lane_block=0)))
        return {"rows": rows}
    if what == "numba":
        from _numba_loop import simulate_numba, simulate_numba_batch

        import time

        params, gains = C.default_scenario(cfg["numba_prange_runs"], "float64")
        n = round(tf / C.DT)
        ref = C.paper_reference_steps(n, C.DT)
        pv = C.param_vector(params)
        gv = np.stack([C.gain_vector(C.gains_row(gains, j)) for j in range(cfg["numba_prange_runs"])])
        simulate_numba(pv, gv[0], ref[:10], C.DT, save_every=10)  # compile
        simulate_numba_batch(pv, gv[:2], ref[:10], C.DT, save_every=10)
        best1 = bestp = float("inf")
        for _ in range(cfg["repeats"]):
            t0 = time.perf_counter()
            for j in range(cfg["numba_runs"]):
                simulate_numba(pv, gv[j], ref, C.DT, save_every=n)
            best1 = min(best1, time.perf_counter() - t0)
            t0 = time.perf_counter()
            simulate_numba_batch(pv, gv, ref, C.DT, save_every=n)
            bestp = min(bestp, time.perf_counter() - t0)
        import numba

        return {"rows": [
            {"config": "numba, one thread", "runs": cfg["numba_runs"], "steps": n, "run_s": best1,
             "steps_per_s": cfg["numba_runs"] * n / best1},
            {"config": f"numba prange, {numba.get_num_threads()} threads", "runs": cfg["numba_prange_runs"],
             "steps": n, "run_s": bestp, "steps_per_s": cfg["numba_prange_runs"] * n / bestp},
        ]}
    raise ValueError(what)


def _child(what: str, cfg_name: str, env: dict, pin: bool = False) -> dict:
    """Run ``measure`` in a fresh process with ``env`` (and pinned to one core)."""
    import _common as C

    return C.run_child(__file__, what, cfg_name, *(["--pin"] if pin else []), env=env)


def main(argv=None) -> dict:
    import _common as C  # noqa: I001

    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg_name = "SMOKE" if args.smoke else "FULL"
    cfg = SMOKE if args.smoke else FULL
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSIM_CPU_DEVICES")}
    rows = []
    C.say("numba, one thread and prange ...")
    rows += _child("numba", cfg_name, base)["rows"]
    C.say("jaxsim default path ...")
    rows += _child("default", cfg_name, base)["rows"]
    C.say("jaxsim one device, XLA threads ...")
    rows += _child("one_device", cfg_name, {**base, "JAXSIM_CPU_DEVICES": "0"})["rows"]
    C.say("jaxsim one device, pinned ...")
    rows += _child("pinned", cfg_name, {**base, "JAXSIM_CPU_DEVICES": "0"}, pin=True)["rows"]
    by = {r["config"]: r for r in rows}
    numba1 = by["numba, one thread"]["steps_per_s"]
    numbap = next(r for r in rows if r["config"].startswith("numba prange"))["steps_per_s"]
    default = by["default path"]
    ref_final = default.pop("final_theta1")
    for r in rows:
        final = r.pop("final_theta1", None)
        if "steps_per_s" in r:
            r["vs_numba_1thread"] = r["steps_per_s"] / numba1
            r["vs_numba_prange"] = r["steps_per_s"] / numbap
        if (final is not None and r.get("batch") == default["batch"] and r.get("dtype") == "float64"
                and r.get("steps") == default["steps"]):
            # The same runs whatever the devices and blocks: bit for bit.
            r["same_bits_as_default"] = final == ref_final
    scaling = [r for r in rows if r["config"] == "scaling"]
    per_lane = [r["steps_per_s"] / r["batch"] for r in scaling]
    summary = {
        "default_vs_numba_1thread": default["vs_numba_1thread"],
        "default_vs_numba_prange": default["vs_numba_prange"],
        "float32_over_float64": by["default path, float32"]["steps_per_s"] / default["steps_per_s"],
        "scaling_steps_per_s": {r["batch"]: r["steps_per_s"] for r in scaling},
        "scaling_spread": (max(r["steps_per_s"] for r in scaling) / min(r["steps_per_s"] for r in scaling)
                           if scaling else None),
        "per_lane_note": per_lane and "steps/s of the whole batch: flat means throughput per lane is constant",
        "best_lane_block": {dt: max((r for r in rows if r["config"] == "lane block" and r["dtype"] == dt),
                                    key=lambda r: r["steps_per_s"])["lane_block"] for dt in ("float64", "float32")},
        "unbatched_default_over_one_device": by["unbatched, default"]["run_s"] / by["unbatched, one device"]["run_s"],
    }
    cols = ["config", "batch", "dtype", "devices", "lane_block", "steps", "run_s", "compile_s", "steps_per_s",
            "cpu_over_wall", "vs_numba_1thread", "vs_numba_prange", "same_bits_as_default"]
    md = ("Default scenario (20 s at dt = 1 ms unless noted), final state only; each group in its own process, "
          "minimum over repeats; the ratios are to numba's steps/s measured in this run.\n\n"
          + C.md_table(rows, cols) + "\nSummary: " + json.dumps(summary, default=str) + "\n")
    payload = {"smoke": bool(args.smoke), "config": cfg, "rows": rows, "summary": summary}
    C.write_results("bench_parallel", payload, args.out, md)
    print(md)
    return payload


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:  # one group of measurements, in its own process
        if "--pin" in sys.argv:  # before JAX starts its threads
            os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        print("@@" + json.dumps(measure(globals()[sys.argv[3]], sys.argv[2])))
    else:
        main()
