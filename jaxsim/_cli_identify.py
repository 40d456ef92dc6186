"""``jaxsim identify``: estimate plant parameters (the backlash B first) from a measured run.

Reads a CSV of one closed-loop experiment (columns ``t`` [s], ``theta1`` [rad],
``theta_p`` [rad], ``ref`` [rad]; a unit in brackets after a name, ``t [s]``, is allowed),
fits the ``Params`` fields named by ``--fit`` with ``jaxsim.identify`` on the default preset
(fields overridden with ``--param NAME=VALUE``: the known plant and the initial guesses)
and the default gains (or a ``gains.json`` as ``jaxsim tune`` writes it), and writes to
``--out``:

* ``identify.json``: estimates, standard deviations, 95 % intervals (likelihood ratio, and
  Wald beside them) and fit diagnostics
  (``IdentifyResult.summary()``) plus the settings;
* ``identify_fit.png``: measured and fitted theta1 and theta_p, and the residuals.

Every error in the input is one ``ValueError`` line.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os

from ._control import CONTROLLERS

COLUMNS = ("t", "theta1", "theta_p", "ref")
MISFIT_WARNING = 20.0
"""Residual RMS over the data's own noise level above which the command warns."""
"""CSV columns, in SI units: t [s], theta1 [rad], theta_p [rad], ref [rad]."""


OUTPUTS = ("identify.json",)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="CSV with columns t [s], theta1 [rad], theta_p [rad], ref [rad]")
    parser.add_argument("--fit", default="B", help="Params fields to estimate, comma-separated (default: B)")
    parser.add_argument("--out", default="out/identify", help="output folder (default: out/identify)")
    from .cli import add_force_argument

    add_force_argument(parser, OUTPUTS)
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="override a field of the default preset [SI], e.g. --param B=2e-4 (the initial "
                             "guess of a fitted field, the known value of the others); repeatable")
    parser.add_argument("--gains", default=None, metavar="JSON",
                        help="the controller's parameters in the Gains.to_flat table form (kp0 ... kd2, N, Tt, "
                             "B_hat, preload, k_bi; missing ones from Gains.default()), e.g. the gains.json of "
                             "jaxsim tune; give B_hat if the controller ran with its own backlash estimate")
    parser.add_argument("--controller", choices=CONTROLLERS, default="switched",
                        help="the controller that ran (default: switched)")
    parser.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s]; the sample times must be on its grid "
                                                                "(default 1e-3)")
    parser.add_argument("--noise", type=float, nargs=2, default=None, metavar=("S_THETA1", "S_THETA_P"),
                        help="noise scales [rad] of theta1 and theta_p (default: estimated from the data)")
    parser.add_argument("--starts", default=None, metavar="B1,B2,...",
                        help="multi-start values of B [m] (default: 13 values over B0 x 10^[-1.5, 1.5])")
    parser.add_argument("--jacobian-temperature", default="1e-2", metavar="T",
                        help="mode temperature [rad] of the smoothed Jacobian, or 'hard' (default 1e-2; "
                             "docs/identify.md)")
    parser.add_argument("--max-iter", type=int, default=40, help="Levenberg-Marquardt iterations (default 40)")
    parser.add_argument("--no-plot", action="store_true", help="skip the figure")
    parser.add_argument("--verbose", action="store_true", help="one line per iteration")


def read_csv(path: str) -> dict:
    """The measured columns of ``path`` as numpy arrays, keyed by ``COLUMNS``.

    Raises:
        ValueError: if the file cannot be read, a column is missing or a value is not a
            number.
    """
    import numpy as np

    try:
        # utf-8-sig: a spreadsheet's CSV export may start with a byte-order mark.
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except OSError as err:
        raise ValueError(f"{path}: cannot read ({err.strerror})") from None
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: empty file; need a header row with columns {', '.join(COLUMNS)}")
    # "t [s]" -> "t": a unit in brackets may follow the name.
    header = [h.split("[")[0].strip() for h in rows[0]]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; need {', '.join(COLUMNS)} (found {header})")
    if len(rows) < 2:
        raise ValueError(f"{path}: a header row and no data; need samples of {', '.join(COLUMNS)} below it")
    cols = {c: header.index(c) for c in COLUMNS}
    out = {c: np.empty(len(rows) - 1) for c in COLUMNS}
    for i, row in enumerate(rows[1:]):
        for c, j in cols.items():
            try:
                out[c][i] = float(row[j])
            except (IndexError, ValueError):
                raise ValueError(f"{path}, line {i + 2}: column {c!r} is not a number: "
                                 f"{row[j] if j < len(row) else '(missing)'!r}") from None
    return out


