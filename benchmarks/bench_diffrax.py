"""jaxsim against diffrax: the same vector field, vmapped through ``diffeqsolve``.

Fixed step: diffrax with the classical RK4 tableau (``_diffrax_solve.RK4``), dt = 1 ms,
so both take exactly 20 000 steps of 4 stage evaluations over the default scenario; the
two trajectories agree to round-off (reported). Both return the RMSE per run from the
state every 10 ms; steps/s counts batch x steps per second.

Adaptive: diffrax ``Tsit5`` with ``PIDController`` at several tolerances (atol = rtol /
100), batched the same way (under ``vmap`` the adaptive loop runs until the last run of
the batch is done). Its accuracy is the largest |theta1 error| of the default-gain run
against the tight reference (``_common.tight_reference``: scipy with every switch
event-located), compared with jaxsim's at dt = 1 ms: "matched accuracy" is the cheapest
tolerance whose error is no larger than jaxsim's.

    python benchmarks/bench_diffrax.py            # full sizes (several minutes)
    python benchmarks/bench_diffrax.py --smoke
"""

from __future__ import annotations

import _common as C  # noqa: I001

import jax
import jax.numpy as jnp
import numpy as np

from _diffrax_solve import SOLVER_STAGES, solve_batch, solve_one
from jaxsim import rmse_arrays
from jaxsim import simulate

FULL = dict(t_final=C.T_FINAL, batches=[1, 64, 1024, 4096], adaptive_batch=4096,
            rtols=[1e-3, 1e-4, 1e-5, 1e-6, 1e-8], repeats=3)
SMOKE = dict(t_final=0.3, batches=[2], adaptive_batch=None, rtols=[1e-4], repeats=1)


def _ref_on_grid(t_final: float) -> jnp.ndarray:
    t = np.arange(round(t_final / (C.DT * C.SAVE_EVERY)) + 1) * (C.DT * C.SAVE_EVERY)
    return jnp.asarray(np.where(t < 10.0, 1.0, 0.0))


