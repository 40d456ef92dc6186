"""Backlash identification study: a synthetic benchmark with known truth for ``jaxsim.identify``.

    python studies/identify_backlash.py                 # the benchmark (10-15 min on 2 cores)
    python studies/identify_backlash.py all             # every part (~2 h)
    python studies/identify_backlash.py --quick         # smoke test (seconds), writes out/identify_quick

Parts (each writes Markdown / CSV tables and figures to --out, default results/identify/;
docs/identify.md discusses them):

* ``benchmark``: true B in {0.05, 0.3, 1, 3} mm x noise on (theta1, theta_p) in
  {1e-4, 1e-3} x {1e-3, 1e-2} rad (all four combinations), then 4096-count encoder
  quantisation of both angles; 64 noise seeds per case, all on the batch axis of one
  ``identify`` call. Bias and spread of B_hat, coverage of identify's default 95 %
  intervals (likelihood ratio with at least 10 gap crossings, else its hull with the
  Wald interval), of the likelihood-ratio and of the Wald intervals B_hat -+ 1.96 std, gap
  crossings, run time. Figure: B_hat against B (log-log) with the intervals.
* ``figure``: redraw the benchmark figure from ``benchmark_estimates.csv`` (seconds).
* ``jacobian``: the Jacobian of the Gauss-Newton steps: the hard switch against the
  smoothed switch at several temperatures (the residual always the hard model), 16 seeds.
* ``landscape``: the loss against B over four decades and in a +-0.2 % zoom (noise-free):
  the non-convexity the multi-start is for and the fine-scale roughness of the switched
  fixed-step model.
* ``mismatch``: the same fit on data simulated with a step 8 times finer (the
  continuous-time truth as far as the fit model is concerned): what the model's own
  discretisation error does to bias and coverage.
* ``mismatch_fine``: the mismatch data (B = 1 and 3 mm) fitted with dt / 4 = 0.25 ms: the
  bias is the fit model's discretisation error if it shrinks.
* ``quantisation``: low noise at B = 1 and 3 mm with and without the encoder quantisation
  (residual autocorrelation, spread against std).
* ``joint``: B, K and C together.
* ``square``: a square-wave reference, 1 rad / 0 rad for 3 s each (14 gap crossings in
  20 s against the paper reference's 5 or 6).
* ``closeloop``: identify B from one switched run of a controller that assumes the
  preset's 0.1 mm, then switch (and retune) the switched and backlash-inverse controllers
  with the estimate: how much of the RMSE lost to the wrong B_hat comes back (B = 0.3, 1,
  3 mm); and what the fit makes of a run of the chattering backlash inverse itself.

Data: the paper's reference (1 rad, reversal to 0 rad at 10 s), the default gains, 20 s
at dt = 1 ms, float64. The fit starts from B0 = 0.4 mm (the default multi-start grid around
it holds none of the true values).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import numpy as np

import _report
import jaxsim

from jaxsim import identify, measured_trajectory

TRUE_B = (0.05e-3, 0.3e-3, 1e-3, 3e-3)  # m
NOISE_THETA1 = {"low": 1e-4, "high": 1e-3}  # rad
NOISE_THETA_P = {"low": 1e-3, "high": 1e-2}  # rad
COUNTS_PER_REV = 4096  # encoder resolution on each angle
B0 = 0.4e-3  # m: the initial value; the default start grid is B0 x 10^[-1.5, 1.5]
T_FINAL, DT = 20.0, 1e-3
JACOBIAN_TEMPERATURE = 1e-2  # rad, the identify default of this study (part "jacobian")
DEFAULT_OUT = os.path.join("results", "identify")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("part", nargs="?", default="benchmark",
                        choices=("benchmark", "figure", "jacobian", "landscape", "mismatch", "mismatch_fine", "quantisation",
                                 "joint", "square", "closeloop", "all"))
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--seeds", type=int, default=64, help="noise seeds per case (default 64)")
    parser.add_argument("--quick", action="store_true", help="smoke test: 2 s, 4 seeds, two cases")


def run(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.quick:
        args.seeds = min(args.seeds, 4)
        if args.out == DEFAULT_OUT:  # never overwrite the committed results with a smoke test
            args.out = os.path.join("out", "identify_quick")
    os.makedirs(args.out, exist_ok=True)
    parts = ("benchmark", "landscape", "jacobian", "mismatch", "mismatch_fine", "quantisation", "square", "joint",
             "closeloop") \
        if args.part == "all" else (args.part,)
    t0 = time.perf_counter()
    for part in parts:
        PARTS[part](args)
    print(f"done in {time.perf_counter() - t0:.0f} s; wrote {args.out}/")
    return 0


# --------------------------------------------------------------------------------------
# Synthetic data
# --------------------------------------------------------------------------------------


def _horizon(args):
    return 2.0 if args.quick else T_FINAL


def truth_run(B, t_final, reference=None, dt=DT):
    """The noise-free run of the default preset with backlash B [m], saved every 1 ms."""
    params = jaxsim.Params.default(B=B)
    save = int(round(DT / dt))
    return jaxsim.simulate(params, jaxsim.Gains.default(), reference, t_final=t_final, dt=dt, save_every=save)


def quantise(a, counts=COUNTS_PER_REV):
    """An incremental encoder's reading: the angle rounded to whole counts [rad]."""
    q = 2.0 * math.pi / counts
    return np.round(a / q) * q