def _params(overrides):
    from . import PARAM_FIELDS, Params

    values = {}
    for item in overrides:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in PARAM_FIELDS:
            raise ValueError(f"--param {item!r}: expected NAME=VALUE with NAME one of {', '.join(PARAM_FIELDS)}")
        try:
            values[name] = float(value)
        except ValueError:
            raise ValueError(f"--param {item!r}: {value!r} is not a number") from None
    return Params.default(**values)


def _gains(path):
    from . import Gains

    if path is None:
        return Gains.default()
    try:
        with open(path) as fh:
            data = json.load(fh)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"--gains {path}: cannot read JSON ({err})") from None
    table = data.get("gains", data) if isinstance(data, dict) else None
    if not isinstance(table, dict):
        raise ValueError(f"--gains {path}: expected an object of kp0 ... kd2, N (or {{'gains': {{...}}}})")
    from . import GAIN_FIELDS

    values = {}
    for k, v in table.items():
        if k not in GAIN_FIELDS:
            raise ValueError(f"--gains {path}: unknown field {k!r}; fields: {', '.join(GAIN_FIELDS)}")
        if v is None and k == "B_hat":
            v = float("nan")  # null (strict JSON for NaN): the plant's backlash, as Gains.B_hat = NaN
        # bool is an int to Python: true would read as 1.0.
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"--gains {path}: {k} must be a number, got {json.dumps(v)}")
        values[k] = float(v)
    return Gains.from_flat(values)


def plot_fit(result, measured):
    """Measured vs fitted theta1 and theta_p, and the residuals (an unbatched result).

    Returns:
        A matplotlib Figure with three panels sharing the time axis.
    """
    # Imported here so that the command's other paths never load matplotlib (which falls
    # back to its Agg backend by itself without a display).
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.asarray(measured.t)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
    for ax, col, name in ((axes[0], 0, "pendulum angle θ1 [rad]"), (axes[1], 2, "pinion angle θp [rad]")):
        ax.plot(t, np.asarray(measured.x[:, col]), ".", ms=1.5, color="0.5", label="measured")
        ax.plot(t, np.asarray(result.fitted.x[:, col]), "C0", lw=1.0, label="fitted")
        ax.set_ylabel(name)
    axes[0].plot(t, np.asarray(measured.ref), "k--", lw=0.8, label="reference")
    res = np.asarray(result.residuals)
    rms = result.residual_rms
    axes[2].plot(t, res[:, 1], "C1", lw=0.6, label=f"θp (RMS {float(rms['theta_p']):.3g} rad)")
    axes[2].plot(t, res[:, 0], "C0", lw=0.6, label=f"θ1 (RMS {float(rms['theta1']):.3g} rad)")
    axes[2].set_ylabel("fitted − measured [rad]")
    axes[2].set_xlabel("time t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    est = ", ".join(f"{k} = {float(result.estimates[k]):.5g} ± {float(result.std[k]):.2g}" for k in result.fit)
    fig.suptitle(f"identify: {est} (SI); {int(result.gap_crossings)} gap crossings in the data")
    return fig


def check_args(args: argparse.Namespace) -> None:
    """Option values that can be judged without reading the data (a ``UsageError`` each)."""
    from .cli import UsageError, check_int, check_number

    check_number("--dt", args.dt, "s", positive=True)
    check_int("--max-iter", args.max_iter, 0)
    if args.noise is not None:
        check_number("--noise S_THETA1", args.noise[0], "rad", positive=True)
        check_number("--noise S_THETA_P", args.noise[1], "rad", positive=True)
    for parse, value in ((_params, args.param), (_temperature, args.jacobian_temperature), (_starts, args.starts)):
        try:
            parse(value)
        except ValueError as err:
            raise UsageError(str(err)) from None


def _temperature(text: str):
    """--jacobian-temperature: None for 'hard', else a finite number > 0 [rad]."""
    if text.strip().lower() == "hard":
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"--jacobian-temperature must be a number > 0 [rad] or 'hard', got {text!r}")
    return value