def diffrax_forward(t_final: float, **solver_kw):
    ref = _ref_on_grid(t_final)

    def f(params, gains):
        theta1, steps = solve_batch(params, gains, t_final=t_final, save_dt=C.DT * C.SAVE_EVERY, **solver_kw)
        return rmse_arrays(theta1, ref), steps

    return f


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    load_start = C.load_average()
    t_final = cfg["t_final"]
    n_steps = round(t_final / C.DT)

    # Agreement of the fixed-step solve with jaxsim (default gains).
    p1, g1 = C.default_scenario(1, "float64")
    th_dx, _ = jax.jit(lambda p, g: solve_one(p, g, t_final=t_final, save_dt=C.DT * C.SAVE_EVERY))(p1, g1)
    th_jx = simulate(p1, g1, t_final=t_final, dt=C.DT, save_every=C.SAVE_EVERY).x[:, 0]
    agreement = float(jnp.max(jnp.abs(th_dx - th_jx)))
    C.say(f"fixed-step RK4: max |theta1_diffrax - theta1_jaxsim| = {agreement:.2e} rad")

    fixed = []
    for batch in cfg["batches"]:
        params, gains = C.default_scenario(batch, "float64")
        r_dx = C.compile_and_time(diffrax_forward(t_final, solver="RK4", dt=C.DT), params, gains, repeats=repeats)
        r_jx = C.compile_and_time(C.forward_fn(t_final=t_final), params, gains, repeats=repeats)
        row = {"batch": batch, "steps": n_steps, "diffrax_compile_s": r_dx["compile_s"], "diffrax_run_s": r_dx["min_s"],
               "jaxsim_compile_s": r_jx["compile_s"], "jaxsim_run_s": r_jx["min_s"],
               "diffrax_steps_per_s": batch * n_steps / r_dx["min_s"],
               "jaxsim_steps_per_s": batch * n_steps / r_jx["min_s"], "jaxsim_over_diffrax": r_dx["min_s"] / r_jx["min_s"]}
        fixed.append(row)
        C.say(f"fixed RK4 batch {batch}: diffrax {row['diffrax_steps_per_s'] / 1e6:.2f} M steps/s, jaxsim "
              f"{row['jaxsim_steps_per_s'] / 1e6:.2f} M steps/s ({row['jaxsim_over_diffrax']:.2f}x)")

    # Adaptive at matched accuracy.
    ref1 = C.tight_reference(p1, g1, t_final)
    err_jx = C.max_error(th_jx, ref1)
    batch = cfg["adaptive_batch"]  # None (smoke): errors only, no batched adaptive timing
    params, gains = C.default_scenario(batch or 1, "float64")
    same = [row for row in fixed if row["batch"] == batch] if batch else [{"jaxsim_run_s": float("nan")}]
    if same:  # jaxsim was timed at this batch above
        r_jx = {"min_s": same[0]["jaxsim_run_s"]}
    else:
        r_jx = C.compile_and_time(C.forward_fn(t_final=t_final), params, gains, repeats=repeats)
    adaptive = []
    for rtol in cfg["rtols"]:
        kw = dict(solver="Tsit5", dt=None, rtol=rtol, atol=rtol * 1e-2)
        th, steps1 = jax.jit(lambda p, g: solve_one(p, g, t_final=t_final, save_dt=C.DT * C.SAVE_EVERY, **kw))(p1, g1)
        err = C.max_error(th, ref1)
        row = {"solver": "Tsit5", "rtol": rtol, "atol": rtol * 1e-2, "max_theta1_error_rad": err,
               "steps_default_run": int(steps1), "batch": batch}
        if batch:
            r = C.compile_and_time(diffrax_forward(t_final, **kw), params, gains, repeats=max(1, repeats - 1))
            row.update(steps_batch_max=int(np.asarray(r["compiled"](params, gains)[1]).max()), run_s=r["min_s"],
                       s_per_sim=r["min_s"] / batch, jaxsim_speedup=r["min_s"] / r_jx["min_s"])
        adaptive.append(row)
        C.say(f"Tsit5 rtol {rtol:g}: error {err:.2e} rad, {int(steps1)} steps"
              + (f", batch {batch} in {row['run_s']:.3f} s -> jaxsim {row['jaxsim_speedup']:.2f}x faster" if batch else ""))
    matched = [a for a in adaptive if a["max_theta1_error_rad"] <= err_jx and "run_s" in a]
    best = min(matched, key=lambda a: a["run_s"]) if matched else None
    summary = {
        "fixed_step_ratio_at_largest_batch": fixed[-1]["jaxsim_over_diffrax"],
        "fixed_step_batch": fixed[-1]["batch"],
        "jaxsim_error_dt_1ms_rad": err_jx,
        "jaxsim_run_s_adaptive_batch": r_jx["min_s"],
        "matched_adaptive": best,
        "matched_ratio": best["jaxsim_speedup"] if best else None,
    }
    md = (f"Fixed step (RK4 tableau, dt = 1 ms, {n_steps} steps, both sides 4 stages/step), float64, "
          f"forward + RMSE:\n\n"
          + C.md_table(fixed, ["batch", "diffrax_compile_s", "jaxsim_compile_s", "diffrax_run_s", "jaxsim_run_s",
                               "diffrax_steps_per_s", "jaxsim_steps_per_s", "jaxsim_over_diffrax"])
          + f"\nTrajectories agree: max |theta1_diffrax - theta1_jaxsim| = {agreement:.2e} rad.\n\n"
          f"Adaptive Tsit5 ({SOLVER_STAGES['Tsit5']} stages/step) + PIDController, batch {batch}; jaxsim "
          f"(RK4, dt = 1 ms) error {err_jx:.2e} rad, batch run {r_jx['min_s']:.4g} s:\n\n"
          + C.md_table(adaptive, ["rtol", "max_theta1_error_rad", "steps_default_run", "steps_batch_max", "run_s",
                                  "s_per_sim", "jaxsim_speedup"])
          + ("\nAt matched accuracy (cheapest tolerance with error <= jaxsim's): "
             f"rtol {best['rtol']:g}, jaxsim {best['jaxsim_speedup']:.2f}x faster.\n" if best else
             "\nNo tolerance tried reached jaxsim's error.\n"))
    payload = {"config": cfg, "smoke": args.smoke, "load_average_start": load_start, "agreement_rad": agreement,
               "fixed": fixed, "adaptive": adaptive, "summary": summary}
    C.write_results("bench_diffrax", payload, args.out, md)
    return payload


if __name__ == "__main__":
    main()