def measured_data(truth, s1, sp, seeds, seed0=0, counts=COUNTS_PER_REV):
    """(seeds,) measured runs: the truth plus white noise (s1, sp) [rad], then quantised.

    Returns:
        ``jaxsim.Trajectory`` with a leading seed axis, built by ``measured_trajectory``.
    """
    rng = np.random.default_rng(seed0)
    n = truth.t.shape[0]
    th1 = np.asarray(truth.x[:, 0]) + s1 * rng.standard_normal((seeds, n))
    thp = np.asarray(truth.x[:, 2]) + sp * rng.standard_normal((seeds, n))
    if counts:
        th1, thp = quantise(th1, counts), quantise(thp, counts)
    return measured_trajectory(truth.t, th1, thp, truth.ref)


def flank_crossings(mode):
    """Flank-to-flank crossings (0 <-> 2) and gap entries of one mode sequence."""
    m = np.asarray(mode)
    flanks = m[m != 1]
    return int(np.sum(flanks[1:] != flanks[:-1])), int(np.sum((m[1:] == 1) & (m[:-1] != 1)))


def wilson(k, n, z=1.96):
    """Wilson score interval of a proportion k / n."""
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return c - h, c + h


def case_stats(B, res, field="B"):
    """Bias, spread and coverage of the estimates of one field over the seeds."""
    est, std = np.asarray(res.estimates[field]), np.asarray(res.std[field])
    holds = lambda iv: (iv[0] <= B) & (B <= iv[1])
    covered = holds(res.interval(field))  # identify's default: likelihood ratio with >= 10 crossings, else the hull
    wald = np.abs(est - B) <= 1.96 * std
    k, n = int(covered.sum()), covered.size
    c_lo, c_hi = wilson(k, n)
    return {
        "bias_pct": 100 * (est.mean() / B - 1),
        "spread_pct": 100 * est.std(ddof=1) / B,
        "std_pct": 100 * np.median(std) / B,
        "spread_over_std": est.std(ddof=1) / np.median(std),
        "coverage_pct": 100 * k / n,
        "coverage_ci": f"{100 * c_lo:.0f}-{100 * c_hi:.0f}",
        "coverage_profile_pct": 100 * np.mean(holds(res.interval(field, kind="profile"))),
        "coverage_wald_pct": 100 * np.mean(wald),
        "from_profile_pct": 100 * np.mean(res.from_profile),
        "max_abs_err_pct": 100 * np.max(np.abs(est / B - 1)),
        "converged_pct": 100 * np.mean(res.converged),
        "est": est,
        "std": std,
    }


def _identify(measured, **kw):
    kw.setdefault("jacobian_temperature", JACOBIAN_TEMPERATURE)
    t0 = time.perf_counter()
    res = identify(measured, jaxsim.Params.default(B=B0), fit=kw.pop("fit", ("B",)),
                   gains=kw.pop("gains", jaxsim.Gains.default()), **kw)
    return res, time.perf_counter() - t0


# --------------------------------------------------------------------------------------
# Parts
# --------------------------------------------------------------------------------------


def _noise_cases(quick):
    if quick:
        return [("high", "high")]
    return [("low", "low"), ("high", "high"), ("low", "high"), ("high", "low")]


