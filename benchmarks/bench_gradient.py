"""Cost of the gradient: value-and-gradient time over forward time, and memory with / without checkpointing.

The loss is the mean RMSE of the default scenario over the gain sweep; its gradient is
taken with respect to all gains by reverse mode (``jax.value_and_grad``) through the 20 000
RK4 steps. Without checkpointing, reverse mode stores the residuals of every step;
``simulate(checkpoint=True)`` stores the carry of O(sqrt(steps)) segments and recomputes
each segment's steps in the backward pass (about one more forward pass of work). "grad,
adjoint" is the same value and gradient through ``evaluate(metrics=["rmse"],
gradient="adjoint")``: the hand-written adjoint of ``jaxsim._adjoint`` (checkpoints every
~sqrt(steps) steps, each step's transpose written out), the tuning losses' default.

Memory is XLA's own account of the compiled program (``compiled.memory_analysis()``:
temporary buffers, plus arguments and outputs), read without running it, so configurations
that would not fit in this machine's memory are still measured; they are timed only where
the temporaries stay below ``--max-temp-gib`` (default 6 GiB).

    python benchmarks/bench_gradient.py            # full sizes (several minutes)
    python benchmarks/bench_gradient.py --smoke
    python benchmarks/bench_gradient.py --streamed --out results/tuning   # the tuning loss

``--streamed`` measures the tuning loss instead (``jaxsim.tuning.make_loss``: the mean
RMSE over a batch of plants, streamed through the run by ``jaxsim.evaluate``, no stored
trajectory) and its value-and-gradient with respect to the nine log-gains: by the
hand-written adjoint (``gradient="adjoint"``, the tuners' default), by JAX's reverse mode
(with and without checkpointing) and by forward mode (nine tangents), at batches 16, 256
and 4096: run time over the forward run's, and compile times.
"""

from __future__ import annotations

import _common as C  # noqa: I001

import jax

from bench_roofline import loop_kernels

FULL = dict(time_batches=[256, 1024], t_final=C.T_FINAL, memory_horizons=[1.0, 5.0, 20.0], memory_batches=[64, 4096],
            repeats=3, fast_repeats=9, kinds=["forward", "grad, adjoint", "grad, no checkpoint", "grad, checkpoint"])
SMOKE = dict(time_batches=[2], t_final=0.02, memory_horizons=[0.02], memory_batches=[], repeats=1, fast_repeats=1,
             kinds=["forward", "grad, adjoint", "grad, checkpoint"])


