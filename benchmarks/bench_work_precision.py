"""Work-precision: error of theta1 against a tight reference versus wall time per simulation.

Contenders, all on the default scenario (20 s, default gains; timing of batched runs on
the gain sweep):

* jaxsim, fixed-step RK4 at several dt, float64 and float32: time per simulation at batch
  1 and at batch 4096 (the batch run's time / 4096);
* scipy ``solve_ivp`` RK45 and LSODA on the closed loop as a reader of the paper would
  write it (``_scipy_loop``: one call, switches as ``if`` statements), several tolerances;
* scipy with every switch event-located (``jaxsim.scipy_sim.simulate_scipy``), LSODA at
  several tolerances;
* diffrax Tsit5 adaptive, if ``bench_diffrax.json`` is in the results folder (its batched
  time per simulation; run bench_diffrax.py first, as run_all.py does).

Error: the largest |theta1 - theta1_ref| [rad] on the 10 ms grid over 20 s, theta1_ref
from ``_common.tight_reference`` (LSODA, rtol 1e-10, event-located; the full run checks it
against DOP853 at rtol 1e-12). Matched accuracy: for each scipy method, the cheapest
tolerance whose error is no larger than jaxsim's (float64, dt = 1 ms); the ratio is that
scipy time over jaxsim's batched time per simulation, i.e. the ratio of simulations/s.

    python benchmarks/bench_work_precision.py            # full sizes (several minutes)
    python benchmarks/bench_work_precision.py --smoke
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import _common as C  # noqa: I001

import numpy as np

import _scipy_loop
from jaxsim import paper_reference
from jaxsim import simulate
from jaxsim.scipy_sim import simulate_scipy

FULL = dict(t_final=C.T_FINAL, dts=[2e-3, 1e-3, 5e-4, 2.5e-4], dtypes=["float64", "float32"], batch=4096, repeats=2,
            scipy_rtols=[1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8], event_rtols=[1e-4, 1e-6, 1e-8], check_tight=True)
SMOKE = dict(t_final=0.02, dts=[1e-3], dtypes=["float64"], batch=2, repeats=1, scipy_rtols=[1e-4], event_rtols=[1e-4],
             check_tight=False)
SAVE_DT = C.DT * C.SAVE_EVERY


def _time_numpy(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def jaxsim_points(cfg: dict, ref: np.ndarray, repeats: int) -> list[dict]:
    rows = []
    for dtype in cfg["dtypes"]:
        p1, g1 = C.default_scenario(1, dtype)
        pb, gb = C.default_scenario(cfg["batch"], dtype)
        for dt in cfg["dts"]:
            save_every = round(SAVE_DT / dt)
            traj = simulate(p1, g1, t_final=cfg["t_final"], dt=dt, save_every=save_every)
            err = C.max_error(traj.x[:, 0], ref)
            f = C.forward_fn(t_final=cfg["t_final"], dt=dt, save_every=save_every)
            r1 = C.compile_and_time(f, p1, g1, repeats=repeats + 1)
            rb = C.compile_and_time(f, pb, gb, repeats=repeats)
            for batch, r in ((1, r1), (cfg["batch"], rb)):
                rows.append({"method": f"jaxsim RK4 {dtype} batch {batch}", "family": "jaxsim", "dtype": dtype,
                             "batch": batch, "setting": f"dt={dt:g}", "dt": dt, "max_theta1_error_rad": err,
                             "s_per_sim": r["min_s"] / batch, "steps": round(cfg["t_final"] / dt)})
            C.say(f"jaxsim {dtype} dt {dt:g}: error {err:.2e} rad, {r1['min_s']:.4f} s at batch 1, "
                  f"{rb['min_s'] / cfg['batch'] * 1e3:.3f} ms/sim at batch {cfg['batch']}")
    return rows


def scipy_points(cfg: dict, params, gains, ref: np.ndarray, repeats: int) -> list[dict]:
    rows = []
    t_eval = np.arange(round(cfg["t_final"] / SAVE_DT) + 1) * SAVE_DT
    pv, gv = C.param_vector(params), C.gain_vector(gains)
    for method in ("RK45", "LSODA"):
        for rtol in cfg["scipy_rtols"]:
            t, (th, nfev) = _time_numpy(lambda: _scipy_loop.solve(pv, gv, t_eval, method=method, rtol=rtol,
                                                                   t_final=cfg["t_final"]), repeats)
            rows.append({"method": f"scipy {method}", "family": "scipy", "setting": f"rtol={rtol:g}", "rtol": rtol,
                         "max_theta1_error_rad": C.max_error(th, ref), "s_per_sim": t, "nfev": int(nfev), "batch": 1})
            C.say(f"scipy {method} rtol {rtol:g}: error {rows[-1]['max_theta1_error_rad']:.2e} rad, {t:.3f} s, "
                  f"{nfev} evaluations")
    for rtol in cfg["event_rtols"]:
        t, res = _time_numpy(lambda: simulate_scipy(params, gains, paper_reference(), t_final=cfg["t_final"],
                                                        t_eval=t_eval, method="LSODA", rtol=rtol, atol=rtol * 1e-2),
                             repeats)
        rows.append({"method": "scipy LSODA + events", "family": "scipy", "setting": f"rtol={rtol:g}", "rtol": rtol,
                     "max_theta1_error_rad": C.max_error(res.x[:, 0], ref), "s_per_sim": t, "nfev": int(res.nfev),
                     "batch": 1})
        C.say(f"scipy LSODA + events rtol {rtol:g}: error {rows[-1]['max_theta1_error_rad']:.2e} rad, {t:.3f} s")
    return rows


def diffrax_points(out_dir: Path) -> list[dict]:
    path = out_dir / "bench_diffrax.json"
    if not path.exists():
        return []
    data = json.loads(path.read_text())
    return [{"method": f"diffrax Tsit5 batch {a['batch']}", "family": "diffrax", "setting": f"rtol={a['rtol']:g}",
             "rtol": a["rtol"], "max_theta1_error_rad": a["max_theta1_error_rad"], "s_per_sim": a["s_per_sim"],
             "batch": a["batch"], "from": "bench_diffrax.json", "load_average": data["machine"]["load_average_1_5_15"]}
            for a in data.get("adaptive", []) if "s_per_sim" in a]


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {"scipy RK45": ("tab:red", "s", "-"), "scipy LSODA": ("tab:orange", "D", "-"),
              "scipy LSODA + events": ("tab:brown", "v", "-")}
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    for method in dict.fromkeys(r["method"] for r in rows):
        pts = sorted((r for r in rows if r["method"] == method and np.isfinite(r["max_theta1_error_rad"])),
                     key=lambda r: r.get("dt", 0) or r.get("rtol", 0))
        if not pts:
            continue
        if method.startswith("jaxsim"):
            color = "tab:blue" if "float64" in method else "tab:cyan"
            marker, ls = ("o", "-") if "batch 1" not in method else ("o", ":")
        elif method.startswith("diffrax"):
            color, marker, ls = "tab:purple", "^", "--"
        else:
            color, marker, ls = styles.get(method, ("gray", "x", "-"))
        ax.plot([r["s_per_sim"] for r in pts], [r["max_theta1_error_rad"] for r in pts], marker=marker, ls=ls,
                color=color, label=method, ms=5)
        if method.startswith("jaxsim") and "float64" in method and "batch 1" not in method:
            for r in pts:
                ax.annotate(r["setting"], (r["s_per_sim"], r["max_theta1_error_rad"]), fontsize=7,
                            textcoords="offset points", xytext=(4, 4))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time per simulation [s] (batched runs: batch time / batch)")
    ax.set_ylabel("max |theta1 - tight reference| [rad]")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    out_dir = Path(args.out) if args.out is not None else C.RESULTS_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    load_start = C.load_average()
    params, gains = C.default_scenario(1, "float64")
    t0 = time.perf_counter()
    ref = C.tight_reference(params, gains, cfg["t_final"])
    tight = {**C.TIGHT, "run_s": time.perf_counter() - t0}
    if cfg["check_tight"]:
        ref2 = C.tight_reference(params, gains, cfg["t_final"], method="DOP853", rtol=1e-12, atol=1e-14)
        tight["max_difference_to_DOP853_rtol1e-12_rad"] = float(np.max(np.abs(ref - ref2)))
        C.say(f"tight reference: LSODA 1e-10 vs DOP853 1e-12 differ by {tight['max_difference_to_DOP853_rtol1e-12_rad']:.1e} rad")

    rows = jaxsim_points(cfg, ref, repeats) + scipy_points(cfg, params, gains, ref, repeats) + diffrax_points(out_dir)

    # Matched accuracy against jaxsim float64, dt = 1 ms, batched.
    jx = next(r for r in rows if r["family"] == "jaxsim" and r["dtype"] == "float64" and r["batch"] == cfg["batch"]
              and abs(r["dt"] - C.DT) < 1e-12)
    matched = {}
    for method in dict.fromkeys(r["method"] for r in rows if r["family"] != "jaxsim"):
        ok = [r for r in rows if r["method"] == method and r["max_theta1_error_rad"] <= jx["max_theta1_error_rad"]]
        if ok:
            best = min(ok, key=lambda r: r["s_per_sim"])
            matched[method] = {"setting": best["setting"], "error_rad": best["max_theta1_error_rad"],
                               "s_per_sim": best["s_per_sim"], "jaxsim_sims_per_s_ratio": best["s_per_sim"] / jx["s_per_sim"]}
        else:
            matched[method] = None
    scipy_matched = [m for k, m in matched.items() if k.startswith("scipy") and m]
    fastest_scipy = min(scipy_matched, key=lambda m: m["s_per_sim"]) if scipy_matched else None
    summary = {"jaxsim": {"error_rad": jx["max_theta1_error_rad"], "s_per_sim": jx["s_per_sim"], "batch": cfg["batch"]},
               "matched": matched, "ratio_vs_fastest_matched_scipy": (fastest_scipy or {}).get("jaxsim_sims_per_s_ratio")}
    for k, m in matched.items():
        C.say(f"matched accuracy vs {k}: " + (f"{m['setting']} ({m['error_rad']:.2e} rad, {m['s_per_sim']:.3g} s/sim): "
                                              f"jaxsim {m['jaxsim_sims_per_s_ratio']:.0f}x the simulations/s" if m else
                                              "no setting reached jaxsim's error"))

    png = out_dir / "work_precision.png"
    m = C.machine_info()
    plot(rows, png, f"default scenario, 20 s; {m['cpu_model']}, {m['cores']} cores, load {m['load_average_1_5_15']}")
    cols = ["method", "setting", "max_theta1_error_rad", "s_per_sim", "nfev"]
    md = ("Error: max |theta1 - reference| over 20 s on the 10 ms grid; reference: scipy LSODA rtol 1e-10, "
          "every switch event-located"
          + (f" (differs from DOP853 at rtol 1e-12 by {tight['max_difference_to_DOP853_rtol1e-12_rad']:.1e} rad)"
             if "max_difference_to_DOP853_rtol1e-12_rad" in tight else "")
          + ". Time: min over repeats; batched rows give batch time / batch.\n\n![work-precision](work_precision.png)\n\n"
          + C.md_table(rows, cols)
          + f"\nMatched accuracy against jaxsim float64, dt = 1 ms, batch {cfg['batch']} "
            f"(error {jx['max_theta1_error_rad']:.2e} rad, {jx['s_per_sim'] * 1e3:.3f} ms per simulation):\n\n"
          + C.md_table([{"alternative": k, **(v or {"setting": "none reached it"})} for k, v in matched.items()],
                       ["alternative", "setting", "error_rad", "s_per_sim", "jaxsim_sims_per_s_ratio"]))
    payload = {"config": cfg, "smoke": args.smoke, "load_average_start": load_start, "tight_reference": tight,
               "rows": rows, "summary": summary, "figure": png.name}
    C.write_results("bench_work_precision", payload, out_dir, md)
    return payload


if __name__ == "__main__":
    main()