def benchmark(args, *, reference=None, truth_dt=DT, name="benchmark", noise_cases=None, fit=("B",), fit_dt=DT,
              truths=None):
    t_final = _horizon(args)
    truths = (TRUE_B[1:3] if args.quick else TRUE_B) if truths is None else truths
    cases = noise_cases or _noise_cases(args.quick)
    rows, results = [], {}
    header = ["B [mm]", "noise theta1 [rad]", "noise theta_p [rad]", "gap crossings (entries)", "bias [%]",
              "spread [%]", "median std [%]", "spread / std", "coverage [%]", "coverage 95 % CI [%]",
              "coverage likelihood ratio [%]", "coverage Wald [%]", "max abs err [%]", "converged [%]",
              "moved by the profile [%]", "targets met", "run time [s]"]
    for i, B in enumerate(truths):
        truth = truth_run(B, t_final, reference, dt=truth_dt)
        crossings, entries = flank_crossings(truth.mode)
        for j, (n1, np_) in enumerate(cases):
            s1, sp = NOISE_THETA1[n1], NOISE_THETA_P[np_]
            # One seed stream per case (fixed, so reruns give the same data).
            meas = measured_data(truth, s1, sp, args.seeds, seed0=1000 * TRUE_B.index(B) + 10 * j + 1)
            res, wall = _identify(meas, reference=reference, dt=fit_dt, fit=fit)
            for field in fit:
                truth_value = B if field == "B" else float(getattr(jaxsim.Params.default(), field))
                st = case_stats(truth_value, res, field)
                met = abs(st["bias_pct"]) <= 5 and 90 <= st["coverage_pct"] <= 98
                label = f"{B * 1e3:g}" if field == "B" else f"{B * 1e3:g} ({field})"
                rows.append([label, s1, sp, f"{crossings} ({entries})", st["bias_pct"], st["spread_pct"],
                             st["std_pct"], st["spread_over_std"], st["coverage_pct"], st["coverage_ci"],
                             st["coverage_profile_pct"], st["coverage_wald_pct"], st["max_abs_err_pct"],
                             st["converged_pct"], st["from_profile_pct"], "yes" if met else "no", round(wall, 1)])
                results[(B, n1, np_, field)] = st
                print(f"  {name}: B = {B * 1e3:g} mm, noise ({s1:g}, {sp:g}) rad, {field}: bias {st['bias_pct']:+.4f} %, "
                      f"spread {st['spread_pct']:.4f} %, median std {st['std_pct']:.4f} %, coverage "
                      f"{st['coverage_pct']:.0f} % [{st['coverage_ci']}], {crossings} crossings; {wall:.1f} s "
                      f"({args.seeds} seeds)", flush=True)
    md = _report.write_table(os.path.join(args.out, name), header, rows)
    print(md)
    # The estimates themselves (small: one row per seed and case), to redraw or reanalyse.
    with open(os.path.join(args.out, f"{name}_estimates.csv"), "w") as fh:
        fh.write("B_true_m,noise_theta1_rad,noise_theta_p_rad,field,seed,estimate,std\n")
        for (B, n1, np_, field), st in results.items():
            for k, (e, sd) in enumerate(zip(st["est"], st["std"])):
                fh.write(f"{B!r},{NOISE_THETA1[n1]!r},{NOISE_THETA_P[np_]!r},{field},{k},{float(e)!r},{float(sd)!r}\n")
    if name == "benchmark":
        plot_estimates(results, truths, cases, os.path.join(args.out, f"{name}.png"), args.seeds)
    return results


