"""Gain tuning study: every tuner of jaxsim.tuning against CPU time on held-out plants, with
the margin constraint; gradient accuracy through mode switches and saturation; memory of
the reverse-mode gradient; determinism of the tuned gains across threading.

    python studies/tune_gains.py            # the tuning part (~12 min on 2 shared CPU cores)
    python studies/tune_gains.py all        # all four parts
    python studies/tune_gains.py --help

Four parts, each writing Markdown / CSV tables (and one figure) to the output folder
(default results/tuning/; see docs/tuning.md for what each shows):

* ``tune``: robust tuning of the nine switched-PID gains for the expected RMSE over
  backlash sizes B ~ LogUniform(BACKLASH_RANGE) (training sample), from
  ``Gains.default()``, with the robustness constraint (every mode loop: phase margin
  >= 30 deg, peak sensitivity <= 2, as a quadratic penalty). Adam, L-BFGS and
  Levenberg-Marquardt get a budget of process CPU seconds, Nelder-Mead five times it,
  random search and CMA-ES twice it. The best-so-far gains of every tuner along its CPU
  time are evaluated on the held-out plants (convergence.png, curves.csv), and at equal
  compute (comparison.md); held-out step metrics, linearised margins and closed-loop
  poles of the final gains (``jaxsim.loop_margins``).
* ``gradients``: the gradient of the RMSE through hard and smoothed mode switches, with
  the clamp and with the back-calculation anti-windup, against finite differences, both
  of the simulator's own loss (a step-size scan) and of the event-located scipy
  integrator ``jaxsim.scipy_sim`` (the continuous-time truth).
* ``memory``: compiled temporary memory and run time of the value-and-gradient for a
  batch of 64 plants over the 20 s horizon: reverse mode with and without
  checkpointing, and forward mode.
* ``determinism``: one tuner for a fixed number of iterations in two fresh processes,
  XLA's default threading and a single thread; the tuned gains compared.

Everything runs in float64 unless ``--float32`` is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
import time

import numpy as np

import jaxsim
from jaxsim.tuning import make_gain_map, make_loss, per_plant_loss, tune, tune_gradient_free, value_and_grad_fn

# Backlash distribution of the robust tuning: log-uniform over a factor 16 around the
# preset's 1e-4 m (docs/model.md: an assumption; 0.025 to 0.4 rad at the motor).
BACKLASH_RANGE = (2.5e-5, 4e-4)  # m
TRAIN_SEED, TEST_SEED = 0, 1
# Period [s] of the sampled (zero-order-hold) controller of the held-out robustness check.
SAMPLED_PERIOD = 5e-3
DEFAULT_OUT = os.path.join("results", "tuning")
METHODS = ("adam", "lbfgs", "levenberg-marquardt", "nelder-mead", "random", "cma-es")
GRADIENT_METHODS = ("adam", "lbfgs", "levenberg-marquardt")
LABELS = {"adam": "Adam (reverse mode)", "lbfgs": "L-BFGS (zoom line search)",
          "levenberg-marquardt": "Levenberg-Marquardt (forward-mode Jacobian)", "nelder-mead": "Nelder-Mead",
          "random": "random search", "cma-es": "CMA-ES (pycma)"}
# Margin tolerance of the "meets the constraint" verdict: the penalty is quadratic, so a
# tuned loop may sit a hair past the bound.
PM_TOL, MS_TOL = 0.5, 0.02


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("part", nargs="?", default="tune",
                        choices=("tune", "gradients", "memory", "determinism", "all"),
                        help="which part of the study to run (default: tune)")
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT}; --quick: out/tuning_quick)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS,
                        help="tuners to compare (default: all six)")
    parser.add_argument("--budget", type=float, default=30.0,
                        help="process CPU seconds of each gradient tuner (default 30)")
    parser.add_argument("--nm-factor", type=float, default=5.0,
                        help="Nelder-Mead's budget in units of --budget (default 5)")
    parser.add_argument("--gf-factor", type=float, default=2.0,
                        help="random search's and CMA-ES's budget in units of --budget (default 2)")
    parser.add_argument("--lr", type=float, default=0.1, help="Adam learning rate on log-gains (default 0.1)")
    parser.add_argument("--margin-weight", type=float, default=1.0,
                        help="weight of the margin penalty [rad/deg^2] (default 1: a near-hard wall; 0: unconstrained)")
    parser.add_argument("--min-pm", type=float, default=30.0, help="phase margin bound [deg] (default 30)")
    parser.add_argument("--max-ms", type=float, default=2.0, help="peak sensitivity bound (default 2)")
    parser.add_argument("--n-train", type=int, default=16, help="training plants (default 16)")
    parser.add_argument("--n-test", type=int, default=128, help="held-out plants (default 128)")
    parser.add_argument("--t-final", type=float, default=20.0, help="horizon [s] (default 20, paper reference)")
    parser.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    parser.add_argument("--mask", default="all", help="free gains: all, drive, anti_drive, or e.g. kp0,kd0")
    parser.add_argument("--temperature", type=float, default=None,
                        help="mode_temperature [rad] for training (default: hard switch)")
    parser.add_argument("--det-method", default="lbfgs", choices=METHODS,
                        help="tuner of the determinism check (default lbfgs, the best gradient tuner of the study)")
    parser.add_argument("--det-steps", type=int, default=8, help="its fixed number of iterations (default 8)")
    parser.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    parser.add_argument("--quick", action="store_true", help="tiny smoke-test configuration (seconds)")


def run(args: argparse.Namespace) -> int:
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    if args.quick:
        args.budget, args.n_train, args.n_test, args.t_final = min(args.budget, 1.0), 2, 4, min(args.t_final, 1.0)
        args.det_steps = min(args.det_steps, 2)
        if args.out == DEFAULT_OUT:  # never overwrite the committed results with a smoke test
            args.out = os.path.join("out", "tuning_quick")
    os.makedirs(args.out, exist_ok=True)
    parts = ("tune", "gradients", "memory", "determinism") if args.part == "all" else (args.part,)
    for part in parts:
        {"tune": tuning_study, "gradients": gradient_study, "memory": memory_study,
         "determinism": determinism_study}[part](args)
    return 0


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def backlash_sample(n: int, seed: int, dtype=None):
    """(n,) backlash sizes B [m], log-uniform on ``BACKLASH_RANGE``."""
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    lo, hi = np.log(BACKLASH_RANGE[0]), np.log(BACKLASH_RANGE[1])
    return jnp.asarray(np.exp(rng.uniform(lo, hi, n)), dtype=dtype)


def _dtype_name(dtype) -> str:
    return np.dtype(dtype).name


def _timeit(fn, repeats=3, clock=time.perf_counter):
    """Median time [s] of ``fn()`` (already compiled), blocking on its result.

    ``clock=time.process_time`` counts the CPU time of this process (all its threads),
    which other users of a shared machine disturb less than the wall clock.
    """
    import jax

    times = []
    for _ in range(repeats):
        t0 = clock()
        jax.block_until_ready(fn())
        times.append(clock() - t0)
    return statistics.median(times)


def _write(path, text):
    with open(path, "w") as f:
        f.write(text)
    print(f"wrote {path}")


def _md_table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _gain_cells(g) -> list[str]:
    m = np.stack([np.asarray(g.kp), np.asarray(g.ki), np.asarray(g.kd)])
    return [f"{m[i, j]:.5g}" for i in range(3) for j in range(3)]


GAIN_COLUMNS = [f"{n}{k}" for n in ("kp", "ki", "kd") for k in range(3)]


def held_out_metrics(params, gains, reference, *, t_final, dt, sampled_period=None):
    """Held-out metrics of one gain set over a batch of plants (numpy dict).

    With ``sampled_period`` [s], also the RMSE under a zero-order-hold controller of that
    period.
    """
    import jax
    import jax.numpy as jnp

    from jaxsim import count_switches, cvar, segment_stepinfo, simulate

    traj = simulate(params, gains, reference, t_final=t_final, dt=dt)
    terms = per_plant_loss(traj)
    rmse = np.asarray(terms.rmse)
    bad = np.asarray(traj.diverged)
    starts = (0.0, float(reference.times[1])) if t_final > float(reference.times[1]) else (0.0,)
    y = jnp.where(traj.diverged[:, None], jnp.nan, traj.x[..., 0])
    info = jax.vmap(lambda yy: segment_stepinfo(traj.t, yy, traj.ref, starts))(y)
    # Residual error over the last 10 % of the run: a limit cycle (e.g. the gear chattering
    # across the backlash) shows here, a slow convergence too.
    tail = int(0.9 * (traj.t.shape[0] - 1))
    final_err = np.max(np.abs(np.asarray(traj.x[:, tail:, 0] - traj.ref[tail:])), axis=-1)
    out = dict(
        rmse=rmse,
        rmse_mean=float(np.mean(rmse[~bad])) if (~bad).any() else math.nan,
        rmse_std=float(np.std(rmse[~bad])) if (~bad).any() else math.nan,
        rmse_max=float(np.max(rmse)),
        rmse_cvar20=float(cvar(rmse, 0.8)),
        n_diverged=int(bad.sum()),
        final_err_max=float(np.nanmax(final_err)),
        switches_mean=float(np.mean(np.asarray(count_switches(traj.mode)))),
    )
    if sampled_period is not None:
        # The same plants under a sampled (zero-order-hold) controller: a delay the
        # tuning never saw, as a robustness check.
        ts = simulate(params, gains, reference, t_final=t_final, dt=dt, controller_period=sampled_period)
        r = np.asarray(per_plant_loss(ts).rmse)
        ok = ~np.asarray(ts.diverged)
        out["sampled_rmse_mean"] = float(np.mean(r[ok])) if ok.any() else math.nan
        out["sampled_diverged"] = int((~ok).sum())
    for name in ("rise_time", "settling_time", "overshoot"):
        v = np.asarray(getattr(info, name))  # (n, S)
        for s in range(v.shape[1]):
            col = v[:, s]
            out[f"{name}_{s}"] = float(np.nanmean(col)) if np.isfinite(col).any() else math.nan
            out[f"{name}_{s}_unsettled"] = int(np.sum(~np.isfinite(col)))
    return out


def linear_margins(params, gains):
    """Linearised margins of the three mode loops at the upright equilibrium (numpy dict)."""
    from jaxsim import PID, closed_loop_poles, loop_margins, mode_plant

    rows = []
    for k in range(3):
        plant = mode_plant(params, k)
        g = PID.from_gains(gains, k)
        m = loop_margins(plant, g)
        poles, _ = closed_loop_poles(plant, g)
        gm = [float(x) for x in np.asarray(m.gain_margins)]
        rows.append(dict(mode=k, crossover=float(m.crossover), phase_margin=float(m.phase_margin),
                         gain_margins=gm, sensitivity_peak=float(m.sensitivity_peak),
                         max_real_pole=float(np.max(np.real(poles))), stable=bool(np.max(np.real(poles)) < 0)))
    return rows


# --------------------------------------------------------------------------------------
# Part 1: tuning
# --------------------------------------------------------------------------------------


def _budgets(args):
    """CPU-second budget of each method: the gradient methods get --budget, Nelder-Mead
    --nm-factor times it, random search and CMA-ES --gf-factor times it."""
    out = {}
    for m in args.methods:
        f = 1.0 if m in GRADIENT_METHODS else (args.nm_factor if m == "nelder-mead" else args.gf_factor)
        out[m] = args.budget * f
    return out


def run_method(method, train, g0, ref, *, budget, args, sim, margin, steps=None):
    """One tuner on the training batch, stopped by a process-CPU budget [s] (or ``steps``)."""
    from jaxsim.tuning import tune_lbfgs, tune_levenberg_marquardt

    n = 10**6 if steps is None else steps
    budget = None if steps is not None else budget
    common = dict(mask=args.mask, max_time=budget, **margin)
    if method == "adam":
        return tune(train, g0, ref, steps=n, learning_rate=args.lr, gradient="reverse", **common, **sim)
    if method == "lbfgs":
        return tune_lbfgs(train, g0, ref, steps=n, **common, **sim)
    if method == "levenberg-marquardt":
        # The residuals on a 10 ms grid (save_every=10): the Jacobian's tangents are stored
        # trajectories; forward mode needs no checkpointing.
        lm_sim = {k: v for k, v in sim.items() if k != "checkpoint"}
        return tune_levenberg_marquardt(train, g0, ref, steps=n, save_every=10, **common, **lm_sim)
    return tune_gradient_free(train, g0, ref, max_evals=n, method=method, seed=0, **common, **sim)


def tuning_study(args) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxsim import Gains, Params, paper_reference, simulate
    from jaxsim.tuning import margin_plants, mode_margins

    t_start = time.perf_counter()
    base = Params.default()
    dtype = base.m.dtype
    ref = paper_reference(dtype=dtype)
    train = dataclasses.replace(base, B=backlash_sample(args.n_train, TRAIN_SEED, dtype))
    test = dataclasses.replace(base, B=backlash_sample(args.n_test, TEST_SEED, dtype))
    g0 = Gains.default(dtype)
    sim = dict(t_final=args.t_final, dt=args.dt, checkpoint=True)
    if args.temperature is not None:
        sim["mode_temperature"] = args.temperature
    margin = dict(margin_weight=args.margin_weight, min_phase_margin=args.min_pm, max_sensitivity=args.max_ms)
    budgets = _budgets(args)
    print(f"tuning study: {args.n_train} training / {args.n_test} held-out plants, B ~ LogUniform"
          f"[{BACKLASH_RANGE[0]:g}, {BACKLASH_RANGE[1]:g}] m, paper reference, {args.t_final:g} s, RK4 dt = "
          f"{args.dt:g} s, {_dtype_name(dtype)}, loss = mean RMSE + {args.margin_weight:g} x margin penalty "
          f"(PM >= {args.min_pm:g} deg, Ms <= {args.max_ms:g}); CPU budgets {budgets}", flush=True)

    # Held-out evaluation: mean RMSE over the test plants, one compiled forward run per gain set.
    @jax.jit
    def held_out(kp, ki, kd):
        traj = simulate(test, dataclasses.replace(g0, kp=kp, ki=ki, kd=kd), ref, t_final=args.t_final, dt=args.dt)
        rm = per_plant_loss(traj, horizon=args.t_final).rmse
        return jnp.mean(jnp.where(traj.diverged, jnp.nan, rm)), jnp.sum(traj.diverged)

    plants = margin_plants(train)
    margins_c = jax.jit(mode_margins)

    results = {}
    for m in args.methods:
        t0 = time.perf_counter()
        print(f"  {LABELS[m]}: {budgets[m]:g} s of CPU", flush=True)
        results[m] = run_method(m, train, g0, ref, budget=budgets[m], args=args, sim=sim, margin=margin)
        h = results[m].history
        print(f"    {len(h.loss)} rows, {int(h.n_simulations[-1])} runs, cpu {h.cpu_time[-1]:.1f} s, wall "
              f"{time.perf_counter() - t0:.0f} s (compile {results[m].compile_time:.1f} s); train loss "
              f"{h.loss[0]:.5f} -> {results[m].loss:.5f} ({results[m].stop_reason})", flush=True)

    # Best-so-far gains of each method on a grid of CPU times; their held-out RMSE and margins.
    top = max(budgets.values())
    grid = np.unique(np.concatenate([np.geomspace(top / 200, top, 16), [args.budget * f for f in (0.25, 0.5, 1, 2, 5)]]))
    cache, curves = {}, {}

    def point(m, row):
        key = (m, row)
        if key not in cache:
            g = results[m].history.gains
            kp, ki, kd = (jnp.asarray(np.asarray(getattr(g, n))[row]) for n in ("kp", "ki", "kd"))
            rm, nd = held_out(kp, ki, kd)
            mm = margins_c(plants, dataclasses.replace(g0, kp=kp, ki=ki, kd=kd))
            pm, ms = np.asarray(mm.phase_margin), np.asarray(mm.sensitivity_peak)
            cache[key] = dict(held_out=float(rm), n_diverged=int(nd), pm_min=float(np.min(pm)),
                              ms_max=float(np.max(ms)), train=float(results[m].history.loss[row]),
                              meets=bool(np.min(pm) >= args.min_pm - PM_TOL and np.max(ms) <= args.max_ms + MS_TOL))
        return cache[key]

    def best_row(m, cpu):
        h = results[m].history
        ok = np.flatnonzero((h.cpu_time <= cpu) & np.isfinite(h.loss))
        if ok.size == 0:
            return None
        return int(ok[np.argmin(h.loss[ok])])

    for m in args.methods:
        h = results[m].history
        pts = []
        for c in grid:
            if c > h.cpu_time[-1] * 1.0001 and c > budgets[m] * 1.0001:
                break
            r = best_row(m, c)
            if r is not None:
                pts.append(dict(cpu=float(c), row=r, **point(m, r)))
        curves[m] = pts
    print(f"  held-out curves: {len(cache)} gain sets evaluated", flush=True)

    # Equal compute: every method's best at the gradient budget; Nelder-Mead also at 2x and 5x.
    table = []
    for m in args.methods:
        factors = (1.0,) + ((2.0, args.nm_factor) if m == "nelder-mead" else ())
        for f in factors:
            c = args.budget * f
            if c > budgets[m] * 1.0001:
                continue
            r = best_row(m, c)
            h = results[m].history
            used = np.flatnonzero(h.cpu_time <= c)
            table.append(dict(method=m, factor=f, cpu=c, row=r, n_sim=int(h.n_simulations[used[-1]]),
                              **point(m, r)))

    print("  held-out step metrics of the final gains ...", flush=True)
    ts = SAMPLED_PERIOD if round(SAMPLED_PERIOD / args.dt) * args.dt == SAMPLED_PERIOD else None
    kw = dict(t_final=args.t_final, dt=args.dt, sampled_period=ts)
    evals = {"default gains": held_out_metrics(test, g0, ref, **kw)}
    for m, r in results.items():
        evals[m] = held_out_metrics(test, r.gains, ref, **kw)
    lin = {"default gains": linear_margins(base, g0)}
    lin.update({m: linear_margins(base, r.gains) for m, r in results.items()})

    verdict = _verdict(args, table, budgets)
    _write_tuning_outputs(args, dtype, budgets, results, table, curves, evals, lin, g0, verdict)
    if not args.quick:
        _plot_convergence(args, results, curves, budgets)
    print(f"tuning study done in {time.perf_counter() - t_start:.0f} s")
    return dict(results=results, evals=evals, margins=lin, table=table, curves=curves, verdict=verdict)


def _verdict(args, table, budgets):
    """Does the best gradient method, at its budget and meeting the margins, reach a held-out
    RMSE at least as low as Nelder-Mead's best up to nm_factor x that budget?"""
    grad = [r for r in table if r["method"] in GRADIENT_METHODS and r["meets"]]
    nm = [r for r in table if r["method"] == "nelder-mead"]
    if not grad or not nm:
        return None
    g = min(grad, key=lambda r: r["held_out"])
    n = min(nm, key=lambda r: r["held_out"])
    nm_meets = [r for r in nm if r["meets"]]
    n_ok = min(nm_meets, key=lambda r: r["held_out"]) if nm_meets else None
    return dict(best_gradient=g, best_nm=n, best_nm_meeting=n_ok, wins=g["held_out"] <= n["held_out"])