def _memory(compiled) -> dict:
    m = compiled.memory_analysis()
    if m is None:
        return {}
    return {"temp_mib": m.temp_size_in_bytes / 2**20, "argument_mib": m.argument_size_in_bytes / 2**20,
            "output_mib": m.output_size_in_bytes / 2**20,
            "total_mib": (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20}


def _fn(kind: str, t_final: float):
    if kind == "forward":
        return C.forward_fn(t_final=t_final)
    if kind == "grad, adjoint":
        return C.adjoint_value_and_grad_fn(t_final=t_final)
    return C.value_and_grad_fn(t_final=t_final, checkpoint=(kind == "grad, checkpoint"))


STREAMED = dict(batches=[16, 256, 4096], t_final=2.0, horizons=[2.0, 8.0], horizon_batch=16, repeats=3, budget_s=10.0,
                kinds=["forward", "reverse, adjoint", "reverse, adjoint + switch times", "reverse",
                       "reverse, checkpoint", "forward mode"])
STREAMED_SMOKE = dict(batches=[2], t_final=0.02, horizons=[0.02], horizon_batch=2, repeats=1, budget_s=0.0,
                      kinds=["forward", "reverse, adjoint", "reverse", "forward mode"])


def _streamed_fn(kind: str, batch: int, t_final: float):
    """The tuning loss (jaxsim.evaluate inside) or its value-and-gradient, jitted, and its args."""
    import dataclasses

    import jax.numpy as jnp

    from jaxsim import Gains, Params
    from jaxsim.tuning import make_gain_map, make_loss, value_and_grad_fn

    p = Params.default()
    plants = dataclasses.replace(p, B=jnp.geomspace(2.5e-5, 4e-4, batch))
    gm = make_gain_map(Gains.default(), "all", "log")
    # "reverse, adjoint": the hand-written adjoint (jaxsim._adjoint); the other kinds JAX's
    # own derivatives of evaluate's loop, whose forward run is the unit.
    # "+ switch times": the adjoint with the mesh switches' saltation term (switch_times=True).
    gradient = "adjoint" if kind.startswith("reverse, adjoint") else "autodiff"
    loss = make_loss(plants, gain_map=gm, t_final=t_final, dt=C.DT, checkpoint=(kind == "reverse, checkpoint"),
                     gradient=gradient, switch_times=kind.endswith("switch times"))
    if kind == "forward":
        f = lambda th, pl: loss(th, pl)[0]
    else:
        vg = value_and_grad_fn(loss, "forward" if kind == "forward mode" else "reverse")
        f = lambda th, pl: _vg_out(vg(th, pl))
    return jax.jit(f), (jnp.zeros(9), plants)


def _time_in_groups(calls: dict, fast_rounds: int, slow_rounds: int, budget_s: float = 0.0) -> tuple[dict, dict]:
    """``C.time_interleaved`` in two alternations, each with the forward run in it: the
    forward run and the adjoint's kinds, then the forward run again and JAX's own
    derivatives. In one alternation at 4096 lanes JAX's kinds (2.5-2.8 s each) made a round
    9 s, so the adjoint's ratio rested on 3 rounds. Returns (timings by kind, the forward
    run's timing of each kind's own alternation)."""
    fast = [k for k in calls if k == "forward" or "adjoint" in k]
    slow = ["forward"] + [k for k in calls if k not in fast]
    timed = C.time_interleaved({k: calls[k] for k in fast}, fast_rounds, budget_s=budget_s)
    forward_of = {k: timed["forward"] for k in fast}
    if len(slow) > 1:
        other = C.time_interleaved({k: calls[k] for k in slow}, slow_rounds, budget_s=budget_s)
        timed.update({k: other[k] for k in slow[1:]})
        forward_of.update({k: other["forward"] for k in slow[1:]})
    return timed, forward_of


def _vg_out(out):
    (value, _), grad = out
    return value, grad


def streamed(args) -> dict:
    cfg = STREAMED_SMOKE if args.smoke else STREAMED
    repeats = args.repeats or cfg["repeats"]
    rows = []
    runs = [(b, cfg["t_final"]) for b in cfg["batches"]]
    runs += [(cfg["horizon_batch"], h) for h in cfg["horizons"] if (cfg["horizon_batch"], h) not in runs]
    for batch, t_final in runs:
        # Every kind compiled first, then all timed in alternation (C.time_interleaved), so
        # that the ratios to the forward run are taken under the same spells of load.
        compiled, compile_s, args_of = {}, {}, {}
        for kind in cfg["kinds"]:
            f, a = _streamed_fn(kind, batch, t_final)
            compiled[kind], lower_s, xla_s = C.lower_and_compile(f, *a)
            compile_s[kind] = lower_s + xla_s  # lowering and compiling, as the table says
            args_of[kind] = a
        # Short rows take more rounds (about budget_s of timing each): their minima are
        # milliseconds, which one busy moment of the machine moves.
        timed, forward_of = _time_in_groups({k: (lambda k=k: compiled[k](*args_of[k])) for k in compiled}, repeats,
                                            repeats, budget_s=cfg["budget_s"])
        for kind in cfg["kinds"]:
            r, fwd = timed[kind], forward_of[kind]
            rows.append({"batch": batch, "t_final": t_final, "steps": round(t_final / C.DT), "kind": kind,
                         "run_s": r["min_s"], "median_s": r["median_s"], "over_forward": r["min_s"] / fwd["min_s"],
                         "median_over_forward": r["median_s"] / fwd["median_s"], "rounds": r["repeats"],
                         "cpu_s": r["cpu_s"], "cpu_over_forward": r["cpu_s"] / fwd["cpu_s"],
                         "compile_s": compile_s[kind], **_memory(compiled[kind])})
            C.say(rows[-1])
        compiled.clear()
    md = ("The tuning loss (`jaxsim.tuning.make_loss`: mean RMSE over a batch of plants, B from 0.025 to 0.4 mm, "
          "metrics streamed by `jaxsim.evaluate`) and its value-and-gradient with respect to the nine log-gains, "
          "float64, dt = 1 ms. reverse, adjoint: the hand-written adjoint (`gradient=\"adjoint\"`, the tuners' "
          "default); + switch times: the same with the mesh switches' saltation term (`switch_times=True`); "
          "reverse / reverse, checkpoint / forward mode: JAX's own derivatives. Every kind of a batch and horizon is "
          "compiled first, then timed in alternation, round after round, in two groups: the forward run with the "
          "adjoint's kinds, then the forward run again with JAX's derivatives; each ratio is over the forward run of "
          "its own group (the forward row is the first group's). run_s: the fastest round (wall); "
          "median_s: the median; rounds: how many (more where a round is short, about 10 s of timing in all); "
          "cpu_s: the fastest round's process CPU time; "
          "over_forward: run time over the forward run's at the same batch and horizon (median_over_forward: the "
          "same of the medians); compile_s: "
          "lowering and compiling the jitted function (wall).\n\n"
          + C.md_table(rows, ["batch", "t_final", "kind", "run_s", "over_forward", "median_over_forward", "rounds",
                              "cpu_s", "cpu_over_forward", "compile_s", "temp_mib"]))
    payload = {"config": cfg, "smoke": args.smoke, "rows": rows}
    path = C.write_results("bench_gradient_streamed", payload, args.out, md)
    md_path = path.with_suffix(".md")  # the header names the script that wrote it
    md_path.write_text(md_path.read_text().replace("benchmarks/bench_gradient_streamed.py",
                                                   "benchmarks/bench_gradient.py --streamed", 1))
    return payload


def main(argv=None) -> dict:
    parser = C.base_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--max-temp-gib", type=float, default=6.0, help="time only configurations below this")
    parser.add_argument("--streamed", action="store_true",
                        help="the tuning loss (jaxsim.evaluate) at batches 16 / 256 / 4096 instead")
    args = parser.parse_args(argv)
    if args.streamed:
        return streamed(args)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    load_start = C.load_average()
    kinds = cfg["kinds"]

    memory = []
    for batch in cfg["memory_batches"]:
        params, gains = C.default_scenario(batch, "float64")
        for t_final in cfg["memory_horizons"]:
            for kind in kinds:
                compiled = jax.jit(_fn(kind, t_final)).lower(params, gains).compile()
                memory.append({"batch": batch, "t_final": t_final, "steps": round(t_final / C.DT), "kind": kind,
                               **_memory(compiled)})
                C.say(memory[-1])

    timing = []
    for batch in cfg["time_batches"]:
        # Every kind compiled first, then the runnable ones timed in alternation.
        params, gains = C.default_scenario(batch, "float64")
        rows, runnable = [], {}
        for kind in kinds:
            compiled = jax.jit(_fn(kind, cfg["t_final"])).lower(params, gains).compile()
            mem = _memory(compiled)
            row = {"batch": batch, "steps": round(cfg["t_final"] / C.DT), "kind": kind,
                   "kernels_per_step": loop_kernels(compiled.as_text()), **mem}
            if mem.get("temp_mib", 0) > args.max_temp_gib * 1024:
                row["note"] = f"not run: {mem['temp_mib'] / 1024:.1f} GiB of temporaries (> {args.max_temp_gib} GiB)"
            else:
                runnable[kind] = lambda c=compiled: c(params, gains)
            rows.append(row)
        timed, forward_of = _time_in_groups(runnable, max(repeats, cfg["fast_repeats"]), repeats)
        for row in rows:
            if row["kind"] in timed:
                row["run_s"] = timed[row["kind"]]["min_s"]
                row["rounds"] = timed[row["kind"]]["repeats"]
                row["over_forward"] = row["run_s"] / forward_of[row["kind"]]["min_s"]
            timing.append(row)
            C.say(row)
        runnable.clear()
    at_largest = {r["kind"]: r.get("over_forward") for r in timing if r["batch"] == cfg["time_batches"][-1]}
    summary = {"batch": cfg["time_batches"][-1], "grad_over_forward": at_largest}
    md = ("Value-and-gradient of the mean RMSE w.r.t. the gains vs the forward run, float64, "
          f"{round(cfg['t_final'] / C.DT)} steps; the kinds of a batch timed in alternation, in two groups (the "
          "forward run with the adjoint, then the forward run again with JAX's reverse modes; each ratio over its own "
          "group's forward run), run_s the fastest of `rounds`. Memory: XLA's buffer assignment (temporaries, arguments, outputs). "
          "kernels_per_step: XLA fusions in the largest loop body (for the gradient, the reverse step), each of "
          "which streams the batch through memory once: on XLA's CPU backend the time per step grows with it.\n\n"
          + C.md_table(timing, ["batch", "kind", "run_s", "over_forward", "rounds", "kernels_per_step", "temp_mib",
                                "total_mib", "note"])
          + "\nMemory against horizon and batch (compiled, not run):\n\n"
          + C.md_table(memory, ["batch", "t_final", "steps", "kind", "temp_mib", "total_mib"]))
    payload = {"config": cfg, "smoke": args.smoke, "load_average_start": load_start, "timing": timing,
               "memory": memory, "summary": summary}
    C.write_results("bench_gradient", payload, args.out, md)
    return payload


if __name__ == "__main__":
    main()