def plot_estimates(results, truths, cases, path, seeds):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5), constrained_layout=True)
    for c, (n1, np_) in enumerate(cases):
        for B in truths:
            st = results[(B, n1, np_, "B")]
            x = B * 1e3 * (1 + 0.04 * (c - 1.5)) * np.ones_like(st["est"])
            ax.errorbar(x, st["est"] * 1e3, yerr=1.96 * st["std"] * 1e3, fmt=".", ms=3, color=f"C{c}", alpha=0.6,
                        label=f"noise θ1 {n1}, θp {np_}" if B == truths[0] else None)
            # Right: the error in units of the case's median std, each seed with its own
            # +-1.96 std interval: an interval that misses 0 is a miss of the coverage.
            k = truths.index(B) * len(cases) + c
            unit = np.median(st["std"])
            xs = k + np.linspace(-0.35, 0.35, st["est"].size)
            ax2.errorbar(xs, (st["est"] - B) / unit, yerr=1.96 * st["std"] / unit, fmt=".", ms=2, lw=0.5,
                         color=f"C{c}")
    lim = [min(truths) * 1e3 / 1.5, max(truths) * 1e3 * 1.5]
    ax.plot(lim, lim, "k-", lw=0.6)
    ax.set(xscale="log", yscale="log", xlim=lim, ylim=lim, xlabel="true B [mm]", ylabel="estimate B̂ [mm] (± 1.96 std)",
           title=f"B̂ against B, {seeds} seeds per case")
    ax.legend(fontsize=8)
    ax2.axhline(0, color="k", lw=0.6)
    ax2.set_xticks(range(len(truths) * len(cases)),
                   [f"{B * 1e3:g}\n{n1[0]}/{np_[0]}" for B in truths for n1, np_ in cases], fontsize=7)
    ax2.set(xlabel="true B [mm]; noise θ1 / θp (l: low, h: high)", ylabel="(B̂ − B) / median std (bars: ± 1.96 std)",
            title="error per seed, in units of the Gauss-Newton std")
    ax2.grid(alpha=0.3)
    fig.suptitle("jaxsim.identify on synthetic data: paper reference, 20 s, dt = 1 ms, 4096-count encoders, float64")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"  wrote {path}")


def figure(args):
    """Redraw the benchmark figure from ``benchmark_estimates.csv`` (no fitting)."""
    import csv

    level1 = {v: k for k, v in NOISE_THETA1.items()}
    levelp = {v: k for k, v in NOISE_THETA_P.items()}
    results, truths, cases = {}, [], []
    with open(os.path.join(args.out, "benchmark_estimates.csv")) as fh:
        for row in csv.DictReader(fh):
            B = float(row["B_true_m"])
            case = (level1[float(row["noise_theta1_rad"])], levelp[float(row["noise_theta_p_rad"])])
            truths += [B] if B not in truths else []
            cases += [case] if case not in cases else []
            st = results.setdefault((B, *case, row["field"]), {"est": [], "std": []})
            st["est"].append(float(row["estimate"]))
            st["std"].append(float(row["std"]))
    for st in results.values():
        st["est"], st["std"] = np.asarray(st["est"]), np.asarray(st["std"])
    seeds = len(next(iter(results.values()))["est"])
    plot_estimates(results, truths, cases, os.path.join(args.out, "benchmark.png"), seeds)