def _write_tuning_outputs(args, dtype, budgets, results, table, curves, evals, lin, g0, verdict):
    cfg = (f"{args.n_train} training plants (seed {TRAIN_SEED}), {args.n_test} held-out plants (seed {TEST_SEED}), "
           f"B ~ LogUniform[{BACKLASH_RANGE[0]:g}, {BACKLASH_RANGE[1]:g}] m, other parameters at the preset; "
           f"paper reference (1 rad, 0 rad from 10 s), {args.t_final:g} s, RK4 dt = {args.dt:g} s, "
           f"{_dtype_name(dtype)}; training loss = mean of the per-plant RMSE + {args.margin_weight:g} rad/deg^2 x "
           f"margin penalty (every mode loop, linearised on the training batch's nominal plant: phase margin >= "
           f"{args.min_pm:g} deg, peak sensitivity Ms <= {args.max_ms:g}); free gains: {args.mask}; log-gain "
           f"parameterisation; "
           f"{'hard mode switch' if args.temperature is None else f'mode_temperature = {args.temperature:g} rad'}; "
           "clamp anti-windup.")
    lines = ["# Gain tuning: every tuner against CPU time, on held-out plants\n\n", cfg + "\n\n"]
    lines.append("Budgets (process CPU seconds after compiling, all threads; each tuner stops at the first check "
                 "past its budget): " + "; ".join(f"{LABELS[m]} {b:g} s" for m, b in budgets.items())
                 + ". Adam: learning rate " + f"{args.lr:g}" + " on the log-gains. L-BFGS: memory 10, zoom line "
                 "search (strong Wolfe). Levenberg-Marquardt: residuals on a 10 ms grid, Jacobian by forward mode "
                 "(9 tangents). Nelder-Mead: scipy, adaptive, initial simplex 0.1. Random search: Gaussian "
                 "proposals, sigma 0.1. CMA-ES: pycma, sigma0 0.1, default population 4 + 3 ln 9 = 10. Seeds 0.\n\n")
    rows = []
    for m, r in results.items():
        h = r.history
        rows.append([LABELS[m], f"{r.compile_time:.1f}", f"{r.info['forward_time']:.3f}", len(h.loss),
                     int(h.n_simulations[-1]), f"{h.cpu_time[-1]:.1f}", f"{h.wall_time[-1]:.1f}",
                     f"{h.loss[0]:.5f}", f"{r.loss:.5f}", r.stop_reason])
    lines.append(_md_table(["tuner", "compile [s]", "one forward run [s CPU]", "rows", "batch runs", "CPU [s]",
                            "wall [s]", "initial train loss", "best train loss", "stopped by"], rows))
    lines.append("\n## At equal compute\n\nThe gains with the lowest training loss found within the CPU budget; "
                 "held-out mean RMSE over the held-out plants; margins of the three mode loops (smallest PM, "
                 f"largest Ms); 'meets' = PM >= {args.min_pm - PM_TOL:g} deg and Ms <= {args.max_ms + MS_TOL:g} "
                 "(the constraint, to the tolerance of its quadratic penalty).\n\n")
    trows = [[LABELS[r["method"]], f"{r['cpu']:g} ({r['factor']:g}x)", r["n_sim"], f"{r['train']:.5f}",
              f"{r['held_out']:.5f}", f"{r['pm_min']:.1f}", f"{r['ms_max']:.2f}", "yes" if r["meets"] else "NO",
              r["n_diverged"]] for r in table]
    lines.append(_md_table(["tuner", "CPU budget [s]", "batch runs", "train loss [rad]",
                            "held-out mean RMSE [rad]", "min PM [deg]", "max Ms [-]", "meets", "diverged"], trows))
    if verdict:
        g, n = verdict["best_gradient"], verdict["best_nm"]
        lines.append(f"\nBest gradient tuner meeting the margins: {LABELS[g['method']]}, {g['held_out']:.5f} rad "
                     f"held out at {g['cpu']:g} s. Nelder-Mead's best up to {args.nm_factor:g}x that budget: "
                     f"{n['held_out']:.5f} rad at {n['cpu']:g} s (PM {n['pm_min']:.1f} deg, Ms {n['ms_max']:.2f}). "
                     f"Target (gradient <= Nelder-Mead): {'met' if verdict['wins'] else 'NOT met'}.\n")
    lines.append("\n## Held-out curves\n\nBest-so-far gains of each tuner at each CPU time (the points of "
                 "convergence.png).\n\n")
    crow = [[LABELS[m], f"{p['cpu']:.3g}", p["row"], f"{p['train']:.5f}", f"{p['held_out']:.5f}",
             f"{p['pm_min']:.1f}", f"{p['ms_max']:.2f}"] for m, pts in curves.items() for p in pts]
    lines.append(_md_table(["tuner", "CPU [s]", "history row", "train loss", "held-out mean RMSE", "min PM",
                            "max Ms"], crow))
    header = ["gains", "held-out mean RMSE [rad]", "std", "CVaR20 [rad]", "max [rad]", "diverged",
              "rise 0-10 s [s]", "settling 0-10 s [s]", "overshoot 0-10 s [%]", "settling 10-20 s [s]",
              "overshoot 10-20 s [%]", "unsettled (seg 1 / 2)", "mode switches", "max abs e, last 10 % [rad]",
              f"mean RMSE, {SAMPLED_PERIOD * 1e3:g} ms ZOH [rad] (diverged)"]
    rows = []
    for name, e in evals.items():
        rows.append([LABELS.get(name, name), f"{e['rmse_mean']:.5f}", f"{e['rmse_std']:.5f}",
                     f"{e['rmse_cvar20']:.5f}", f"{e['rmse_max']:.5f}", e["n_diverged"],
                     f"{e.get('rise_time_0', math.nan):.4g}", f"{e.get('settling_time_0', math.nan):.4g}",
                     f"{e.get('overshoot_0', math.nan):.3g}", f"{e.get('settling_time_1', math.nan):.4g}",
                     f"{e.get('overshoot_1', math.nan):.3g}",
                     f"{e.get('settling_time_0_unsettled', 0)} / {e.get('settling_time_1_unsettled', 0)}",
                     f"{e['switches_mean']:.1f}", f"{e['final_err_max']:.2e}",
                     f"{e.get('sampled_rmse_mean', math.nan):.5f} ({e.get('sampled_diverged', '-')})"])
    lines.append("\n## Final gains of each tuner (its full budget), held out\n\n" + _md_table(header, rows))
    lines.append("\nStep metrics: MATLAB stepinfo definitions per reference segment (yinit = output at the segment "
                 "start, yfinal = the segment's reference), averaged over the held-out plants that settle; "
                 "'unsettled' counts plants outside the 2 % band at the segment's end. Mode switches: mean number "
                 "of contact-mode changes per run (saved samples). Last column: the held-out plants again with "
                 f"a sampled controller (zero-order hold, Ts = {SAMPLED_PERIOD * 1e3:g} ms), a delay not seen in "
                 "training.\n")
    lines.append("\n## Tuned gains\n\n")
    lines.append(_md_table(["gains"] + GAIN_COLUMNS, [["default gains"] + _gain_cells(g0)]
                           + [[LABELS[k]] + _gain_cells(r.gains) for k, r in results.items()]))
    lines.append("\n## Linearised loops at the upright equilibrium (preset, B = 1e-4 m)\n\n"
                 "Mode 0 / 2: V_d -> theta1 in contact; mode 1: V_a -> theta1 in the gap (jaxsim.mode_plant); "
                 "margins and closed-loop poles from jaxsim.loop_margins and jaxsim.closed_loop_poles (controller "
                 "states included).\n\n")
    mrows = []
    for name, ms in lin.items():
        for mm in ms:
            gm = ", ".join(f"{x:.3g}" for x in mm["gain_margins"]) or "none"
            mrows.append([LABELS.get(name, name), mm["mode"], f"{mm['crossover']:.4g}", f"{mm['phase_margin']:.4g}",
                          gm, f"{mm['sensitivity_peak']:.3g}", f"{mm['max_real_pole']:.4g}",
                          "yes" if mm["stable"] else "NO"])
    lines.append(_md_table(["gains", "mode", "crossover [rad/s]", "phase margin [deg]", "gain margins [-]",
                            "Ms [-]", "max Re(pole) [1/s]", "stable"], mrows))
    _write(os.path.join(args.out, "comparison.md"), "".join(lines))
    with open(os.path.join(args.out, "gains.csv"), "w") as f:
        f.write("gains," + ",".join(GAIN_COLUMNS) + ",N\n")
        for name, g in [("default", g0)] + [(k, r.gains) for k, r in results.items()]:
            f.write(f"{name}," + ",".join(_gain_cells(g)) + f",{float(g.N):g}\n")
    print(f"wrote {os.path.join(args.out, 'gains.csv')}")
    with open(os.path.join(args.out, "curves.csv"), "w") as f:
        f.write("method,cpu_s,row,train_loss,held_out_rmse,min_pm_deg,max_ms\n")
        for m, pts in curves.items():
            for p in pts:
                f.write(f"{m},{p['cpu']:.6g},{p['row']},{p['train']:.8g},{p['held_out']:.8g},"
                        f"{p['pm_min']:.6g},{p['ms_max']:.6g}\n")
    print(f"wrote {os.path.join(args.out, 'curves.csv')}")
    for row in trows:
        print("  " + " | ".join(str(c) for c in row))


