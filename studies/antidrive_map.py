"""Study (b): where the anti-drive pays off, as maps of switched / drive-only ratios.

Two grids, both schemes on the same samples (studies/configs/antidrive_*.toml), the paper's
reference, 20 s at dt = 1 ms, float64, default gains:

* backlash B (0.1 to 3 mm) x supply voltage limit (3 to 48 V, the same on both motors);
* backlash B x drive motor constant K1d = K2d (0.25 to 2 times the preset's 0.01).

Each cell shows the RMSE ratio and the ratio of the settling times after the reversal,
switched / drive-only (below 1: the anti-drive helps). Cells where a scheme failed
(diverged, lost the pendulum, or not settled by 20 s) are marked.

Writes results/sweeps/antidrive_map.{png,md} and antidrive_{voltage,torque}.csv; raw
sweeps in out/sweeps/ (resumable). About 1 minute on two CPU cores.

    python studies/antidrive_map.py
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxsim import sweep as sw  # noqa: E402

MAPS = {
    "antidrive_voltage": ("V_max_d", "voltage limit V_max [V]", 1.0),
    "antidrive_torque": ("K1d", "drive constant K1d = K2d [N m/A]", 1.0),
}


def grids(res: sw.SweepResult, field: str, key: str):
    """(ny, nx) arrays of one metric per scheme: rows = ``field`` values, columns = B."""
    spec = res.spec
    nb, ny = spec.grid_shape  # B is the first grid axis (outer), the other the second
    out = {}
    for c in spec.controllers:
        m = res.where(controller=c)
        out[c] = res[key][m].reshape(nb, ny).T
    xb = res["B"][res.where(controller=spec.controllers[0])].reshape(nb, ny)[:, 0] * 1e3
    yv = res[field][res.where(controller=spec.controllers[0])].reshape(nb, ny)[0]
    return xb, yv, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "out" / "sweeps", help="raw sweep directories")
    p.add_argument("--results", type=Path, default=ROOT / "results" / "sweeps", help="figures and summaries")
    args = p.parse_args(argv)
    args.results.mkdir(parents=True, exist_ok=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5), constrained_layout=True)
    lines = ["# Where the anti-drive pays off (study b)", "",
             "Ratios switched / drive-only on the same samples (below 1: the anti-drive helps), paper reference, "
             "20 s, dt = 1 ms, RK4, float64, default preset and gains. Settling: MATLAB definition, 2 % band, "
             "after the reversal at t = 10 s. x: at least one scheme failed in that cell (the number is then the "
             "failing schemes: s = switched, d = drive-only).", "", "![anti-drive maps](antidrive_map.png)", ""]
    for row, (name, (field, ylabel, _)) in enumerate(MAPS.items()):
        spec = sw.load_toml(str(ROOT / "studies" / "configs" / f"{name}.toml"))
        res = sw.run_sweep(spec, str(args.out / name))
        keep = ["controller", "B", field, "rmse", "seg1_settling_time", "gap_entries", "peak_V_a", "energy_a",
                "diverged", "lost", "not_settled", "failed"]
        res_cols = {k: res[k] for k in keep}
        sw.SweepResult(res_cols, {}).to_csv(str(args.results / f"{name}.csv"))
        xb, yv, rmse = grids(res, field, "rmse")
        _, _, settle = grids(res, field, "seg1_settling_time")
        _, _, failed = grids(res, field, "failed")
        bad = failed["switched"] | failed["drive_only"]
        ratios = {"RMSE": rmse["switched"] / rmse["drive_only"],
                  "settling time after the reversal": settle["switched"] / settle["drive_only"]}
        for col, (label, r) in enumerate(ratios.items()):
            ax = axes[row, col]
            shown = np.where(bad, np.nan, r)
            finite = shown[np.isfinite(shown)]
            lo, hi = (min(finite.min(), 0.999), max(finite.max(), 1.001)) if finite.size else (0.9, 1.1)
            im = ax.imshow(shown, origin="lower", aspect="auto", cmap="RdBu_r", norm=TwoSlopeNorm(1.0, lo, hi))
            for (iy, ix), v in np.ndenumerate(shown):
                if bad[iy, ix]:
                    who = ("s" if failed["switched"][iy, ix] else "") + ("d" if failed["drive_only"][iy, ix] else "")
                    ax.text(ix, iy, f"x {who}", ha="center", va="center", fontsize=7, color="0.3")
                else:
                    ax.text(ix, iy, f"{v:.3f}", ha="center", va="center", fontsize=6.5)
            ax.set_xticks(range(len(xb)), [f"{b:g}" for b in xb], fontsize=8)
            ax.set_yticks(range(len(yv)), [f"{v:.3g}" for v in yv], fontsize=8)
            ax.set_xlabel("backlash B [mm]")
            ax.set_ylabel(ylabel)
            ax.set_title(f"{label}: switched / drive-only", fontsize=10)
            fig.colorbar(im, ax=ax, shrink=0.85)
        ok = ~bad
        r_rmse, r_set = ratios["RMSE"], ratios["settling time after the reversal"]
        i = np.unravel_index(np.nanargmin(np.where(ok, r_rmse, np.nan)), r_rmse.shape)
        j = np.unravel_index(np.nanargmin(np.where(ok, r_set, np.nan)), r_set.shape)
        rescued = failed["drive_only"] & ~failed["switched"]
        lost_by = failed["switched"] & ~failed["drive_only"]
        lines += [
            f"## B x {ylabel}", "",
            f"* {int(ok.sum())} of {ok.size} cells with both schemes successful; RMSE ratio there from "
            f"{np.nanmin(np.where(ok, r_rmse, np.nan)):.4f} (B = {xb[i[1]]:g} mm, {yv[i[0]]:.3g}) to "
            f"{np.nanmax(np.where(ok, r_rmse, np.nan)):.4f}; settling ratio from "
            f"{np.nanmin(np.where(ok, r_set, np.nan)):.4f} (B = {xb[j[1]]:g} mm, {yv[j[0]]:.3g}) to "
            f"{np.nanmax(np.where(ok, r_set, np.nan)):.4f}.",
            f"* cells where the anti-drive improves the RMSE by more than 1 %: {int(np.sum(ok & (r_rmse < 0.99)))}; "
            f"the settling time by more than 1 %: {int(np.sum(ok & (r_set < 0.99)))}.",
            f"* cells where drive-only fails and the switched scheme does not: {int(rescued.sum())}; the reverse: "
            f"{int(lost_by.sum())}; both fail: {int(np.sum(failed['switched'] & failed['drive_only']))} "
            f"(runs: {int(res['lost'].sum())} lost the pendulum, {int(res['not_settled'].sum())} not settled by "
            f"20 s, {int(res['diverged'].sum())} diverged).",
            "",
        ]
    fig.suptitle("Anti-drive payoff maps: paper reference, 20 s, dt = 1 ms, RK4, float64 (blue: switched better)",
                 fontsize=10)
    fig.savefig(args.results / "antidrive_map.png", dpi=100)
    plt.close(fig)
    (args.results / "antidrive_map.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
