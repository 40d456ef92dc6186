"""Throughput of the default scenario against batch size: float32 / float64, forward / forward + gradient.

Unit of work: ``_common.forward_fn``, one 20 s closed-loop run at dt = 1 ms (20 000 RK4
steps) per batch element, state kept every 10 ms, and its RMSE; the batch is a gain sweep
(``_common.default_scenario``). "forward+grad" is ``jax.value_and_grad`` of the mean
RMSE with respect to all gains, with ``checkpoint=True`` (segment rematerialisation; the
memory without it is in bench_gradient.py). Each configuration is compiled ahead of time
(``jit(f).lower(...).compile()``), so compile and run times are separate; the run time
is the minimum over repeats, each ending in ``block_until_ready``.

steps/s counts batch x steps per second; simulations/s counts batch per second. At batch
4096 (float64, forward) the script also times ``jax.vmap`` over the same unbatched
simulation, which puts the batch on the leading (major) axis, against the native
batch-minor layout.

    python benchmarks/bench_throughput.py            # full sizes (several minutes)
    python benchmarks/bench_throughput.py --smoke    # seconds
"""

from __future__ import annotations

import _common as C  # noqa: I001  (first: enables float64)

import jax
import jax.numpy as jnp

from jaxsim import Gains

# The gradient is ~15-20x the forward time on a 2-core machine (several minutes per run at
# batch 4096), so it is timed at fewer batches: float64 up to the target's 4096, float32 up to 1024.
FULL = dict(batches=[1, 4, 16, 64, 256, 1024, 4096, 8192], dtypes=["float64", "float32"],
            kinds=["forward", "forward+grad"], t_final=C.T_FINAL, repeats=3, vmap_batch=4096,
            grad_batches={"float64": [1, 16, 256, 1024, 4096], "float32": [1, 16, 256, 1024]})
SMOKE = dict(batches=[2], dtypes=["float64"], kinds=["forward"], t_final=0.02, repeats=1,
             vmap_batch=2)


def measure(dtype: str, batch: int, kind: str, cfg: dict, repeats: int, warmup: int = 1) -> dict:
    params, gains = C.default_scenario(batch, dtype)
    if kind == "forward":
        fn = C.forward_fn(t_final=cfg["t_final"])
    else:
        fn = C.value_and_grad_fn(t_final=cfg["t_final"], checkpoint=True)
    r = C.compile_and_time(fn, params, gains, repeats=repeats, warmup=warmup)
    steps = round(cfg["t_final"] / C.DT)
    return {
        "dtype": dtype, "batch": batch, "kind": kind, "steps": steps, "lower_s": r["lower_s"],
        "compile_s": r["compile_s"], "run_s": r["min_s"], "median_s": r["median_s"],
        "cpu_over_wall": r["cpu_s"] / r["min_s"], "steps_per_s": batch * steps / r["min_s"],
        "sims_per_s": batch / r["min_s"], "runs": r["repeats"], "warmup": warmup,
    }


def measure_vmap(batch: int, cfg: dict, repeats: int) -> dict:
    """jax.vmap over unbatched runs (batch-major inside) vs native batching, float64 forward."""
    params, gains = C.default_scenario(batch, "float64")
    one = C.forward_fn(t_final=cfg["t_final"])

    def vmapped(params, gains):
        return jax.vmap(lambda kp, ki, kd: one(params, Gains(kp=kp, ki=ki, kd=kd, N=gains.N)))(
            gains.kp, gains.ki, gains.kd)

    r_v = C.compile_and_time(vmapped, params, gains, repeats=repeats)
    r_n = C.compile_and_time(one, params, gains, repeats=repeats)
    same = float(jnp.max(jnp.abs(r_v["compiled"](params, gains) - r_n["compiled"](params, gains))))
    return {"batch": batch, "vmap_run_s": r_v["min_s"], "native_run_s": r_n["min_s"],
            "native_over_vmap_speed": r_v["min_s"] / r_n["min_s"], "max_abs_rmse_difference": same}


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    load_start = C.load_average()
    rows = []
    for dtype in cfg["dtypes"]:
        for kind in cfg["kinds"]:
            grad = kind == "forward+grad"
            for batch in (cfg["grad_batches"][dtype] if grad else cfg["batches"]):
                # Rough cost: trajectories x simulated seconds, a gradient counting as ~15 forward runs.
                work = batch * cfg["t_final"] * (15 if grad else 1)
                repeats = args.repeats or (cfg["repeats"] if work < 2e4 else 2 if work < 1e5 else 1)
                # A run of minutes is timed once, without a warm-up run (its compile is ahead of time).
                row = measure(dtype, batch, kind, cfg, repeats, warmup=1 if work < 1e5 else 0)
                rows.append(row)
                C.say(f"{dtype} {kind:12s} batch {batch:5d}: compile {row['compile_s']:.2f} s, run {row['run_s']:.4f} s, "
                      f"{row['steps_per_s'] / 1e6:.2f} M steps/s, {row['sims_per_s']:.1f} sims/s, "
                      f"cpu/wall {row['cpu_over_wall']:.2f}")
    fwd = {(r["dtype"], r["batch"]): r for r in rows if r["kind"] == "forward"}
    for r in rows:
        if r["kind"] == "forward+grad":
            r["grad_over_forward"] = r["run_s"] / fwd[(r["dtype"], r["batch"])]["run_s"]
    vm = measure_vmap(cfg["vmap_batch"], cfg, args.repeats or cfg["repeats"])
    C.say(f"vmap vs native at batch {vm['batch']}: native is {vm['native_over_vmap_speed']:.2f}x faster")
    cols = ["dtype", "kind", "batch", "steps", "compile_s", "run_s", "runs", "steps_per_s", "sims_per_s",
            "cpu_over_wall", "grad_over_forward"]
    md = ("Default scenario (20 s, dt = 1 ms, switched PID, gain sweep over the batch), state kept every "
          "10 ms, RMSE per run. forward+grad: value and gradient of the mean RMSE w.r.t. the gains, "
          "checkpoint=True. Run time: min over `runs` timed runs (one, with no warm-up, for runs of minutes).\n\n" + C.md_table(rows, cols)
          + f"\n`jax.vmap` (batch-major) vs native batch-minor at batch {vm['batch']}, float64 forward: "
            f"vmap {vm['vmap_run_s']:.4g} s, native {vm['native_run_s']:.4g} s "
            f"(native {vm['native_over_vmap_speed']:.2f}x faster; RMSEs agree to {vm['max_abs_rmse_difference']:.1e} rad).\n")
    payload = {"config": {k: v for k, v in cfg.items()}, "smoke": args.smoke, "load_average_start": load_start,
               "dt": C.DT, "save_every": C.SAVE_EVERY, "rows": rows, "vmap": vm}
    C.write_results("bench_throughput", payload, args.out, md)
    return payload


if __name__ == "__main__":
    main()
