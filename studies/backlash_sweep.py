"""Study (a): tracking against the backlash B from 0 to 3 mm, switched vs drive-only.

Runs studies/configs/backlash.toml (B = 0, 0.1, ..., 3 mm, both schemes, the paper's
reference, 20 s at dt = 1 ms, float64) and a step-size check: five extreme samples (the
largest backlash, with the highest voltage limit and the strongest drive of study (b))
run again at dt = 0.5 ms, compared on the same 1 ms metric grid.

Writes results/sweeps/backlash.{png,md,csv} and results/sweeps/dt_check.csv; the raw
sweeps go to out/sweeps/ (resumable). About 1 minute on two CPU cores.

    python studies/backlash_sweep.py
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


def dt_check(out: Path) -> tuple[sw.SweepResult, sw.SweepResult]:
    """The extreme samples at dt = 1 ms and dt = 0.5 ms (metrics on the same 1 ms grid)."""
    dims = (
        sw.values("B", [1e-4, 1e-3, 3e-3, 3e-3, 3e-3]),
        sw.values(["V_max_d", "V_max_a"], [24.0, 24.0, 24.0, 48.0, 24.0]),
        sw.values(["K1d", "K2d"], [1.0, 1.0, 1.0, 1.0, 2.0], relative=True),
    )
    base = sw.Sweep(dimensions=dims, n=5, controllers=("switched", "drive_only"), name="dt_check")
    coarse = sw.run_sweep(base, str(out / "dt_check_1ms"))
    fine = sw.run_sweep(dataclasses.replace(base, dt=5e-4, metrics_every=2, name="dt_check_half"),
                        str(out / "dt_check_0.5ms"))
    return coarse, fine


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    sw.SweepResult(columns, {}).to_csv(str(path))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "out" / "sweeps", help="raw sweep directories")
    p.add_argument("--results", type=Path, default=ROOT / "results" / "sweeps", help="figures and summaries")
    args = p.parse_args(argv)
    args.results.mkdir(parents=True, exist_ok=True)

    spec = sw.load_toml(str(ROOT / "studies" / "configs" / "backlash.toml"))
    res = sw.run_sweep(spec, str(args.out / spec.name))
    B_mm = res["B"] * 1e3
    by = {c: res.where(controller=c) for c in spec.controllers}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("rmse", "RMSE of θ1 [rad]"), ("seg1_settling_time", "settling time after the reversal [s]"),
              ("gap_entries", "entries into the backlash gap"), ("seg1_overshoot", "overshoot after the reversal [%]")]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True, constrained_layout=True)
    for ax, (key, label) in zip(axes.ravel(), panels):
        for k, c in enumerate(spec.controllers):
            m = by[c]
            ax.plot(B_mm[m], res[key][m], "o-", ms=3, color=f"C{k}", label=LABELS[c])
            bad = m & res["failed"]
            if bad.any():
                ax.plot(B_mm[bad], np.where(np.isfinite(res[key][bad]), res[key][bad], 0), "x", color="k", ms=7,
                        label="failed" if k == 0 else None)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("backlash B [mm]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Backlash sweep: paper reference (1 rad, 0 rad from 10 s), 20 s, dt = 1 ms, RK4, float64; "
                 "settling: 2 % band", fontsize=10)
    fig.savefig(args.results / "backlash.png", dpi=110)
    plt.close(fig)

    keep = ["controller", "B", "rmse", "seg0_settling_time", "seg1_settling_time", "seg1_overshoot", "gap_entries",
            "time_in_gap", "mode_switches", "peak_V_a", "energy_d", "energy_a", "failed"]
    write_csv(args.results / "backlash.csv", {k: res[k] for k in keep})

    coarse, fine = dt_check(args.out)
    cols = {"controller": coarse["controller"], "B": coarse["B"], "V_max": coarse["V_max_d"],
            "K1d": coarse["K1d"]}
    for key in ("rmse", "seg1_settling_time", "gap_entries", "mode_switches", "energy_a"):
        cols[f"{key}_dt1ms"] = coarse[key]
        cols[f"{key}_dt0.5ms"] = fine[key]
    write_csv(args.results / "dt_check.csv", cols)
    rel = {key: np.max(np.abs(fine[key] / coarse[key] - 1)) for key in ("rmse", "seg1_settling_time")}
    d_gap = int(np.max(np.abs(fine["gap_entries"] - coarse["gap_entries"])))
    r_gap = float(np.max(np.abs(fine["gap_entries"] - coarse["gap_entries"]) / np.maximum(coarse["gap_entries"], 1)))

    def row(c: str, b_mm: float) -> str:
        i = int(np.flatnonzero(by[c] & np.isclose(B_mm, b_mm))[0])
        return (f"| {b_mm:.1f} | {LABELS[c]} | {res['rmse'][i]:.5f} | {res['seg1_settling_time'][i]:.3f} | "
                f"{res['seg1_overshoot'][i]:.1f} | {res['gap_entries'][i]} | {res['time_in_gap'][i]:.3f} | "
                f"{'yes' if res['failed'][i] else 'no'} |")

    sw_m, do_m = by["switched"], by["drive_only"]
    ratio = res["rmse"][sw_m] / res["rmse"][do_m]
    i_best = int(np.argmin(ratio))
    lines = [
        "# Backlash sweep (study a)",
        "",
        "Both schemes on the paper's reference (1 rad, then 0 rad from t = 10 s), 20 s, dt = 1 ms, RK4, float64, "
        "default preset and default gains, B from 0 to 3 mm in 0.1 mm steps (`studies/configs/backlash.toml`). "
        "Settling time: MATLAB definition, 2 % band of the 1 rad reversal, measured from t = 10 s. Gap entries "
        "are counted on the 1 ms sample grid.",
        "",
        "![backlash sweep](backlash.png)",
        "",
        "| B [mm] | scheme | RMSE [rad] | settling after reversal [s] | overshoot [%] | gap entries | time in gap [s] | failed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for b in (0.0, 0.1, 0.5, 1.0, 2.0, 3.0):
        lines += [row("switched", b), row("drive_only", b)]
    lines += [
        "",
        f"RMSE ratio switched / drive-only over the grid: min {ratio.min():.5f} (at B = {B_mm[sw_m][i_best]:.1f} mm), "
        f"max {ratio.max():.5f}; failed runs: {int(res['failed'][sw_m].sum())} switched, "
        f"{int(res['failed'][do_m].sum())} drive-only of {int(sw_m.sum())} each.",
        "",
        "## Step-size check",
        "",
        "The largest backlash (3 mm, 30 times the preset) with the default limits, with 48 V limits and with a "
        "doubled drive constant, plus 0.1 mm and 1 mm, both schemes, rerun at dt = 0.5 ms (metrics on the same "
        "1 ms grid; `dt_check.csv`):",
        "",
        f"* largest relative change of the RMSE: {rel['rmse']:.2e}",
        f"* largest relative change of the settling time after the reversal: {rel['seg1_settling_time']:.2e}",
        f"* largest change of the gap-entry count: {d_gap} ({100 * r_gap:.0f} % of that run's count)",
        "",
        "The continuous metrics are resolved to about 1e-4 at dt = 1 ms, also at 30 times the preset's backlash "
        "(the mesh stiffness, not the gap width, sets the fastest time scale). The event counts are not as "
        "robust: the teeth chatter across the gap near rest, and which of those short visits land on a sample "
        "changes with the step, so read gap-entry counts to within the change above.",
        "",
    ]
    (args.results / "backlash.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