def _starts(text):
    """--starts: None, or {"B": [B1, B2, ...]} [m]."""
    if not text:
        return None
    try:
        return {"B": [float(s) for s in text.split(",") if s.strip()]}
    except ValueError:
        raise ValueError(f"--starts must be comma-separated numbers [m], got {text!r}") from None


def run(args: argparse.Namespace) -> int:
    import jax

    from .cli import prepare_out_dir

    check_args(args)

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from ._identify import identify, measured_trajectory

    params0 = _params(args.param)
    gains = _gains(args.gains)
    temperature = _temperature(args.jacobian_temperature)
    starts = _starts(args.starts)
    data = read_csv(args.data)
    prepare_out_dir(args.out, command="identify", outputs=OUTPUTS, force=args.force)
    measured = measured_trajectory(data["t"], data["theta1"], data["theta_p"], data["ref"])
    noise = None if args.noise is None else {"theta1": args.noise[0], "theta_p": args.noise[1]}
    print(f"jaxsim identify: {args.data}: {len(data['t'])} samples, {data['t'][0]:g} to {data['t'][-1]:g} s; "
          f"fit {args.fit}; RK4 dt = {args.dt:g} s, float64")
    result = identify(measured, params0, fit=args.fit, gains=gains, controller=args.controller, noise=noise,
                      starts=starts, jacobian_temperature=temperature, max_iter=args.max_iter, dt=args.dt,
                      verbose=args.verbose)
    summary = result.summary()
    summary["settings"] = {"data": os.path.abspath(args.data), "controller": args.controller, "dt_s": args.dt,
                           "params0": {k: float(v) for k, v in params0.to_dict().items()},
                           "gains": {k: float(v) for k, v in gains.to_flat().items()}}
    path = os.path.join(args.out, "identify.json")
    with open(path, "w") as fh:
        json.dump(summary, fh, indent=1)
    kind = {"profile": "likelihood ratio", "hull": "hull of likelihood ratio and Wald",
            "wald": "Wald"}[summary["interval_95_kind"]]
    for k in result.fit:
        lo, hi = summary["interval_95"][k]
        print(f"  {k} = {summary['estimates'][k]:.6g} ± {summary['std'][k]:.3g} {summary['units'][k]} "
              f"(95 %, {kind}: {lo:.6g} to {hi:.6g})")
    print(f"  loss {summary['loss']:.4g}, residual RMS theta1 {summary['residual_rms_rad']['theta1']:.3g} rad, "
          f"theta_p {summary['residual_rms_rad']['theta_p']:.3g} rad (misfit {summary['misfit']['theta1']:.3g}, "
          f"{summary['misfit']['theta_p']:.3g}); {summary['gap_crossings']} gap crossings; "
          f"cond(J^T J) {summary['condition_number']:.3g}; {summary['status']} after {summary['iterations']} "
          f"iterations, start {summary['start']}; {summary['wall_time_s']:.1f} s")
    print(f"  wrote {path}")
    if not args.no_plot:
        fig = plot_fit(result, measured)
        png = os.path.join(args.out, "identify_fit.png")
        fig.savefig(png, dpi=110)
        import matplotlib.pyplot as plt

        plt.close(fig)
        print(f"  wrote {png}")
    if not np.all(result.converged):
        print("  warning: the fit did not converge (see status in identify.json)")
    worst = max(summary["misfit"].values())
    if worst > MISFIT_WARNING:
        print(f"  warning: the residuals are {worst:.3g} times the data's own noise level: the model does not "
              f"reproduce the run, so the estimate and its std are not to be trusted (docs/identify.md, misfit)")
    return 0
