"""``jaxsim simulate``: one closed-loop run per controller on the default preset.

Prints the metrics of the switched drive / anti-drive PID and of the drive-only PID side by
side, and writes ``simulate.png`` (tracking, voltages, mode) and ``metrics.json``.
"""

from __future__ import annotations

import argparse
import os
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out", help="output folder (default: out)")
    parser.add_argument("--t-final", type=float, default=20.0, help="horizon [s] (default 20)")
    parser.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    parser.add_argument("--backlash", type=float, default=None, help="backlash B [m] (default: preset, 1e-4)")
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    parser.add_argument("--no-plot", action="store_true", help="skip the figure")
    from .cli import add_force_argument

    add_force_argument(parser, OUTPUTS)


OUTPUTS = ("metrics.json", "simulate.png")


def check_args(args: argparse.Namespace) -> None:
    """Reject bad option values before anything is computed (``jaxsim.cli.UsageError``)."""
    from .cli import check_horizon, check_number

    check_horizon(args.t_final, args.dt)
    if args.backlash is not None:
        check_number("--backlash", args.backlash, "m", nonnegative=True)


def run(args: argparse.Namespace) -> int:
    from .cli import prepare_out_dir, write_json

    check_args(args)
    prepare_out_dir(args.out, command="simulate", outputs=OUTPUTS, force=args.force)
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from . import Gains, Params, paper_reference, simulate, summarize

    params = Params.default() if args.backlash is None else Params.default(B=args.backlash)
    gains = Gains.default()
    print(f"jaxsim simulate: default preset (B = {float(params.B):g} m), {args.t_final:g} s, "
          f"RK4 dt = {args.dt:g} s, {args.dtype}")
    runs, metrics = {}, {}
    for controller in ("switched", "drive_only"):
        t0 = time.perf_counter()
        traj = simulate(params, gains, paper_reference(), t_final=args.t_final, dt=args.dt, controller=controller)
        traj.x.block_until_ready()
        elapsed = time.perf_counter() - t0
        t0 = time.perf_counter()
        simulate(params, gains, paper_reference(), t_final=args.t_final, dt=args.dt,
                 controller=controller).x.block_until_ready()
        run_time = time.perf_counter() - t0
        print(f"  {controller:10s}: compile + run {elapsed:.2f} s, run {run_time * 1e3:.0f} ms")
        runs[controller] = traj
        metrics[controller] = summarize(traj)
    rows = [k for k in metrics["switched"] if np.ndim(metrics["switched"][k]) == 0]
    print(f"\n  {'metric':34s} {'switched':>12s} {'drive-only':>12s}")
    for k in rows:
        a, b = (float(metrics[c][k]) for c in ("switched", "drive_only"))
        print(f"  {k:34s} {a:12.5g} {b:12.5g}")
    # Strict JSON: a diverged run's NaN metrics are written as null.
    write_json(os.path.join(args.out, "metrics.json"),
               {c: {k: np.asarray(v).tolist() for k, v in m.items()} for c, m in metrics.items()})
    if not args.no_plot:
        from .plotting import plot_runs

        fig = plot_runs({"drive / anti-drive": runs["switched"], "drive only": runs["drive_only"]})
        path = os.path.join(args.out, "simulate.png")
        fig.savefig(path, dpi=110)
        print(f"\n  wrote {path}")
    print(f"  wrote {os.path.join(args.out, 'metrics.json')}")
    return 0
