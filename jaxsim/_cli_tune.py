"""``jaxsim tune``: tune the nine switched-PID gains by gradient descent through the loop.

Starts from ``Gains.default()`` on the default preset with the backlash drawn
log-uniformly from ``--backlash LO HI`` [m] (``--plants`` of them, seeded), minimises the
mean (or CVaR, or max) RMSE over the paper's reference with Adam on log-gains, prints
progress, and writes the tuned gains (``gains.json``, the ``Gains.to_flat`` table form)
and the optimiser history (``history.csv``) to ``--out``.
"""

from __future__ import annotations

import argparse
import math
import os


OUTPUTS = ("gains.json", "history.csv")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .cli import add_force_argument

    parser.add_argument("--out", default="out/tune", help="output folder (default: out/tune)")
    add_force_argument(parser, OUTPUTS)
    parser.add_argument("--steps", type=int, default=40, help="Adam steps (default 40)")
    parser.add_argument("--lr", type=float, default=0.1, help="learning rate on log-gains (default 0.1)")
    parser.add_argument("--plants", type=int, default=16, help="plants in the training batch (default 16)")
    parser.add_argument("--backlash", type=float, nargs=2, default=(2.5e-5, 4e-4), metavar=("LO", "HI"),
                        help="log-uniform range of the backlash B [m] (default 2.5e-5 4e-4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the backlash draws (default 0)")
    parser.add_argument("--t-final", type=float, default=20.0, help="horizon [s] (default 20)")
    parser.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    parser.add_argument("--risk", choices=("mean", "cvar", "max"), default="mean",
                        help="aggregation of the per-plant RMSE (default mean)")
    parser.add_argument("--alpha", type=float, default=0.8, help="CVaR level (default 0.8: the worst 20 %%)")
    parser.add_argument("--mask", default="all", help="free gains: all, drive, anti_drive, or e.g. kp0,kd0")
    parser.add_argument("--gradient", choices=("reverse", "forward"), default="reverse")
    parser.add_argument("--float32", action="store_true", help="float32 (default float64)")


def check_args(args: argparse.Namespace) -> None:
    """Reject bad option values before anything is computed (``jaxsim.cli.UsageError``)."""
    from .cli import UsageError, check_horizon, check_int, check_number

    check_int("--steps", args.steps, 0)
    check_number("--lr", args.lr, "log-gain/step", positive=True)
    check_int("--plants", args.plants, 1)
    check_int("--seed", args.seed, 0)
    lo, hi = args.backlash
    check_number("--backlash LO", lo, "m", positive=True)
    check_number("--backlash HI", hi, "m", positive=True)
    if not lo <= hi:
        raise UsageError(f"--backlash needs LO <= HI [m], got {lo:g} {hi:g}")
    check_horizon(args.t_final, args.dt)
    if not (math.isfinite(args.alpha) and 0.0 <= args.alpha < 1.0):
        raise UsageError(f"--alpha is a CVaR confidence level in [0, 1) (0.8: the worst 20 %), got {args.alpha!r}")
    from ._tuning import gain_mask

    try:
        gain_mask(args.mask)
    except ValueError as err:
        raise UsageError(f"--mask {args.mask!r}: {err}") from None


def write_history(path: str, h) -> None:
    """A tuning history as CSV, one row per step, the floats in full precision (the repr
    of a Python float: a numpy scalar's would read ``np.float64(...)``)."""
    with open(path, "w") as fh:
        fh.write("step,loss_rad,rmse_mean_rad,grad_norm,n_diverged,wall_time_s\n")
        for k in range(len(h.loss)):
            fh.write(f"{k},{float(h.loss[k])!r},{float(h.rmse_mean[k])!r},{float(h.grad_norm[k])!r},"
                     f"{int(h.n_diverged[k])},{float(h.wall_time[k]):.3f}\n")


def run(args: argparse.Namespace) -> int:
    from .cli import prepare_out_dir, write_json

    check_args(args)
    prepare_out_dir(args.out, command="tune", outputs=OUTPUTS, force=args.force)
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import dataclasses

    import numpy as np

    from . import Params
    from ._tuning import tune

    lo, hi = args.backlash
    rng = np.random.default_rng(args.seed)
    base = Params.default()
    b = np.exp(rng.uniform(np.log(lo), np.log(hi), args.plants))
    params = dataclasses.replace(base, B=jax.numpy.asarray(b, base.m.dtype))
    print(f"jaxsim tune: {args.plants} plants, B ~ LogUniform[{lo:g}, {hi:g}] m (seed {args.seed}), "
          f"{args.t_final:g} s paper reference, RK4 dt = {args.dt:g} s, {base.m.dtype}, loss = {args.risk} RMSE")
    res = tune(params, steps=args.steps, learning_rate=args.lr, mask=args.mask, gradient=args.gradient,
               risk=args.risk, cvar_alpha=args.alpha, t_final=args.t_final, dt=args.dt, checkpoint=True,
               verbose=max(1, args.steps // 10))
    flat = {k: float(v) for k, v in res.gains.to_flat().items()}
    # Strict JSON (a NaN loss as null).
    write_json(os.path.join(args.out, "gains.json"), {"gains": flat, "loss_rad": float(res.loss),
                                                       "initial_loss_rad": float(res.initial_loss),
                                                       "method": res.method})
    write_history(os.path.join(args.out, "history.csv"), res.history)
    print(f"loss {res.initial_loss:.6f} -> {res.loss:.6f} rad; wrote {args.out}/gains.json and history.csv")
    return 0