def _plot_convergence(args, results, curves, budgets):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    ax = axes[0]
    for i, (m, pts) in enumerate(curves.items()):
        c = np.asarray([p["cpu"] for p in pts])
        v = np.asarray([p["held_out"] for p in pts])
        ok = np.asarray([p["meets"] for p in pts])
        ax.plot(c, v, color=f"C{i}", lw=1.8 if m in GRADIENT_METHODS else 1.2,
                ls="-" if m in GRADIENT_METHODS else "--", label=LABELS[m])
        ax.plot(c[ok], v[ok], "o", color=f"C{i}", ms=4)
        ax.plot(c[~ok], v[~ok], "o", mfc="none", color=f"C{i}", ms=6)
    ax.axvline(args.budget, color="k", lw=0.8, ls=":")
    ax.axvline(args.budget * args.nm_factor, color="k", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("process CPU time after compiling [s]")
    ax.set_ylabel("held-out mean RMSE [rad]")
    ax.set_title(f"held-out loss of the best gains so far (filled: PM >= {args.min_pm:g} deg, Ms <= {args.max_ms:g})",
                 fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax = axes[1]
    for i, (m, r) in enumerate(results.items()):
        h = r.history
        best = np.minimum.accumulate(np.where(np.isfinite(h.loss), h.loss, np.inf))
        ax.plot(np.maximum(h.cpu_time, 1e-2), best, color=f"C{i}", ls="-" if m in GRADIENT_METHODS else "--",
                label=LABELS[m])
    ax.set_xscale("log")
    ax.set_xlabel("process CPU time after compiling [s]")
    ax.set_ylabel("best training loss so far [rad] (mean RMSE + margin penalty)")
    ax.set_title("training", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"Gain tuning, {args.n_train} training / {args.n_test} held-out plants, {args.t_final:g} s paper "
                 f"reference, RK4 dt = {args.dt:g} s, {'float32' if args.float32 else 'float64'}", fontsize=10)
    fig.tight_layout()
    path = os.path.join(args.out, "convergence.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


# --------------------------------------------------------------------------------------
# Part 2: gradients across switches
# --------------------------------------------------------------------------------------

FD_STEPS = 10.0 ** np.arange(-7.0, -0.75, 0.5)  # relative steps in log-gain
REFERENCE_FD_STEPS = (1e-2, 3e-3)
TEMPERATURES = (1e-2, 1e-3, 1e-4, 1e-5)  # rad of mesh deflection (motor side)


def _fd_scan(batch_loss, k, steps):
    """Central differences of ``batch_loss`` along each of k coordinates for every step size.

    ``batch_loss`` maps a (m, k) batch of theta to (m,) losses in one batched simulation.
    Returns (k, len(steps)).
    """
    thetas = []
    for i in range(k):
        for h in steps:
            e = np.zeros(k)
            e[i] = h
            thetas += [e, -e]
    vals = np.asarray(batch_loss(np.asarray(thetas))).reshape(k, len(steps), 2)
    return (vals[..., 0] - vals[..., 1]) / (2 * np.asarray(steps))


def _plateau(fd_row, steps, lo=1e-4):
    """FD estimate on the plateau: among windows of three consecutive steps >= ``lo``, the
    median of the window with the smallest spread (max - min) relative to its median."""
    idx = [i for i, h in enumerate(steps) if h >= lo * 0.999]
    if len(idx) < 3:  # too coarse a scan for a window: the largest steps it has
        w = fd_row[-min(3, len(fd_row)):]
        return float(np.median(w)), float(np.ptp(w) / max(abs(np.median(w)), 1e-300))
    best, best_spread = None, np.inf
    for a in range(len(idx) - 2):
        w = fd_row[idx[a]: idx[a] + 3]
        med = np.median(w)
        spread = (w.max() - w.min()) / max(abs(med), 1e-300)
        if spread < best_spread:
            best, best_spread = med, spread
    return float(best), float(best_spread)


def gradient_study(args) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxsim import Gains, Params, paper_reference, simulate
    from jaxsim.scipy_sim import simulate_scipy

    t_start = time.perf_counter()
    tf = args.t_final
    dt = args.dt
    # case -> (plant, anti-windup scheme)
    cases = {
        "preset (24 V limits, anti-windup clamp active)": (Params.default(), "clamp"),
        "preset (24 V limits, back-calculation anti-windup, Tt = 0.63 s)": (Params.default(), "back_calculation"),
        "unlimited drive voltage (no clamp; contact switches only)": (Params.default(V_max_d=math.inf), "clamp"),
    }
    if args.quick:
        cases = dict(list(cases.items())[:2])
    g0 = Gains.default()
    dtype = g0.kp.dtype
    ref = paper_reference(dtype=dtype)
    gmap = make_gain_map(g0, "all", "log")
    k = gmap.size
    steps = FD_STEPS if not args.quick else FD_STEPS[::4]
    temps = TEMPERATURES if not args.quick else TEMPERATURES[:1]
    report = ["# Gradients across mode switches\n",
              f"Loss: RMSE of theta1 over the {tf:g} s paper reference (1 rad, then 0 rad from 10 s), one plant, "
              f"RK4 dt = {dt:g} s, {_dtype_name(dtype)}, at Gains.default(); derivatives with respect to the nine "
              f"log-gains theta (d loss / d log gain, [rad]).\n\n"
              "* truth: central differences of the same loss computed by jaxsim.scipy_sim (scipy LSODA, rtol 1e-10, "
              "every contact, saturation and clamp switch located as an event), steps "
              f"{', '.join(f'{h:g}' for h in REFERENCE_FD_STEPS)} in theta (the estimate at the smaller step; the "
              "table gives the relative change between the two).\n"
              "* hard AD: jax.grad of the simulator with the hard mode switch (an elementwise select).\n"
              "* hard AD + switch times: the same loss's adjoint with the mesh switches' timing added "
              "(make_loss(switch_times=True): the saltation term at every crossing of a mesh surface).\n"
              "* FD plateau: central differences of the simulator's own hard loss, scanned over steps "
              f"{steps[0]:.0e} to {steps[-1]:.0e}; the plateau is the 3-step window (steps >= 1e-4) with the "
              "smallest spread.\n"
              "* smoothed AD (T): jax.grad with mode_temperature = T [rad] (sigmoid blend of the modes).\n\n"
              "Error = ||g - g_truth|| / ||g_truth|| over the nine gains; cos = cosine similarity.\n"]
    csv = ["case,gradient,T," + ",".join(gmap.names) + ",rel_error,cosine"]
    summary = {}
    for case, (params, anti_windup) in cases.items():
        print(f"gradient study: {case}", flush=True)

        def jax_loss(T):
            return make_loss(params, ref, gain_map=gmap, t_final=tf, dt=dt, checkpoint=True, mode_temperature=T,
                             anti_windup=anti_windup)

        def batch_loss_fn(T):
            @jax.jit
            def f(thetas):
                g = jax.vmap(gmap.to_gains)(thetas)
                g = Gains(kp=g.kp, ki=g.ki, kd=g.kd, N=g0.N)
                return per_plant_loss(simulate(params, g, ref, t_final=tf, dt=dt, mode_temperature=T,
                                               anti_windup=anti_windup), horizon=tf).rmse

            return lambda th: f(jnp.asarray(th, dtype))

        # Truth from the event-located integrator.
        t0 = time.perf_counter()

        def ref_loss(theta):
            r = simulate_scipy(params, gmap.to_gains(jnp.asarray(theta, dtype)), ref, t_final=tf,
                               anti_windup=anti_windup)
            return float(np.sqrt(np.mean((r.x[:, 0] - r.ref) ** 2)))

        truth_by_h = []
        for h in REFERENCE_FD_STEPS:
            row = []
            for i in range(k):
                e = np.zeros(k)
                e[i] = h
                row.append((ref_loss(e) - ref_loss(-e)) / (2 * h))
            truth_by_h.append(np.asarray(row))
        truth = truth_by_h[-1]
        h_change = np.abs(truth_by_h[0] - truth_by_h[1]) / np.maximum(np.abs(truth), 1e-300)
        ref_value = ref_loss(np.zeros(k))
        print(f"  reference FD: {time.perf_counter() - t0:.0f} s", flush=True)

        rows = {}
        grads = {}
        loss_values = {}
        for T in (None,) + tuple(temps):
            loss = jax_loss(T)
            (v, _), g = jax.jit(jax.value_and_grad(loss, has_aux=True))(jnp.zeros(k, dtype))
            grads[T] = np.asarray(g)
            loss_values[T] = float(v)
            fd = _fd_scan(batch_loss_fn(T), k, steps)
            rows[T] = fd
            print(f"  T = {T}: loss {float(v):.6f} rad", flush=True)
        plateau = np.array([_plateau(rows[None][i], steps)[0] for i in range(k)])
        timed_loss = make_loss(params, ref, gain_map=gmap, t_final=tf, dt=dt, anti_windup=anti_windup,
                               switch_times=True)
        g_timed = np.asarray(jax.jit(jax.grad(lambda th: timed_loss(th)[0]))(jnp.zeros(k, dtype)))

        def err(g):
            return float(np.linalg.norm(g - truth) / np.linalg.norm(truth)), float(
                g @ truth / (np.linalg.norm(g) * np.linalg.norm(truth)))

        report.append(f"\n## {case}\n\nLoss: reference {ref_value:.6f} rad, simulator (hard) "
                      f"{loss_values[None]:.6f} rad.\n\n")
        table = []

        def add(label, T, g):
            e, c = err(g)
            table.append([label] + [f"{x:.4g}" for x in g] + [f"{e:.3g}", f"{c:.4f}"])
            csv.append(f"\"{case}\",{label},{'' if T is None else T}," + ",".join(f"{x:.6g}" for x in g) + f",{e:.4g},{c:.6f}")
            return e

        add("truth (reference FD)", None, truth)
        table.append(["  rel. change h 1e-2 -> 3e-3"] + [f"{x:.1e}" for x in h_change] + ["", ""])
        e_hard = add("hard AD", None, grads[None])
        e_timed = add("hard AD + switch times", None, g_timed)
        e_plateau = add("FD plateau (simulator, hard)", None, plateau)
        e_small = add(f"FD h = {steps[0]:.0e} (simulator, hard)", None, rows[None][:, 0])
        e_smooth = {}
        for T in temps:
            e_smooth[T] = add(f"smoothed AD, T = {T:g} rad", T, grads[T])
            add(f"  FD h = {steps[0]:.0e} of the smoothed loss", T, rows[T][:, 0])
        report.append(_md_table(["gradient"] + list(gmap.names) + ["error", "cos"], table))
        report.append("\nSmoothed loss values: " + ", ".join(
            f"T = {T:g}: {loss_values[T]:.6f} rad" for T in temps) + ".\n")
        report.append("\nStep-size scan of the simulator's hard loss (central differences, d loss / d theta):\n\n")
        report.append(_md_table(["h"] + list(gmap.names), [[f"{h:.0e}"] + [f"{x:.4g}" for x in rows[None][:, j]]
                                                           for j, h in enumerate(steps)]))
        summary[case] = dict(hard=e_hard, timed=e_timed, plateau=e_plateau, small_h=e_small, smoothed=e_smooth,
                             cosine=err(grads[None])[1], loss_ref=ref_value, loss_sim=loss_values[None],
                             h_change=float(np.max(h_change * np.abs(truth)) / np.max(np.abs(truth))))
        print(f"  errors vs truth: hard {e_hard:.3g}, with switch times {e_timed:.3g}, FD plateau {e_plateau:.3g}, "
              + ", ".join(f"T={T:g}: {e:.3g}" for T, e in e_smooth.items()), flush=True)
    # The summary goes first: the error of each case's hard-switch gradient.
    head = ["\n## Summary\n\n", _md_table(
        ["case", "loss, reference [rad]", "loss, simulator [rad]", "error of jax.grad vs truth", "cos",
         "within 1 %", "with switch times", "within 1 %", "truth's own step change (of its largest entry)"],
        [[case, f"{v['loss_ref']:.6f}", f"{v['loss_sim']:.6f}", f"{100 * v['hard']:.2f} %", f"{v['cosine']:.5f}",
          "yes" if v["hard"] <= 0.01 else "no", f"{100 * v['timed']:.2f} %", "yes" if v["timed"] <= 0.01 else "no",
          f"{v['h_change']:.1e}"] for case, v in summary.items()])]
    report[2:2] = head
    _write(os.path.join(args.out, "gradients.md"), "".join(report))
    _write(os.path.join(args.out, "gradients.csv"), "\n".join(csv) + "\n")
    print(f"gradient study done in {time.perf_counter() - t_start:.0f} s")
    return summary


# --------------------------------------------------------------------------------------
# Part 3: memory and cost of the gradient
# --------------------------------------------------------------------------------------

def memory_child(cfg: dict) -> dict:
    """One configuration of the memory study, measured in this (fresh) process."""
    import resource

    import jax

    jax.config.update("jax_enable_x64", cfg["x64"])
    import jax.numpy as jnp

    p = jaxsim.Params.default()
    p = dataclasses.replace(p, B=backlash_sample(cfg["batch"], 0, p.m.dtype))
    g = jaxsim.Gains.default(p.m.dtype)
    gm = make_gain_map(g, "all", "log")
    loss = make_loss(p, gain_map=gm, t_final=cfg["tf"], dt=cfg["dt"], checkpoint=cfg["ckpt"], save_every=cfg["save"])
    f = jax.jit(loss) if cfg["mode"] == "loss" else jax.jit(value_and_grad_fn(loss, cfg["mode"]))
    th = jnp.zeros(9, p.m.dtype)
    t0 = time.perf_counter()
    c = f.lower(th, p).compile()
    t_compile = time.perf_counter() - t0
    m = c.memory_analysis()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    jax.block_until_ready(c(th, p))
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(c(th, p))
        times.append(time.perf_counter() - t0)
    return dict(temp=m.temp_size_in_bytes, out=m.output_size_in_bytes, arg=m.argument_size_in_bytes,
                compile=t_compile, run=min(times), rss_before=rss0 * 1024,
                rss_peak=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)


def memory_study(args) -> list:
    batch = 64 if not args.quick else 4
    tf = args.t_final
    dt = args.dt
    configs = [
        ("forward run only (no gradient)", "loss", False, 1),
        ("reverse, no checkpointing", "reverse", False, 1),
        ("reverse, checkpoint=True", "reverse", True, 1),
        ("forward mode (9 tangents)", "forward", False, 1),
        ("reverse, checkpoint=True, save_every=10", "reverse", True, 10),
        ("forward mode, save_every=10", "forward", False, 10),
    ]
    x64 = not args.float32
    print(f"memory study: batch {batch}, {tf:g} s, dt {dt:g} s ({round(tf / dt)} steps), "
          f"{'float64' if x64 else 'float32'}; each configuration in a fresh subprocess", flush=True)
    rows, out = [], []
    for label, mode, ckpt, save in configs:
        cfg = dict(x64=x64, batch=batch, tf=tf, dt=dt, ckpt=ckpt, mode=mode, save=save)
        res = subprocess.run([sys.executable, os.path.abspath(__file__), "--memory-child", json.dumps(cfg)],
                             capture_output=True, text=True)
        if res.returncode != 0:
            print(res.stderr[-2000:])
            raise RuntimeError(f"memory study: {label} failed")
        r = json.loads(res.stdout.strip().splitlines()[-1])
        r["label"] = label
        out.append(r)
        print(f"  {label}: temp {r['temp'] / 2**20:.0f} MiB, peak RSS {r['rss_peak'] / 2**20:.0f} MiB, "
              f"run {r['run']:.2f} s, compile {r['compile']:.1f} s", flush=True)
        rows.append([label, f"{r['temp'] / 2**20:.1f}", f"{(r['rss_peak'] - r['rss_before']) / 2**20:.0f}",
                     f"{r['rss_peak'] / 2**20:.0f}", f"{r['run']:.2f}", f"{r['compile']:.1f}"])
    base = out[0]["run"]
    for row, r in zip(rows, out):
        row.insert(5, f"{r['run'] / base:.1f}")
    text = ("# Memory and cost of the closed-loop gradient\n\n"
            f"Batch of {batch} plants (B ~ LogUniform[{BACKLASH_RANGE[0]:g}, {BACKLASH_RANGE[1]:g}] m), "
            f"{tf:g} s paper reference, RK4 dt = {dt:g} s ({round(tf / dt)} steps), "
            f"{'float64' if x64 else 'float32'}, RMSE loss (mean over the batch) and its gradient with respect "
            "to the nine log-gains; CPU (XLA), one process per row.\n\n"
            "temp: XLA's compiled temporary buffer size (`jax.jit(f).lower(...).compile().memory_analysis()"
            ".temp_size_in_bytes`); RSS growth: peak resident memory of the process after running it minus "
            "before (after compiling); run: best of two calls after a warm-up.\n\n"
            + _md_table(["configuration", "temp [MiB]", "RSS growth [MiB]", "peak RSS [MiB]", "run [s]",
                         "run / forward", "compile [s]"], rows))
    _write(os.path.join(args.out, "memory.md"), text)
    return out


# --------------------------------------------------------------------------------------
# Part 4: determinism across threading
# --------------------------------------------------------------------------------------

THREADINGS = {
    "default (one JAX device per core, XLA's threads)": ({}, None),
    "single thread (taskset -c 0, --xla_cpu_multi_thread_eigen=false, one device)":
        ({"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false",
          "JAXSIM_CPU_DEVICES": "1"}, ["taskset", "-c", "0"]),
}


def determinism_child(cfg: dict) -> dict:
    """The tuner of the determinism check, a fixed number of iterations, in this process."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxsim import Gains, Params, paper_reference

    ns = argparse.Namespace(**cfg)
    base = Params.default()
    train = dataclasses.replace(base, B=backlash_sample(ns.n_train, TRAIN_SEED, base.m.dtype))
    sim = dict(t_final=ns.t_final, dt=ns.dt, checkpoint=True)
    margin = dict(margin_weight=ns.margin_weight, min_phase_margin=ns.min_pm, max_sensitivity=ns.max_ms)
    r = run_method(ns.det_method, train, Gains.default(), paper_reference(), budget=None, args=ns, sim=sim,
                   margin=margin, steps=ns.det_steps)
    g = r.gains
    return dict(gains=[float(x) for n in ("kp", "ki", "kd") for x in np.asarray(getattr(g, n))], loss=r.loss,
                devices=len(jax.devices()), rows=len(r.history.loss))


def determinism_study(args) -> dict:
    cfg = dict(n_train=args.n_train, t_final=args.t_final, dt=args.dt, margin_weight=args.margin_weight,
               min_pm=args.min_pm, max_ms=args.max_ms, mask=args.mask, lr=args.lr, det_method=args.det_method,
               det_steps=args.det_steps)
    out = {}
    for label, (env, prefix) in THREADINGS.items():
        e = dict(os.environ)
        e.pop("XLA_FLAGS", None)
        e.update(env)
        cmd = (prefix or []) + [sys.executable, os.path.abspath(__file__), "--determinism-child", json.dumps(cfg)]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, env=e)
        if res.returncode != 0:
            print(res.stderr[-3000:])
            raise RuntimeError(f"determinism study: {label} failed")
        out[label] = json.loads(res.stdout.strip().splitlines()[-1])
        out[label]["wall"] = time.perf_counter() - t0
        print(f"  {label}: loss {out[label]['loss']:.8f}, {out[label]['devices']} device(s), "
              f"{out[label]['wall']:.0f} s", flush=True)
    (a, b) = out.values()
    ga, gb = np.asarray(a["gains"]), np.asarray(b["gains"])
    rel = float(np.max(np.abs(ga - gb) / np.abs(ga)))
    same3 = all(f"{x:.3g}" == f"{y:.3g}" for x, y in zip(ga, gb))
    rows = [[label] + [f"{x:.6g}" for x in r["gains"]] + [f"{r['loss']:.8f}", r["devices"]]
            for label, r in out.items()]
    text = (f"# Determinism of the tuned gains across threading\n\n{LABELS[args.det_method]}, {args.det_steps} "
            f"iterations (fixed, not a time budget), {args.n_train} training plants, {args.t_final:g} s, "
            f"dt = {args.dt:g} s, float64, margin constraint as the tuning study; one fresh process each.\n\n"
            + _md_table(["threading"] + GAIN_COLUMNS + ["train loss", "devices"], rows)
            + f"\nLargest relative difference of a gain: {rel:.2e}; identical to 3 significant digits: "
            f"{'yes' if same3 else 'NO'}; bit-identical: {'yes' if np.array_equal(ga, gb) else 'no'}.\n")
    _write(os.path.join(args.out, "determinism.md"), text)
    return dict(runs=out, rel=rel, same3=same3)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--memory-child"]:  # one measurement of the memory study, in its own process
        print(json.dumps(memory_child(json.loads(argv[1]))))
        return 0
    if argv[:1] == ["--determinism-child"]:
        print(json.dumps(determinism_child(json.loads(argv[1]))))
        return 0
    parser = argparse.ArgumentParser(prog="tune_gains.py", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
