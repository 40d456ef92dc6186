"""jaxsim against a compiled scalar loop: the same fixed-step RK4 closed loop in numba.

``_numba_loop.simulate_numba`` runs one trajectory at a time on one thread with every
state component in a register and only the active branch of the switches evaluated: the
fastest straightforward CPU code for this model. Both sides integrate the default scenario
(20 s, dt = 1 ms, 20 000 RK4 steps, state kept every 10 ms) for the same gain sweep; the
numba loop runs the batch one trajectory after another. Reported: steps per second
(batch x steps / s) for both, their ratio, and the largest difference between the two
trajectories (they implement the same arithmetic, so it is round-off).

    python benchmarks/bench_numba.py            # full sizes (about a minute)
    python benchmarks/bench_numba.py --smoke
"""

from __future__ import annotations

import time

import _common as C  # noqa: I001

import numpy as np

from _numba_loop import simulate_numba
from jaxsim import simulate

FULL = dict(t_final=C.T_FINAL, numba_runs=64, jax_batches=[1, 1024, 4096, 8192], repeats=3)
SMOKE = dict(t_final=0.02, numba_runs=2, jax_batches=[2], repeats=1)


def numba_batch(params, gains, n_runs: int, ref_steps: np.ndarray) -> np.ndarray:
    pv = C.param_vector(params)
    out = []
    for j in range(n_runs):
        zs, _ = simulate_numba(pv, C.gain_vector(C.gains_row(gains, j)), ref_steps, C.DT, save_every=C.SAVE_EVERY)
        out.append(zs)
    return np.stack(out)


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    load_start = C.load_average()
    n_steps = round(cfg["t_final"] / C.DT)
    ref_steps = C.paper_reference_steps(n_steps, C.DT)

    # numba: compile (first call), then time n_runs trajectories one after another.
    n_runs = cfg["numba_runs"]
    params, gains = C.default_scenario(n_runs, "float64")
    t0 = time.perf_counter()
    numba_batch(params, gains, 1, ref_steps)
    numba_compile = time.perf_counter() - t0
    t_nb = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        zs_nb = numba_batch(params, gains, n_runs, ref_steps)
        t_nb.append(time.perf_counter() - t0)
    numba_steps_per_s = n_runs * n_steps / min(t_nb)
    C.say(f"numba: {numba_steps_per_s / 1e6:.2f} M steps/s ({min(t_nb) / n_runs * 1e9 / n_steps:.1f} ns/step), "
          f"compile {numba_compile:.2f} s")

    # Agreement: the same runs through jaxsim.
    traj = simulate(params, gains, t_final=cfg["t_final"], dt=C.DT, save_every=C.SAVE_EVERY)
    zs_jx = np.concatenate([np.asarray(traj.x), np.asarray(traj.controller_state)], axis=-1)
    diff = np.abs(zs_nb - zs_jx)
    scale = np.maximum(np.max(np.abs(zs_jx), axis=(0, 1)), 1e-300)
    agreement = {"max_abs_theta1_rad": float(diff[..., 0].max()),
                 "max_abs_per_component": diff.max(axis=(0, 1)).tolist(),
                 "max_rel_to_component_scale": float((diff.max(axis=(0, 1)) / scale).max())}
    C.say(f"agreement numba vs jaxsim: max |d theta1| = {agreement['max_abs_theta1_rad']:.2e} rad, "
          f"max relative (per component scale) {agreement['max_rel_to_component_scale']:.2e}")

    rows = [{"impl": "numba (1 thread, scalar)", "batch": n_runs, "run_s": min(t_nb), "steps_per_s": numba_steps_per_s,
             "ratio_to_numba": 1.0}]
    for batch in cfg["jax_batches"]:
        params_b, gains_b = C.default_scenario(batch, "float64")
        r = C.compile_and_time(C.forward_fn(t_final=cfg["t_final"]), params_b, gains_b, repeats=repeats)
        sps = batch * n_steps / r["min_s"]
        rows.append({"impl": "jaxsim (float64)", "batch": batch, "run_s": r["min_s"], "steps_per_s": sps,
                     "ratio_to_numba": sps / numba_steps_per_s, "cpu_over_wall": r["cpu_s"] / r["min_s"]})
        C.say(f"jaxsim batch {batch}: {sps / 1e6:.2f} M steps/s = {sps / numba_steps_per_s:.2f}x numba")
    md = (f"Default scenario, {n_steps} RK4 steps, state every 10 ms. numba: one trajectory at a time, "
          f"{n_runs} runs in sequence, compile {numba_compile:.2f} s. jaxsim: forward run + RMSE, batched.\n\n"
          + C.md_table(rows, ["impl", "batch", "run_s", "steps_per_s", "ratio_to_numba", "cpu_over_wall"])
          + f"\nAgreement over {n_runs} runs: max |theta1_numba - theta1_jaxsim| = "
            f"{agreement['max_abs_theta1_rad']:.2e} rad; largest difference relative to each state "
            f"component's range: {agreement['max_rel_to_component_scale']:.2e}.\n")
    payload = {"config": cfg, "smoke": args.smoke, "load_average_start": load_start, "steps": n_steps,
               "numba_compile_s": numba_compile, "numba_times_s": t_nb, "rows": rows, "agreement": agreement}
    C.write_results("bench_numba", payload, args.out, md)
    return payload


if __name__ == "__main__":
    main()