def jacobian(args):
    """Hard against smoothed Jacobians for the steps (the residual is always the hard model)."""
    t_final = _horizon(args)
    seeds = min(args.seeds, 16)
    temps = (None, 1e-2) if args.quick else (None, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
    truths = TRUE_B[1:3] if args.quick else TRUE_B
    header = ["B [mm]", "noise", "Jacobian", "within 1e-3 of B [%]", "median abs err [%]", "max abs err [%]",
              "median abs z", "coverage [%]", "iterations", "run time [s]"]
    rows = []
    for B in truths:
        truth = truth_run(B, t_final)
        for level in ("low", "high"):
            meas = measured_data(truth, NOISE_THETA1[level], NOISE_THETA_P[level], seeds, seed0=7)
            for temp in temps:
                res, wall = _identify(meas, jacobian_temperature=temp)
                est, std = np.asarray(res.estimates["B"]), np.asarray(res.std["B"])
                rel, z = est / B - 1, (est - B) / std
                rows.append([f"{B * 1e3:g}", level, "hard" if temp is None else f"smoothed T = {temp:g} rad",
                             100 * np.mean(np.abs(rel) < 1e-3), 100 * np.median(np.abs(rel)), 100 * np.max(np.abs(rel)),
                             np.median(np.abs(z)), 100 * np.mean(np.abs(z) <= 1.96), res.iterations, round(wall, 1)])
                print(f"  jacobian: B = {B * 1e3:g} mm, {level} noise, T = {temp}: median |err| "
                      f"{100 * np.median(np.abs(rel)):.4f} %, max {100 * np.max(np.abs(rel)):.3f} %, coverage "
                      f"{100 * np.mean(np.abs(z) <= 1.96):.0f} %, {res.iterations} iterations, {wall:.1f} s", flush=True)
    print(_report.write_table(os.path.join(args.out, "jacobian"), header, rows))


def landscape(args):
    """The hard-switch loss against B (noise-free data, unit noise scales 1e-3 / 1e-2 rad)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_final = _horizon(args)
    s = np.array([1e-3, 1e-2])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    header = ["B [mm]", "local minima, B/B_true in [0.01, 100] (241 points)", "deepest false minimum: B/B_true, loss",
              "local minima in +-0.2 % (401 points)", "mode-sequence changes per 1e-5 of B"]
    rows = []
    gains = jaxsim.Gains.default()
    for c, B in enumerate(TRUE_B):
        y = np.asarray(truth_run(B, t_final).x[:, [0, 2]])
        loss = {}
        for key, rel in (("wide", np.geomspace(1e-2, 1e2, 241)), ("zoom", 1 + np.linspace(-2e-3, 2e-3, 401))):
            traj = jaxsim.simulate(jaxsim.Params.default(B=B * rel), gains, t_final=t_final, dt=DT)
            ys = np.asarray(traj.x[..., [0, 2]])
            loss[key] = (rel, np.mean(((ys - y) / s) ** 2, axis=(1, 2)), np.asarray(traj.mode))
        rel, L, _ = loss["wide"]
        d = np.diff(L)
        mins = np.nonzero((d[:-1] < 0) & (d[1:] > 0))[0] + 1
        false = [i for i in mins if abs(rel[i] - 1) > 0.02]
        deepest = min(false, key=lambda i: L[i]) if false else None
        relz, Lz, modes = loss["zoom"]
        dz = np.diff(Lz)
        minsz = np.nonzero((dz[:-1] < 0) & (dz[1:] > 0))[0] + 1
        changes = np.mean([np.any(modes[i] != modes[i + 1]) for i in range(len(relz) - 1)])
        rows.append([f"{B * 1e3:g}", len(mins), "none" if deepest is None else f"{rel[deepest]:.3g}, {L[deepest]:.3g}",
                     len(minsz), changes])
        ax.loglog(rel, np.maximum(L, 1e-30), color=f"C{c}", lw=1, label=f"B = {B * 1e3:g} mm")
        ax2.semilogy(100 * (relz - 1), np.maximum(Lz, 1e-6), color=f"C{c}", lw=0.8)
    ax.set(xlabel="B / B_true", ylabel="mean squared scaled residual", title="loss over four decades (noise-free data)")
    ax.legend(fontsize=8)
    ax2.set(xlabel="B / B_true − 1 [%]", ylabel="mean squared scaled residual",
            title="±0.2 % zoom: the switched fixed-step model is rough in B")
    for a in (ax, ax2):
        a.grid(alpha=0.3)
    fig.suptitle("hard-switch loss against B, noise scales 1e-3 / 1e-2 rad, 20 s paper reference, dt = 1 ms, float64")
    path = os.path.join(args.out, "landscape.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(_report.write_table(os.path.join(args.out, "landscape"), header, rows))
    print(f"  wrote {path}")
    derivatives(args)
    roughness_vs_dt(args)


def roughness_vs_dt(args):
    """The roughness is the fixed step's: over B_true x (1 +- 0.2 %), 81 values, the largest
    deviation of theta1 from the straight line between the ends, and how many different
    contact-mode switch counts occur, at dt = 1 ms, 0.25 ms and 62.5 us (saved every 1 ms)."""
    t_final = _horizon(args)
    rel = 1 + np.linspace(-2e-3, 2e-3, 81)
    header = ["B [mm]", "dt [ms]", "max deviation of theta1 from linear [rad]", "median deviation [rad]",
              "distinct switch counts", "run time [s]"]
    rows = []
    for B in TRUE_B[2:]:
        for dt in (DT, DT / 4, DT / 16):
            t0 = time.perf_counter()
            traj = jaxsim.simulate(jaxsim.Params.default(B=B * rel), jaxsim.Gains.default(), t_final=t_final, dt=dt,
                                   save_every=int(round(DT / dt)))
            th = np.asarray(traj.x[..., 0])
            line = th[0] + (th[-1] - th[0]) * ((rel - rel[0]) / (rel[-1] - rel[0]))[:, None]
            dev = np.max(np.abs(th - line), axis=1)
            modes = np.asarray(traj.mode)
            counts = {int(np.sum(m[1:] != m[:-1])) for m in modes}
            rows.append([f"{B * 1e3:g}", dt * 1e3, float(dev.max()), float(np.median(dev)), len(counts),
                         round(time.perf_counter() - t0, 1)])
    print(_report.write_table(os.path.join(args.out, "roughness_dt"), header, rows))


def derivatives(args):
    """Is there a derivative of the trajectory in B? Central differences of the scaled
    trajectory in log B at several steps h: the hard model at h = 1e-9 (inside one cell of
    the rough loss: what the hard Jacobian is), 1e-3 and 1e-2; the smoothed loop
    (T = 1e-2 rad, smooth) at h = 1e-7 (what the smoothed Jacobian is). Cosines and norm
    ratios against the h = 1e-2 difference of the hard model."""
    t_final = _horizon(args)
    s = np.array([1e-3, 1e-2])
    gains = jaxsim.Gains.default()

    def scaled(logb, temperature=None):
        traj = jaxsim.simulate(jaxsim.Params.default(B=np.exp(logb)), gains, t_final=t_final, dt=DT,
                               mode_temperature=temperature)
        return np.asarray(traj.x[..., [0, 2]]) / s

    header = ["B [mm]", "at B / B_true", "cos(hard h=1e-3, hard h=1e-2)", "cos(hard h=1e-9, hard h=1e-2)",
              "norm ratio hard 1e-9", "cos(smoothed T=1e-2, hard h=1e-2)", "norm ratio smoothed"]
    rows = []
    for B in (TRUE_B[0], TRUE_B[2]):
        for off in (0.5, 0.9, 1.0, 1.1, 2.0):
            lb = math.log(B * off)
            steps = {"h9": (1e-9, None), "h3": (1e-3, None), "h2": (1e-2, None), "smooth": (1e-7, JACOBIAN_TEMPERATURE)}
            d = {}
            for key, (h, temp) in steps.items():
                y = scaled(np.array([lb + h, lb - h]), temp)
                d[key] = ((y[0] - y[1]) / (2 * h)).ravel()
            ref = d["h2"]
            cos = lambda a: float(a @ ref / (np.linalg.norm(a) * np.linalg.norm(ref)))
            ratio = lambda a: float(np.linalg.norm(a) / np.linalg.norm(ref))
            rows.append([f"{B * 1e3:g}", off, cos(d["h3"]), cos(d["h9"]), ratio(d["h9"]), cos(d["smooth"]),
                         ratio(d["smooth"])])
    print(_report.write_table(os.path.join(args.out, "derivatives"), header, rows))


def mismatch(args):
    """Data simulated with dt / 8, fitted with dt: the fit model's discretisation error."""
    return benchmark(args, truth_dt=DT / 8, name="mismatch", noise_cases=[("low", "low"), ("high", "high")])


def mismatch_fine(args):
    """The mismatch data fitted with dt / 4: does the bias shrink with the fit's step?"""
    return benchmark(args, truth_dt=DT / 8, name="mismatch_fine", noise_cases=[("low", "low"), ("high", "high")],
                     fit_dt=DT / 4, truths=TRUE_B[2:] if not args.quick else TRUE_B[2:3])


def quantisation(args):
    """Low noise at B = 1 and 3 mm with and without the encoder: is the excess spread the
    quantisation's correlated error, or the roughness of the loss?"""
    t_final = _horizon(args)
    header = ["B [mm]", "encoder counts", "spread / std", "coverage [%]", "coverage 95 % CI [%]",
              "lag-1 autocorrelation of residuals theta1, theta_p", "noise estimate theta1, theta_p [rad]",
              "misfit theta1, theta_p (median)", "run time [s]"]
    rows = []
    for B in (TRUE_B[2:3] if args.quick else TRUE_B[2:]):
        truth = truth_run(B, t_final)
        for counts in (COUNTS_PER_REV, 0):
            meas = measured_data(truth, NOISE_THETA1["low"], NOISE_THETA_P["low"], args.seeds, seed0=99, counts=counts)
            res, wall = _identify(meas)
            st = case_stats(B, res)
            r = np.asarray(res.residuals)
            r = r - r.mean(axis=1, keepdims=True)
            ac = np.mean(np.sum(r[:, 1:] * r[:, :-1], axis=1) / np.sum(r * r, axis=1), axis=0)
            rows.append([f"{B * 1e3:g}", counts or "none (white noise only)", st["spread_over_std"], st["coverage_pct"],
                         st["coverage_ci"], f"{ac[0]:.3f}, {ac[1]:.3f}",
                         f"{np.median(res.noise['theta1']):.3g}, {np.median(res.noise['theta_p']):.3g}",
                         f"{np.median(res.misfit['theta1']):.3g}, {np.median(res.misfit['theta_p']):.3g}", round(wall, 1)])
            print(f"  quantisation: B = {B * 1e3:g} mm, counts {counts}: spread/std {st['spread_over_std']:.2f}, "
                  f"coverage {st['coverage_pct']:.0f} %, lag-1 autocorrelation {ac.round(3)}; {wall:.1f} s", flush=True)
    print(_report.write_table(os.path.join(args.out, "quantisation"), header, rows))


def joint(args):
    """B, K and C together."""
    return benchmark(args, name="joint", noise_cases=[("high", "high")], fit=("B", "K", "C"))


def square(args):
    """A square-wave reference, 1 rad / 0 rad for 3 s each: 14 gap crossings in 20 s (the
    paper's reference gives 5 or 6)."""
    ref = jaxsim.square_wave(amplitude=0.5, period=6.0, offset=0.5)
    return benchmark(args, reference=ref, name="square", noise_cases=[("low", "low"), ("high", "high")])


B_NOMINAL = 1e-4  # m: the preset's backlash, what a controller programmed from the data sheet assumes


def closeloop(args):
    """Close the loop: identify B from one run of a controller that
    assumes the wrong backlash, retune and switch with the estimate, and measure how much
    of the RMSE lost to the wrong B_hat comes back.

    The plant has B_true in {0.3, 1, 3} mm; the controllers were set up with the preset's
    B_hat = 0.1 mm. The identification experiment is one 20 s run of the paper's reference
    with the switched controller (B_hat = 0.1 mm), recorded with noise (1e-4, 1e-3) rad and
    4096-count encoders (one seed); ``identify`` fits B knowing the gains it ran with
    (B_hat = 0.1 mm included), from B0 = 0.4 mm as in the benchmark. Then, on the true
    plant, for the switched controller and the backlash inverse (the scheme whose
    feed-forward uses B_hat most): RMSE with B_hat = 0.1 mm (wrong), with B_hat = the
    estimate, with B_hat = B_true, and with the gains retuned for the estimate (pidtune
    with the project's design rule on the plant with B = B_hat). Recovered:
    (RMSE_wrong - RMSE_estimate) / (RMSE_wrong - RMSE_true).

    A second table: ``identify`` on a run of the backlash inverse itself with the wrong
    B_hat (the loop chatters across the gap; what the fit makes of it)."""
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_final = _horizon(args)
    g0 = jaxsim.Gains.default()
    wrong = dataclasses.replace(g0, B_hat=jnp.asarray(B_NOMINAL))
    header = ["B_true [mm]", "controller", "B_hat identified [mm]", "std [mm]", "error [%]", "RMSE drive-only [rad]",
              "RMSE B_hat = 0.1 mm [rad]", "RMSE B_hat identified [rad]", "RMSE B_hat = B_true [rad]",
              "RMSE identified + pidtune retuned [rad]", "lost to wrong B_hat [%]", "recovered [%]",
              "recovered, retuned [%]"]
    header2 = ["B_true [mm]", "experiment", "gap crossings (data)", "B_hat identified [mm]", "std [mm]", "error [%]",
               "status", "loss", "misfit theta1, theta_p", "identify time [s]"]
    rows, rows2, bars = [], [], []
    truths = TRUE_B[2:3] if args.quick else TRUE_B[1:]
    for i, B in enumerate(truths):
        plant = jaxsim.Params.default(B=B)
        ests = {}
        for j, ctrl in enumerate(("switched", "backlash_inverse")):
            exp = jaxsim.simulate(plant, wrong, t_final=t_final, controller=ctrl)
            meas = measured_data(exp, NOISE_THETA1["low"], NOISE_THETA_P["low"], 1, seed0=5000 + 10 * i + j)
            res, wall = _identify(meas, gains=wrong, controller=ctrl)
            b_id, sd = float(res.estimates["B"][0]), float(res.std["B"][0])
            ests[ctrl] = b_id, sd
            rows2.append([f"{B * 1e3:g}", f"{ctrl}, B_hat = 0.1 mm", int(res.gap_crossings[0]), b_id * 1e3, sd * 1e3,
                          100 * (b_id / B - 1), str(res.status[0]), float(res.loss[0]),
                          f"{float(res.misfit['theta1'][0]):.3g}, {float(res.misfit['theta_p'][0]):.3g}", round(wall, 1)])
            print(f"  closeloop: B = {B * 1e3:g} mm, identified from a {ctrl} run: {b_id * 1e3:.6g} +- {sd * 1e3:.2g} mm "
                  f"({res.status[0]}, {int(res.gap_crossings[0])} crossings); {wall:.1f} s", flush=True)
        b_id, sd = ests["switched"]
        # Retune for the estimate: the project's design rule on the plant with B = B_hat.
        retuned, _ = jaxsim.pidtune_modes(dataclasses.replace(plant, B=jnp.asarray(b_id)), **jaxsim.DEFAULT_GAINS_DESIGN)
        rd = float(jaxsim.rmse(jaxsim.simulate(plant, g0, t_final=t_final, controller="drive_only")))
        for ctrl in ("switched", "backlash_inverse"):
            # The gains on the true plant, one batch: wrong, identified, true, identified + retuned.
            b_hats = np.array([B_NOMINAL, b_id, B, b_id])
            kp, ki, kd = (np.stack([np.asarray(getattr(g0, k))] * 3 + [np.asarray(getattr(retuned, k))])
                          for k in ("kp", "ki", "kd"))
            gains = jaxsim.Gains.from_arrays(kp, ki, kd, float(g0.N), B_hat=b_hats)
            rm = np.asarray(jaxsim.rmse(jaxsim.simulate(plant, gains, t_final=t_final, controller=ctrl)))
            lost = rm[0] - rm[2]
            rec = lambda r: 100 * (rm[0] - r) / lost if abs(lost) > 0 else float("nan")
            rows.append([f"{B * 1e3:g}", ctrl, b_id * 1e3, sd * 1e3, 100 * (b_id / B - 1), rd, rm[0], rm[1], rm[2],
                         rm[3], 100 * lost / rm[2], rec(rm[1]), rec(rm[3])])
            bars.append((f"{B * 1e3:g} mm\n{ctrl.replace('_', ' ')}", rd, rm))
            print(f"  closeloop: B = {B * 1e3:g} mm, {ctrl}: RMSE wrong {rm[0]:.5f}, identified {rm[1]:.5f}, true "
                  f"{rm[2]:.5f}, retuned {rm[3]:.5f} rad", flush=True)
    print(_report.write_table(os.path.join(args.out, "closeloop"), header, rows))
    print(_report.write_table(os.path.join(args.out, "closeloop_experiments"), header2, rows2))
    fig, ax = plt.subplots(figsize=(10, 4.5), constrained_layout=True)
    labels = ("drive-only", "B̂ = 0.1 mm (wrong)", "B̂ identified", "B̂ = B_true", "identified + retuned")
    w = 0.16
    for k, (name, rd, rm) in enumerate(bars):
        for c, v in enumerate((rd, *rm)):
            ax.bar(k + (c - 2) * w, v, w, color=f"C{c}", label=labels[c] if k == 0 else None)
    ax.set_xticks(range(len(bars)), [b[0] for b in bars], fontsize=8)
    lo = min(min(b[1], *b[2]) for b in bars)
    ax.set_ylim(0.9 * lo, None)
    ax.set(ylabel="RMSE of θ1 on the true plant [rad]",
           title="B identified from one switched run with B̂ = 0.1 mm, then each controller switched with the estimate")
    ax.legend(fontsize=8, ncol=5, loc="upper center")
    ax.grid(axis="y", alpha=0.3)
    path = os.path.join(args.out, "closeloop.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"  wrote {path}")


PARTS = {"benchmark": benchmark, "figure": figure, "jacobian": jacobian, "landscape": landscape, "mismatch": mismatch,
         "mismatch_fine": mismatch_fine, "quantisation": quantisation, "joint": joint, "square": square,
         "closeloop": closeloop}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    raise SystemExit(run(parser.parse_args()))
