"""Gain tuning study: robust tuning of the switched PID by gradient descent through the
closed loop, against gradient-free baselines; gradient accuracy across mode switches;
memory of the reverse-mode gradient.

    python studies/tune_gains.py            # the tuning part (~5 min on 2 CPU cores)
    python studies/tune_gains.py all        # all three parts
    python studies/tune_gains.py --help

Three parts, each writing Markdown / CSV tables (and one figure) to the output folder
(default results/tuning/; see docs/tuning.md for what each shows):

* ``tune``: robust tuning of the nine switched-PID gains for the expected RMSE over
  backlash sizes B ~ LogUniform(BACKLASH_RANGE) (training sample), from
  ``Gains.default()``; Adam with reverse-mode gradients against scipy's Nelder-Mead
  (and optionally random search) on the same loss, at the same number of simulations and
  at the same compute; held-out evaluation (RMSE, step metrics, divergence), linearised
  margins and closed-loop poles of the tuned gains (``jaxsim.loop_margins``).
* ``gradients``: the gradient of the RMSE through hard and smoothed mode switches against
  finite differences, both of the simulator's own loss (a step-size scan) and of the
  event-located scipy integrator ``jaxsim.scipy_sim`` (the continuous-time truth).
* ``memory``: compiled temporary memory and run time of the value-and-gradient for a
  batch of 64 plants over the 20 s horizon: reverse mode with and without
  checkpointing, and forward mode.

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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("part", nargs="?", default="tune", choices=("tune", "gradients", "memory", "all"),
                        help="which part of the study to run (default: tune)")
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT}; --quick: out/tuning_quick)")
    parser.add_argument("--steps", type=int, default=40, help="optimiser steps (default 40)")
    parser.add_argument("--lr", type=float, default=0.1, help="Adam learning rate on log-gains (default 0.1)")
    parser.add_argument("--n-train", type=int, default=16, help="training plants (default 16)")
    parser.add_argument("--n-test", type=int, default=128, help="held-out plants (default 128)")
    parser.add_argument("--t-final", type=float, default=20.0, help="horizon [s] (default 20, paper reference)")
    parser.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    parser.add_argument("--risk", choices=("mean", "cvar", "max"), default="mean",
                        help="aggregation over the training plants (default mean = expected RMSE)")
    parser.add_argument("--alpha", type=float, default=0.8, help="CVaR level (default 0.8: the worst 20 %%)")
    parser.add_argument("--mask", default="all", help="free gains: all, drive, anti_drive, or e.g. kp0,kd0")
    parser.add_argument("--gradient", choices=("reverse", "forward"), default="reverse")
    parser.add_argument("--temperature", type=float, default=None,
                        help="mode_temperature [rad] for training (default: hard switch)")
    parser.add_argument("--random-search", action="store_true", help="also run random search (compute-matched)")
    parser.add_argument("--no-compare", action="store_true", help="skip the gradient-free baselines")
    parser.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    parser.add_argument("--quick", action="store_true", help="tiny smoke-test configuration (seconds)")


def run(args: argparse.Namespace) -> int:
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    if args.quick:
        args.steps, args.n_train, args.n_test, args.t_final = min(args.steps, 3), 2, 4, min(args.t_final, 1.0)
        if args.out == DEFAULT_OUT:  # never overwrite the committed results with a smoke test
            args.out = os.path.join("out", "tuning_quick")
    os.makedirs(args.out, exist_ok=True)
    parts = ("tune", "gradients", "memory") if args.part == "all" else (args.part,)
    for part in parts:
        {"tune": tuning_study, "gradients": gradient_study, "memory": memory_study}[part](args)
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


def tuning_study(args) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxsim import Gains, Params, paper_reference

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
    common = dict(mask=args.mask, risk=args.risk, cvar_alpha=args.alpha)
    print(f"tuning study: {args.n_train} training / {args.n_test} held-out plants, B ~ LogUniform"
          f"[{BACKLASH_RANGE[0]:g}, {BACKLASH_RANGE[1]:g}] m, paper reference, {args.t_final:g} s, RK4 dt = "
          f"{args.dt:g} s, {_dtype_name(dtype)}, loss = {args.risk} RMSE", flush=True)

    # Cost of one value-and-gradient in forward-run equivalents (same batch, both compiled).
    gmap = make_gain_map(g0, args.mask, "log")
    loss = make_loss(train, ref, gain_map=gmap, risk=args.risk, cvar_alpha=args.alpha, **sim)
    f_loss = jax.jit(loss)
    f_vg = jax.jit(value_and_grad_fn(loss, args.gradient))
    theta0 = jnp.zeros((gmap.size,), dtype)
    jax.block_until_ready(f_loss(theta0, train))
    jax.block_until_ready(f_vg(theta0, train))
    # CPU time of this process, interleaved, medians of 5: the ratio should not depend on
    # what else runs on a shared machine (the wall clock is reported too).
    fwd_times, vg_times, fwd_wall, vg_wall = [], [], [], []
    for _ in range(5):
        fwd_times.append(_timeit(lambda: f_loss(theta0, train), 1, time.process_time))
        vg_times.append(_timeit(lambda: f_vg(theta0, train), 1, time.process_time))
        fwd_wall.append(_timeit(lambda: f_loss(theta0, train), 1))
        vg_wall.append(_timeit(lambda: f_vg(theta0, train), 1))
    t_fwd, t_vg = statistics.median(fwd_times), statistics.median(vg_times)
    ratio = t_vg / t_fwd
    print(f"  CPU time: one loss {t_fwd:.3f} s, one value-and-gradient ({args.gradient}) {t_vg:.3f} s "
          f"= {ratio:.2f} forward runs (wall: {statistics.median(fwd_wall):.3f} s, "
          f"{statistics.median(vg_wall):.3f} s)", flush=True)

    results = {}
    t0 = time.perf_counter()
    results["adam"] = tune(train, g0, ref, steps=args.steps, learning_rate=args.lr, gradient=args.gradient,
                           verbose=max(1, args.steps // 8), **common, **sim)
    t_adam = time.perf_counter() - t0
    budgets = {}
    if not args.no_compare:
        n_equal_compute = max(args.steps + 1, int(round((args.steps) * ratio)) + 1)
        budgets = {"nelder-mead (same count)": args.steps + 1, "nelder-mead (same compute)": n_equal_compute}
        if args.random_search:
            budgets["random search (same compute)"] = n_equal_compute
        for name, budget in budgets.items():
            method = "random" if name.startswith("random") else "nelder-mead"
            print(f"  {name}: {budget} loss evaluations", flush=True)
            results[name] = tune_gradient_free(train, g0, ref, max_evals=budget, method=method,
                                               verbose=max(1, budget // 6), **common, **sim)

    print("  held-out evaluation ...", flush=True)
    ts = SAMPLED_PERIOD if round(SAMPLED_PERIOD / args.dt) * args.dt == SAMPLED_PERIOD else None
    kw = dict(t_final=args.t_final, dt=args.dt, sampled_period=ts)
    evals = {"default gains": held_out_metrics(test, g0, ref, **kw)}
    for name, r in results.items():
        evals[name] = held_out_metrics(test, r.gains, ref, **kw)
    margins = {"default gains": linear_margins(base, g0)}
    margins.update({name: linear_margins(base, r.gains) for name, r in results.items()})

    _write_tuning_outputs(args, dtype, ratio, t_fwd, t_vg, t_adam, results, budgets, evals, margins, g0, train, test)
    if not args.quick:
        _plot_convergence(args, ratio, results, evals, test, g0)
    print(f"tuning study done in {time.perf_counter() - t_start:.0f} s")
    return dict(results=results, evals=evals, margins=margins, ratio=ratio)


def _write_tuning_outputs(args, dtype, ratio, t_fwd, t_vg, t_adam, results, budgets, evals, margins, g0, train, test):
    cfg = (f"{args.n_train} training plants (seed {TRAIN_SEED}), {args.n_test} held-out plants (seed {TEST_SEED}), "
           f"B ~ LogUniform[{BACKLASH_RANGE[0]:g}, {BACKLASH_RANGE[1]:g}] m, other parameters at the preset; "
           f"paper reference (1 rad, 0 rad from 10 s), {args.t_final:g} s, RK4 dt = {args.dt:g} s, "
           f"{_dtype_name(dtype)}; training loss = {args.risk} of the per-plant RMSE; "
           f"free gains: {args.mask}; log-gain parameterisation; "
           f"{'hard mode switch' if args.temperature is None else f'mode_temperature = {args.temperature:g} rad'}.")
    lines = ["# Gain tuning: comparison on held-out plants\n", cfg + "\n"]
    lines.append(f"\nCost (process CPU time, median of 5): one batched loss {t_fwd:.3f} s, one value-and-gradient "
                 f"({args.gradient} mode, checkpointed) {t_vg:.3f} s, i.e. {ratio:.2f} forward runs; this ratio "
                 f"sets the compute-matched budget. Adam ({args.steps} steps, lr {args.lr:g}) took {t_adam:.0f} s "
                 "of wall time including compilation.\n")
    if budgets:
        lines.append("Gradient-free budgets (one evaluation = one batched forward simulation): "
                     + "; ".join(f"{k}: {v} evaluations ({results[k].history.wall_time[-1]:.0f} s wall)"
                                 for k, v in budgets.items()) + ".\n")
    header = ["gains", "train loss [rad]", "held-out mean RMSE [rad]", "std", "CVaR20 [rad]", "max [rad]",
              "diverged", "rise 0-10 s [s]", "settling 0-10 s [s]", "overshoot 0-10 s [%]", "settling 10-20 s [s]",
              "overshoot 10-20 s [%]", "unsettled (seg 1 / 2)", "mode switches", "max abs e, last 10 % [rad]",
              f"mean RMSE, {SAMPLED_PERIOD * 1e3:g} ms ZOH [rad] (diverged)"]
    rows = []
    train_loss = {"default gains": None}
    train_loss.update({k: r.loss for k, r in results.items()})
    init = next(iter(results.values())).initial_loss if results else math.nan
    for name, e in evals.items():
        tl = init if name == "default gains" else train_loss[name]
        rows.append([name, f"{tl:.5f}", f"{e['rmse_mean']:.5f}", f"{e['rmse_std']:.5f}", f"{e['rmse_cvar20']:.5f}",
                     f"{e['rmse_max']:.5f}", e["n_diverged"], f"{e.get('rise_time_0', math.nan):.4g}",
                     f"{e.get('settling_time_0', math.nan):.4g}", f"{e.get('overshoot_0', math.nan):.3g}",
                     f"{e.get('settling_time_1', math.nan):.4g}", f"{e.get('overshoot_1', math.nan):.3g}",
                     f"{e.get('settling_time_0_unsettled', 0)} / {e.get('settling_time_1_unsettled', 0)}",
                     f"{e['switches_mean']:.1f}", f"{e['final_err_max']:.2e}",
                     f"{e.get('sampled_rmse_mean', math.nan):.5f} ({e.get('sampled_diverged', '-')})"])
    lines.append("\n" + _md_table(header, rows))
    lines.append("\nStep metrics: MATLAB stepinfo definitions per reference segment (yinit = output at the segment "
                 "start, yfinal = the segment's reference), averaged over the held-out plants that settle; "
                 "'unsettled' counts plants outside the 2 % band at the segment's end. Mode switches: mean number "
                 "of contact-mode changes per run (saved samples). Last column: the held-out plants again with "
                 f"a sampled controller (zero-order hold, Ts = {SAMPLED_PERIOD * 1e3:g} ms), a delay not seen in "
                 "training.\n")
    lines.append("\n## Tuned gains\n\n")
    lines.append(_md_table(["gains"] + GAIN_COLUMNS, [["default gains"] + _gain_cells(g0)]
                           + [[k] + _gain_cells(r.gains) for k, r in results.items()]))
    lines.append("\n## Linearised loops at the upright equilibrium (preset, B = 1e-4 m)\n\n"
                 "Mode 0 / 2: V_d -> theta1 in contact; mode 1: V_a -> theta1 in the gap (jaxsim.mode_plant); "
                 "margins and closed-loop poles from jaxsim.loop_margins and jaxsim.closed_loop_poles (controller states included).\n\n")
    mrows = []
    for name, ms in margins.items():
        for m in ms:
            gm = ", ".join(f"{x:.3g}" for x in m["gain_margins"]) or "none"
            mrows.append([name, m["mode"], f"{m['crossover']:.4g}", f"{m['phase_margin']:.4g}", gm,
                          f"{m['sensitivity_peak']:.3g}", f"{m['max_real_pole']:.4g}",
                          "yes" if m["stable"] else "NO"])
    lines.append(_md_table(["gains", "mode", "crossover [rad/s]", "phase margin [deg]", "gain margins [-]",
                            "Ms [-]", "max Re(pole) [1/s]", "stable"], mrows))
    _write(os.path.join(args.out, "comparison.md"), "".join(lines))
    with open(os.path.join(args.out, "gains.csv"), "w") as f:
        f.write("gains," + ",".join(GAIN_COLUMNS) + ",N\n")
        for name, g in [("default", g0)] + [(k, r.gains) for k, r in results.items()]:
            f.write(f"{name}," + ",".join(_gain_cells(g)) + f",{float(g.N):g}\n")
    print(f"wrote {os.path.join(args.out, 'gains.csv')}")
    for name, r in results.items():
        h = r.history
        print(f"  {name}: train loss {h.loss[0]:.5f} -> {r.loss:.5f} rad")
    for name, e in evals.items():
        print(f"  held-out {name}: mean RMSE {e['rmse_mean']:.5f} rad, max {e['rmse_max']:.5f}, "
              f"diverged {e['n_diverged']}")


def _plot_convergence(args, ratio, results, evals, test, g0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    ax = axes[0]
    for name, r in results.items():
        h = r.history
        cost = np.arange(len(h.loss)) * (ratio if name == "adam" else 1.0)
        best = np.minimum.accumulate(np.where(np.isfinite(h.loss), h.loss, np.inf))
        label = f"Adam ({args.gradient} mode; 1 step = {ratio:.1f} runs)" if name == "adam" else name
        # Nelder-Mead is deterministic: the short budget is the start of the long run, so it
        # is drawn on top, thicker.
        ax.plot(cost, best, label=label, lw=3.5 if "same count" in name else 1.5,
                zorder=3 if "same count" in name else 2, alpha=0.8)
    ax.set_xlabel("cost [forward simulations of the training batch]")
    ax.set_ylabel(f"best training loss so far [rad] ({args.risk} RMSE)")
    ax.set_title("convergence")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)

    ax = axes[1]
    h = results["adam"].history
    for i, n in enumerate(("kp", "ki", "kd")):
        for j in range(3):
            ax.plot(np.asarray(getattr(h.gains, n))[:, j] / float(getattr(g0, n)[j]), label=f"{n}{j}",
                    ls=["-", "--", ":"][j], color=f"C{i}")
    ax.set_yscale("log")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("gain / default gain")
    ax.set_title("Adam: gains")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3, which="both")

    ax = axes[2]
    b = np.asarray(test.B) * 1e3
    order = np.argsort(b)
    for name, e in evals.items():
        ax.plot(b[order], e["rmse"][order], marker=".", lw=0.8, label=name)
    ax.set_xscale("log")
    ax.set_xticks([0.03, 0.05, 0.1, 0.2, 0.4])
    ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    ax.set_xlabel("backlash B [mm] (held-out plants)")
    ax.set_ylabel("RMSE [rad]")
    ax.set_title("held-out RMSE per plant")
    ax.legend(fontsize=7, loc="center right")
    ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"Gain tuning, {args.t_final:g} s paper reference, RK4 dt = {args.dt:g} s, "
                 f"{'float32' if args.float32 else 'float64'}", fontsize=10)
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
    cases = {
        "preset (24 V limits, anti-windup clamp active)": Params.default(),
        "unlimited drive voltage (no clamp; contact switches only)": Params.default(V_max_d=math.inf),
    }
    if args.quick:
        cases = dict(list(cases.items())[:1])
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
              "* FD plateau: central differences of the simulator's own hard loss, scanned over steps "
              f"{steps[0]:.0e} to {steps[-1]:.0e}; the plateau is the 3-step window (steps >= 1e-4) with the "
              "smallest spread.\n"
              "* smoothed AD (T): jax.grad with mode_temperature = T [rad] (sigmoid blend of the modes).\n\n"
              "Error = ||g - g_truth|| / ||g_truth|| over the nine gains; cos = cosine similarity.\n"]
    csv = ["case,gradient,T," + ",".join(gmap.names) + ",rel_error,cosine"]
    summary = {}
    for case, params in cases.items():
        print(f"gradient study: {case}", flush=True)

        def jax_loss(T):
            return make_loss(params, ref, gain_map=gmap, t_final=tf, dt=dt, checkpoint=True, mode_temperature=T)

        def batch_loss_fn(T):
            @jax.jit
            def f(thetas):
                g = jax.vmap(gmap.to_gains)(thetas)
                g = Gains(kp=g.kp, ki=g.ki, kd=g.kd, N=g0.N)
                return per_plant_loss(simulate(params, g, ref, t_final=tf, dt=dt, mode_temperature=T)).rmse

            return lambda th: f(jnp.asarray(th, dtype))

        # Truth from the event-located integrator.
        t0 = time.perf_counter()

        def ref_loss(theta):
            r = simulate_scipy(params, gmap.to_gains(jnp.asarray(theta, dtype)), ref, t_final=tf)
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

        def err(g):
            return float(np.linalg.norm(g - truth) / np.linalg.norm(truth)), float(
                g @ truth / (np.linalg.norm(g) * np.linalg.norm(truth)))

        report.append(f"\n## {case}\n\nLoss: reference {ref_value:.6f} rad, simulator (hard) "
                      f"{loss_values[None]:.6f} rad.\n\n")
        table = []

        def add(label, T, g):
            e, c = err(g)
            table.append([label] + [f"{x:.4g}" for x in g] + [f"{e:.3g}", f"{c:.4f}"])
            csv.append(f"{case},{label},{'' if T is None else T}," + ",".join(f"{x:.6g}" for x in g) + f",{e:.4g},{c:.6f}")
            return e

        add("truth (reference FD)", None, truth)
        table.append(["  rel. change h 1e-2 -> 3e-3"] + [f"{x:.1e}" for x in h_change] + ["", ""])
        e_hard = add("hard AD", None, grads[None])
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
        summary[case] = dict(hard=e_hard, plateau=e_plateau, small_h=e_small, smoothed=e_smooth)
        print(f"  errors vs truth: hard {e_hard:.3g}, FD plateau {e_plateau:.3g}, "
              + ", ".join(f"T={T:g}: {e:.3g}" for T, e in e_smooth.items()), flush=True)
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


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--memory-child"]:  # one measurement of the memory study, in its own process
        print(json.dumps(memory_child(json.loads(argv[1]))))
        return 0
    parser = argparse.ArgumentParser(prog="tune_gains.py", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
