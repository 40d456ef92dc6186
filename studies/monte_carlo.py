"""Study (c): Monte Carlo over +-20 % uncertainty of every physical parameter.

Runs studies/configs/monte_carlo.toml: 4096 parameter sets, each physical parameter
uniform within +-20 % of the preset (independently; one constant K1 = K2 per motor), the
same sets under both schemes (common random numbers), the paper's reference, 20 s at
dt = 1 ms, float64, default gains. Reports per scheme the RMSE distribution, the failure
probability (with a 95 % Wilson interval) and its causes, mean and CVaR(95 %) of the
RMSE, the paired RMSE difference, and which parameters the RMSE and the failures follow
(Spearman rank correlation; failure rates in the extreme fifths of each factor).

Writes results/sweeps/monte_carlo.{png,md} and monte_carlo_summary.csv; the raw sweep
(8192 runs, ~5 MB CSV) goes to out/sweeps/monte_carlo/ (resumable: rerun to continue).
About 1.5 minutes on two CPU cores.

    python studies/monte_carlo.py            # --n 512 for a quick look
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxsim import sweep as sw  # noqa: E402

LABELS = {"switched": "switched drive / anti-drive", "drive_only": "drive only"}


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (no ties in continuous draws)."""
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=None, help="parameter sets (default: the config's 4096)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "sweeps", help="raw sweep directories")
    p.add_argument("--results", type=Path, default=ROOT / "results" / "sweeps", help="figures and summaries")
    args = p.parse_args(argv)
    args.results.mkdir(parents=True, exist_ok=True)

    spec = sw.load_toml(str(ROOT / "studies" / "configs" / "monte_carlo.toml"))
    if args.n:
        spec = dataclasses.replace(spec, n=args.n, name=f"monte_carlo_n{args.n}")
    res = sw.run_sweep(spec, str(args.out / spec.name))
    base = sw.base_values(spec)
    fields = [f for f in sw.PHYSICAL_FIELDS if f in res]
    m = {c: res.where(controller=c) for c in spec.controllers}
    stats = {c: sw.risk_summary(res, "rmse", m[c]) for c in spec.controllers}

    # Paired comparison: row k of each scheme is the same parameter set.
    r_sw, r_do = res["rmse"][m["switched"]], res["rmse"][m["drive_only"]]
    f_sw, f_do = res["failed"][m["switched"]], res["failed"][m["drive_only"]]
    both = np.isfinite(r_sw) & np.isfinite(r_do)
    d = (r_sw - r_do)[both]
    ok_both = ~f_sw & ~f_do
    s_sw, s_do = res["seg1_settling_time"][m["switched"]], res["seg1_settling_time"][m["drive_only"]]
    ds = (s_sw - s_do)[ok_both]

    # Sensitivities (switched scheme): rank correlation of the RMSE with each factor, and
    # the failure rate among the lowest and highest fifth of each factor.
    fac = {f: res[f][m["switched"]] / base[f] for f in fields}
    tied = {"K1d": "K1d=K2d", "K1a": "K1a=K2a"}  # one draw each: list the motor constant once
    sens = []
    for f in fields:
        if f in ("K2d", "K2a"):
            continue
        x = fac[f]
        q1, q4 = np.quantile(x, [0.2, 0.8])
        sens.append((tied.get(f, f), spearman(x[np.isfinite(r_sw)], r_sw[np.isfinite(r_sw)]),
                     float(f_sw[x <= q1].mean()), float(f_sw[x >= q4].mean())))
    sens.sort(key=lambda s: -abs(s[1]))
    by_fail = sorted(sens, key=lambda s: -abs(s[3] - s[2]))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), constrained_layout=True)
    ax = axes[0, 0]
    finite = np.concatenate([r_sw[np.isfinite(r_sw)], r_do[np.isfinite(r_do)]])
    bins = np.geomspace(finite.min(), finite.max(), 60)
    for k, c in enumerate(spec.controllers):
        x = res["rmse"][m[c]]
        ax.hist(x[np.isfinite(x)], bins=bins, histtype="step", lw=1.4, color=f"C{k}", label=LABELS[c])
        ax.axvline(stats[c]["mean"], color=f"C{k}", ls="--", lw=1)
        ax.axvline(stats[c]["cvar"], color=f"C{k}", ls=":", lw=1.5)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("RMSE of θ1 [rad]")
    ax.set_ylabel("runs")
    ax.set_title("RMSE distribution (dashed: mean, dotted: CVaR 95 %)", fontsize=10)
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    # Settling after the reversal, pairwise; a run that has not settled by 20 s is drawn
    # at the top (10.5 s), so the points off the diagonal on top are the switched-only
    # "not settled" failures.
    cap = 10.5
    xs, ys = np.where(np.isnan(s_do), cap, s_do), np.where(np.isnan(s_sw), cap, s_sw)
    lost_any = res["lost"][m["switched"]] | res["lost"][m["drive_only"]] | res["diverged"][m["switched"]]
    ax.plot(xs[~lost_any], ys[~lost_any], ".", ms=2.5, color="C0", alpha=0.5, label="parameter set")
    ax.plot(xs[f_sw & ~lost_any], ys[f_sw & ~lost_any], "x", ms=4, color="C3",
            label="switched not settled by 20 s (drawn at 10.5 s)")
    lim = [np.nanmin(np.r_[xs, ys]) * 0.98, cap * 1.01]
    ax.plot(lim, lim, "k-", lw=0.8)
    ax.set_xlim(lim)
    ax.set_ylim(lim)
    ax.set_xlabel("drive only: settling after the reversal [s]")
    ax.set_ylabel("switched: settling after the reversal [s]")
    ax.set_title(f"settling pairwise, below the diagonal: anti-drive faster ({int(lost_any.sum())} lost sets left out)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax = axes[1, 0]
    ax.hist(d, bins=80, color="C2")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("RMSE switched - RMSE drive-only, same parameter set [rad]")
    ax.set_ylabel("parameter sets")
    ax.set_title(f"paired difference: switched lower in {100 * np.mean(d < 0):.1f} % of the sets", fontsize=10)
    ax = axes[1, 1]
    names = [s[0] for s in sens]
    ax.barh(range(len(names)), [s[1] for s in sens], color=["C3" if s[1] > 0 else "C0" for s in sens])
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.invert_yaxis()
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("Spearman correlation of the RMSE with the parameter (switched)")
    ax.set_title("what the RMSE follows", fontsize=10)
    fig.suptitle(f"Monte Carlo, {spec.n} parameter sets, every physical parameter uniform in +-20 %: paper "
                 "reference, 20 s, dt = 1 ms, RK4, float64", fontsize=10)
    fig.savefig(args.results / f"{spec.name}.png", dpi=100)
    plt.close(fig)

    cols = {"controller": np.asarray(spec.controllers)}
    for key in ("n", "n_failed", "p_failed", "p_failed_lo", "p_failed_hi", "n_diverged", "mean", "std", "median",
                "p95", "cvar", "max"):
        cols[key] = np.asarray([stats[c][key] for c in spec.controllers])
    for cause in ("lost", "not_settled"):
        cols[f"n_{cause}"] = np.asarray([int(res[cause][m[c]].sum()) for c in spec.controllers])
    cols["settling_after_reversal_median"] = np.asarray(
        [float(np.median(res["seg1_settling_time"][m[c] & ~res["failed"]])) for c in spec.controllers])
    sw.SweepResult(cols, {}).to_csv(str(args.results / f"{spec.name}_summary.csv"))

    lines = [
        f"# Monte Carlo robustness (study c): {spec.n} parameter sets", "",
        "Every physical parameter (m, l, J_s, J_p, r1, r2, K, C, B, R_d, L_d, R_a, L_a and one motor constant "
        "K1 = K2 per motor) uniform within +-20 % of the preset, independently; the same sets under both schemes; "
        "paper reference, 20 s, dt = 1 ms, RK4, float64, default gains (`studies/configs/monte_carlo.toml`, "
        f"seed {spec.seed}). A run fails if it diverges, if |θ1 - r| ever exceeds π/2 (lost), or if it is still "
        "outside the 2 % band of the reversal at 20 s (not settled). RMSE statistics are over all runs that did "
        "not diverge; CVaR(95 %) is the mean of the worst 5 %.", "",
        f"![Monte Carlo]({spec.name}.png)", "",
        "| scheme | runs | failed | P(failed) [95 % CI] | lost / not settled / diverged | RMSE mean [rad] | median | "
        "p95 | CVaR95 [rad] | settling after reversal, median [s] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, c in enumerate(spec.controllers):
        s = stats[c]
        lines.append(
            f"| {LABELS[c]} | {s['n']} | {s['n_failed']} | {s['p_failed']:.4f} [{s['p_failed_lo']:.4f}, "
            f"{s['p_failed_hi']:.4f}] | {cols['n_lost'][k]} / {cols['n_not_settled'][k]} / {s['n_diverged']} | "
            f"{s['mean']:.5f} | {s['median']:.5f} | {s['p95']:.5f} | {s['cvar']:.5f} | "
            f"{cols['settling_after_reversal_median'][k]:.3f} |")
    lines += [
        "",
        f"Paired (same parameter set): the switched scheme has the lower RMSE in {100 * np.mean(d < 0):.1f} % of "
        f"the {d.size} sets; mean difference {d.mean():.2e} rad, median {np.median(d):.2e} rad, 5-95 % range "
        f"[{np.quantile(d, 0.05):.2e}, {np.quantile(d, 0.95):.2e}] rad. Where both succeed ({int(ok_both.sum())} "
        f"sets) the settling time after the reversal is shorter with the anti-drive in {100 * np.mean(ds < 0):.1f} % "
        f"of them (median difference {np.median(ds):.3f} s). Failures: {int(np.sum(f_sw & f_do))} sets fail under "
        f"both schemes, {int(np.sum(f_do & ~f_sw))} only under drive-only, {int(np.sum(f_sw & ~f_do))} only "
        "under the switched scheme.",
        "",
        f"Of the {int(np.sum(f_sw & ~f_do))} sets that fail only under the switched scheme, "
        f"{int(np.sum(f_sw & ~f_do & res['not_settled'][m['switched']]))} are 'not settled'. There drive-only settles "
        f"{np.nanmin(s_do[f_sw & ~f_do]):.2f} to {np.nanmax(s_do[f_sw & ~f_do]):.2f} s after the reversal (the "
        "window is 10 s): they are the slowest runs, where the anti-drive no longer shortens the settling but "
        "lengthens it past the end of the window.",
        "",
        "What the RMSE follows (switched; Spearman rank correlation with the parameter factor): "
        + ", ".join(f"{f} {r:+.2f}" for f, r, _, _ in sens[:5]) + ".",
        "",
        "What the failures follow (switched; failure rate among the lowest / highest fifth of the factor): "
        + ", ".join(f"{f} {100 * lo:.1f} % / {100 * hi:.1f} %" for f, _, lo, hi in by_fail[:4]) + ".",
        "",
    ]
    (args.results / f"{spec.name}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
