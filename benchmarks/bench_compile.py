"""Compile time against horizon and batch: it should not grow with either.

The step loop is a ``lax.scan`` (its body is compiled once, whatever the step count) and
the batch is an array axis (a shape, not a loop), so neither the horizon nor the batch
should change the compiled program's size. This script compiles the forward run
(``_common.forward_fn``) and two value-and-gradients of its mean RMSE ahead of time: the
hand-written adjoint the tuners use ("forward+grad, adjoint": ``evaluate(gradient="adjoint")``,
``_common.adjoint_value_and_grad_fn``) and JAX's reverse mode through ``simulate``
("forward+grad": ``checkpoint=True``). Each is compiled, ``jit(f).lower(...).compile()``,
without running it, for horizons 1-100 s at batch 64 and batches 1-8192 at 20 s, float64,
and the script reports trace + lower and compile times separately. The persistent
compilation cache is off by default and the in-memory caches are cleared before every
repeat, so every compile is a real one. The adjoint's program has one of two layouts
(``jaxsim._adjoint``): a record of every state where a device's run fits in
``_adjoint.RECORD_BYTES`` (with two devices: batch 1 at 20 s, batch 64 at 1 and 5 s),
checkpoints and a replay elsewhere.

    python benchmarks/bench_compile.py            # full sizes (about four minutes)
    python benchmarks/bench_compile.py --smoke
"""

from __future__ import annotations

import time

import _common as C  # noqa: I001

import jax

FULL = dict(horizons=[1.0, 5.0, 20.0, 100.0], horizon_batch=64, batches=[1, 64, 1024, 8192], batch_horizon=20.0,
            kinds=["forward", "forward+grad, adjoint", "forward+grad"], repeats=2)
SMOKE = dict(horizons=[0.02], horizon_batch=2, batches=[1], batch_horizon=0.02,
             kinds=["forward", "forward+grad, adjoint"], repeats=1)


def compile_times(kind: str, batch: int, t_final: float, repeats: int) -> dict:
    params, gains = C.default_scenario(batch, "float64")
    if kind == "forward":
        fn = C.forward_fn(t_final=t_final)
    elif kind == "forward+grad, adjoint":
        fn = C.adjoint_value_and_grad_fn(t_final=t_final)
    else:
        fn = C.value_and_grad_fn(t_final=t_final, checkpoint=True)
    lower, comp = [], []
    for _ in range(repeats):
        # JAX keeps compiled executables in memory, keyed by the program: clear them, or a
        # repeat would time a cache hit.
        jax.clear_caches()
        jitted = jax.jit(fn)
        t0 = time.perf_counter()
        lowered = jitted.lower(params, gains)
        t1 = time.perf_counter()
        lowered.compile()
        t2 = time.perf_counter()
        lower.append(t1 - t0)
        comp.append(t2 - t1)
    return {"kind": kind, "batch": batch, "t_final": t_final, "steps": round(t_final / C.DT),
            "lower_s": min(lower), "compile_s": min(comp)}


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    load_start = C.load_average()
    rows = []
    for kind in cfg["kinds"]:
        for t_final in cfg["horizons"]:
            rows.append({"sweep": "horizon", **compile_times(kind, cfg["horizon_batch"], t_final, repeats)})
            C.say(rows[-1])
        for batch in cfg["batches"]:
            rows.append({"sweep": "batch", **compile_times(kind, batch, cfg["batch_horizon"], repeats)})
            C.say(rows[-1])
    summary = {}
    for kind in cfg["kinds"]:
        for sweep in ("horizon", "batch"):
            c = [r["compile_s"] for r in rows if r["kind"] == kind and r["sweep"] == sweep]
            summary[f"{kind}/{sweep}"] = {"min_s": min(c), "max_s": max(c), "max_over_min": max(c) / min(c)}
    md = ("Ahead-of-time compile (no run), float64, min over repeats. Horizon sweep at batch "
          f"{cfg['horizon_batch']}; batch sweep at {cfg['batch_horizon']} s.\n\n"
          + C.md_table(rows, ["kind", "sweep", "batch", "t_final", "steps", "lower_s", "compile_s"])
          + "\nmax / min compile time within each sweep:\n\n"
          + C.md_table([{"sweep": k, **v} for k, v in summary.items()]))
    payload = {"config": cfg, "smoke": args.smoke, "load_average_start": load_start, "rows": rows,
               "summary": summary}
    C.write_results("bench_compile", payload, args.out, md)
    return payload


if __name__ == "__main__":
    main()
