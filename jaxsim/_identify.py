"""Identification of plant parameters (the backlash B first) from measured closed-loop data.

``identify`` fits any subset of ``Params`` fields to recorded pendulum and pinion angles by
nonlinear least squares on the *closed loop*: the controller, its gains, the reference and
the initial state are known, so the simulator reproduces the experiment and only the
fitted fields are free. docs/identify.md gives the method, the measurements behind each
choice and the benchmark.

The pieces, in the order ``identify`` runs them:

1. checks of the data and the arguments (every error a ``ValueError``, before any compute);
2. noise scales per channel (given, or estimated from the data by second differences);
3. a multi-start screen: the loss at every start (a log-spaced grid of B guesses by
   default) in one batched ``simulate``;
4. Levenberg-Marquardt from the best starts, all runs on one batch axis, on log-parameters,
   with the Jacobian by forward mode (``jax.jvp`` over the few log-parameters) through
   ``simulate``; the residual always uses the model as given (the hard switch), the
   Jacobian by default the smoothed switch (``jacobian_temperature``, 1e-2 rad), which
   keeps the sensitivity of the switching times that the hard switch drops;
5. if the noise was estimated: the channel scales re-estimated from the winner's residuals
   and a short refit (so the pooled residual variance of the covariance formula holds);
6. the Gauss-Newton covariance sigma^2 (J^T J)^-1 in log-parameter space, mapped to each
   field by the delta method, and the diagnostics an engineer needs to judge the fit;
7. the likelihood-ratio profile of each field: the hard-switch loss on a grid of
   -32 ... +32 standard deviations along the field's Gauss-Newton ridge. Where a profile
   point fits better than the Levenberg-Marquardt end point, the estimate moves there
   (and the profile is taken again if it moved far). ``IdentifyResult.interval`` reads
   the 95 % likelihood-ratio interval from it: calibrated on the rough loss, where the
   Wald interval value -+ 1.96 std is not, once the data cross the gap 10 times; with
   fewer crossings the default is the hull of both (docs/identify.md, "Intervals").

Batched data: ``measured.x`` may carry leading batch axes (repeated experiments sharing
``t`` and ``ref``, e.g. noise seeds); every dataset gets its own multi-start and its own
Levenberg-Marquardt runs, all on one batch axis of one ``simulate`` call per iteration.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import time
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._control import ANTI_DRIVE_CONTROLLERS, CONTROLLERS
from ._params import PARAM_UNITS, Gains, Params
from ._signals import samples
from ._simulate import DEFAULT_DT, Trajectory, simulate

CHANNELS = ("theta1", "theta_p")
"""The measured channels, in the order of the residual's last axis."""
_STATE_COLUMNS = (0, 2)  # their columns in Trajectory.x

# Simulation options identify fixes itself (from the measured sample times) or takes as
# its own arguments.
_OWN_OPTIONS = ("params", "gains", "reference", "t_final", "save_every", "controller")

# Noise scales are floored here [rad]: noise-free synthetic data would otherwise give a
# zero scale (float64 resolves angles of ~10 rad to ~2e-15 rad).
_NOISE_FLOOR = 1e-12

# Default multi-start grid for B: params0.B times 10^(-1.5 ... 1.5) in 13 log-steps (a
# factor 1.78 apart, 3 decades in all; docs/identify.md, "Multi-start").
_B_START_DECADES = 1.5
_B_START_COUNT = 13

# The profile grid [Gauss-Newton standard deviations of the field]: a step of 1/4 out to
# +-8, where every 95 % interval measured in docs/identify.md ends, then steps of 2 out
# to +-32 (a loss that flat makes the interval open beyond the grid: 0 or inf).
PROFILE_GRID = np.concatenate([np.arange(-32.0, -8.0, 2.0), np.arange(-8.0, 8.0 + 1e-9, 0.25),
                               np.arange(10.0, 32.0 + 1e-9, 2.0)])
# IdentifyResult.interval's kinds, and the gap crossings from which "auto" takes the
# likelihood-ratio interval alone (docs/identify.md, "Intervals").
INTERVAL_KINDS = ("auto", "profile", "wald", "hull")
PROFILE_MIN_CROSSINGS = 10
# An estimate that the profile moves by more than this many standard deviations of a field
# gets a second profile, centred on it.
PROFILE_RECENTRE = 2.0


# --------------------------------------------------------------------------------------
# Measured data
# --------------------------------------------------------------------------------------


def measured_trajectory(t, theta1, theta_p, ref) -> Trajectory:
    """A ``Trajectory`` holding measured data, for ``identify``.

    Only what a test rig records is filled in; everything else is unknown: the state
    columns omega1, omega_p, i_d, i_a, the voltages and the controller state are NaN, the
    contact mode is -1 (an integer field cannot be NaN) and ``diverged`` is False.

    Args:
        t: (T,) sample times [s], increasing, on the simulation's step grid (whole
            multiples of ``dt``; the first need not be 0, the run always starts at t = 0).
        theta1: (*batch, T) measured pendulum angle [rad] (0 = upright).
        theta_p: (*batch, T) measured drive-pinion angle [rad] (motor side, before the
            gear: theta_p = n theta1 in positive contact without deflection).
        ref: (T,) the reference r(t) [rad] the controller tracked, at the sample times.

    Returns:
        ``Trajectory`` with ``x`` of shape (*batch, T, 6).

    Raises:
        ValueError: if the shapes do not match.
    """
    t = np.asarray(t, dtype=float)
    th1 = np.asarray(theta1, dtype=float)
    thp = np.asarray(theta_p, dtype=float)
    r = np.asarray(ref, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"measured t must be 1-D (T,) [s], got shape {t.shape}")
    n = t.shape[0]
    if th1.shape[-1:] != (n,) or thp.shape != th1.shape:
        raise ValueError(
            f"measured theta1 and theta_p must both have shape (*batch, {n}) like t; got {th1.shape} and {thp.shape}"
        )
    if r.shape != (n,):
        raise ValueError(f"measured ref must have shape ({n},) like t, got {r.shape}")
    batch = th1.shape[:-1]
    x = np.full(batch + (n, 6), np.nan)
    x[..., 0] = th1
    x[..., 2] = thp
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    return Trajectory(
        t=jnp.asarray(t, dtype),
        x=jnp.asarray(x, dtype),
        mode=jnp.full(batch + (n,), -1, jnp.int32),
        u=jnp.full(batch + (n, 2), jnp.nan, dtype),
        ref=jnp.asarray(r, dtype),
        controller_state=jnp.full(batch + (n, 2), jnp.nan, dtype),
        diverged=jnp.zeros(batch, bool),
    )


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class IdentifyHistory:
    """The Levenberg-Marquardt iterates, one row per iteration (row 0: the starting point).

    Attributes:
        loss: (K+1, *batch, R) mean squared scaled residual of each of the R runs per
            dataset (the best starts of the screen); a run that stopped repeats its last row.
        values: ``{field: (K+1, *batch, R)}`` the iterates [SI unit of the field].
        damping: (K+1, *batch, R) Levenberg-Marquardt damping for the next step [-].
        accepted: (K+1, *batch, R) whether the step that led to the row was accepted.
        refit_loss: (K2+1, *batch, R) loss of the refit after the noise re-estimate (in
            the new scales; its R runs start at the winner and at the winner moved by
            -1, +1, ... standard deviations), or None when the noise was given.
        refit_values: ``{field: (K2+1, *batch, R)}``, or None.
    """

    loss: np.ndarray
    values: dict
    damping: np.ndarray
    accepted: np.ndarray
    refit_loss: Optional[np.ndarray]
    refit_values: Optional[dict]


@dataclasses.dataclass(frozen=True)
class IdentifyResult:
    """What ``identify`` returns. Arrays carry the batch shape of the measured data.

    Attributes:
        params: ``Params`` with the fitted fields replaced by their estimates.
        fit: the fitted field names, in the order of the log-parameter vector.
        estimates: ``{field: value}`` [SI unit of the field].
        std: ``{field: standard deviation}`` [SI unit], from the Gauss-Newton covariance
            (delta method on the log-parameters: std = value * std(log value)).
        covariance: (*batch, p, p) covariance of the log-parameters, sigma^2 (J^T J)^-1.
        loss: (*batch,) mean squared scaled residual at the estimate (about 1 when the
            noise scales are right and the model fits).
        chi2: (*batch,) residual sum of squares of the scaled residuals.
        sigma2: (*batch,) residual variance chi2 / (n - p) of the scaled residuals.
        noise: ``{channel: scale}`` [rad], the noise scales the residuals were divided by.
        noise_estimated: True if the scales were estimated from the data.
        residual_rms: ``{channel: RMS}`` [rad] of simulated minus measured at the estimate.
        misfit: ``{channel: ratio}`` of ``residual_rms`` to the data's own noise level
            (estimated from second differences of the measured angles, independently of
            the model): about 1 when the model explains everything but the noise (1.2-1.3
            measured with 4096-count encoders at low noise), a few when the fit leaves
            some structure, tens to hundreds when the fitted model cannot reproduce the
            run, and then the estimate and its std mean nothing, even with ``loss`` = 1
            (which estimated noise scales give by construction). ``jaxsim identify``
            warns above 20 (docs/identify.md, "Closing the loop").
        n_residuals: n, the number of scalar residuals (2 per sample time).
        n_params: p, the number of fitted fields.
        condition_number: (*batch,) 2-norm condition number of J^T J (log-parameters).
        converged: (*batch,) True if the status is ``"converged"`` or ``"local minimum"``.
        status: (*batch,) why the winner's run stopped: ``"converged"`` (the undamped
            Gauss-Newton step is shorter than ``gn_tol`` standard deviations),
            ``"local minimum"`` (no proposed step lowers the loss, down to steps shorter
            than ``gn_tol`` standard deviations: a minimum of the switched model that the
            Jacobian's linear model does not see; the usual end with a smoothed Jacobian),
            ``"stalled"`` (the damping grew past 1e5 first), ``"max_iter"`` or
            ``"diverged"``.
        iterations: Levenberg-Marquardt iterations run (multi-start fit + refit).
        start: (*batch,) index into ``starts`` of the start whose run won.
        starts: ``{field: (S,) values}`` [SI] of the multi-start screen.
        start_loss: (*batch, S) loss at each start.
        run_loss: (*batch, R) final loss of each Levenberg-Marquardt run (R best starts).
        run_start: (*batch, R) index into ``starts`` of each run.
        run_estimates: ``{field: (*batch, R)}`` final value of each run.
        gap_crossings: (*batch,) flank-to-flank crossings of the gap in the measured mesh
            deflection n theta1 - theta_p, with the estimated gap (hysteresis between a
            quarter and three quarters of the gap, median-filtered over 9 samples).
        gap_crossings_model: (*batch,) flank-to-flank crossings in the fitted simulation's
            contact mode at the sample times (0 <-> 2 through the gap).
        gap_entries_model: (*batch,) entries into the gap (mode 1) in the fitted simulation.
        jacobian: the Jacobian used for the steps and the covariance (``"hard"`` or
            ``"smoothed, T = ... rad"``).
        fitted: the fitted simulation (hard model) at the measured sample times.
        residuals: (*batch, T, 2) simulated minus measured [theta1, theta_p] [rad].
        history: ``IdentifyHistory``.
        profile: ``{field: {"values": (*batch, G) [SI], "delta_chi2": (*batch, G),
            "chi2_min": (*batch,)}}``, the likelihood-ratio profile of each field
            (``None`` with ``profile=False``): at
            G points ``PROFILE_GRID`` standard deviations from the estimate along the
            field's Gauss-Newton ridge (the other fitted fields at their conditional
            optimum of the local quadratic model, theta + s Cov[:, k] / std_k in
            log-parameters), the increase of the hard-switch residual sum of squares over
            the lowest one found (estimate or profile point: ``"chi2_min"``), divided by
            sigma2. ``interval`` reads its intervals from it.
        from_profile: (*batch,) True where a profile point fitted better than the
            Levenberg-Marquardt end point, so that the estimate (and everything computed
            at it: std, residuals, fitted run) is that point.
        wall_time: seconds ``identify`` took (compiling included).
    """

    params: Params
    fit: tuple
    estimates: dict
    std: dict
    covariance: np.ndarray
    loss: np.ndarray
    chi2: np.ndarray
    sigma2: np.ndarray
    noise: dict
    noise_estimated: bool
    residual_rms: dict
    misfit: dict
    n_residuals: int
    n_params: int
    condition_number: np.ndarray
    converged: np.ndarray
    status: np.ndarray
    iterations: int
    start: np.ndarray
    starts: dict
    start_loss: np.ndarray
    run_loss: np.ndarray
    run_start: np.ndarray
    run_estimates: dict
    gap_crossings: np.ndarray
    gap_crossings_model: np.ndarray
    gap_entries_model: np.ndarray
    jacobian: str
    fitted: Trajectory
    residuals: np.ndarray
    history: IdentifyHistory
    profile: Optional[dict]
    from_profile: np.ndarray
    wall_time: float

    def interval(self, field: str, level: float = 0.95, kind: str = "auto") -> tuple:
        """Confidence interval ``(lo, hi)`` of a field [SI], arrays of the batch shape.

        Args:
            field: a fitted field.
            level: the confidence level (0.95: 95 %).
            kind: which interval (docs/identify.md, "Intervals", gives the coverage of each):

                * ``"profile"``: the likelihood-ratio interval, the outermost values of the
                  profile whose ``delta_chi2`` is <= z^2 (3.84 for 95 %), linearly
                  interpolated to the threshold; 0 or inf where the profile stays below
                  the threshold to the end of its grid (the data do not bound the field
                  that way). It follows the hard-switch loss itself, staircase and all.
                * ``"wald"``: ``value -+ z std``, from the local quadratic model of the loss.
                * ``"hull"``: the smallest interval holding both.
                * ``"auto"`` (default): ``"profile"`` for datasets that cross the gap at
                  least ``PROFILE_MIN_CROSSINGS`` (10) times, ``"hull"`` for the others.
                  Measured on the benchmark: with 14 crossings the profile interval covers
                  the truth in 91-97 % of the seeds where the Wald one covers 73-100 %;
                  with 5 or 6 crossings the loss has cells narrower than the profile's grid
                  (the truth can fit better than every point the grid holds), and the
                  profile interval covers in as few as 0 % of the seeds (3 mm), the Wald
                  one in 86-100 %: the hull keeps the wider.

                Without a profile (``identify(..., profile=False)``) every kind is the
                Wald interval.
        """
        if field not in self.fit:
            raise ValueError(f"{field!r} was not fitted; fitted fields: {self.fit}")
        if not 0.0 < float(level) < 1.0:
            raise ValueError(f"level must be in (0, 1), got {level!r}")
        if kind not in INTERVAL_KINDS:
            raise ValueError(f"kind must be one of {INTERVAL_KINDS}, got {kind!r}")
        z = _normal_quantile(0.5 + 0.5 * float(level))
        v, s = np.asarray(self.estimates[field]), np.asarray(self.std[field])
        wald = (v - z * s, v + z * s)
        if kind == "wald" or self.profile is None:
            return wald
        prof = self.profile[field]
        lr = _profile_interval(np.asarray(prof["values"]), np.asarray(prof["delta_chi2"]), z * z)
        if kind == "profile":
            return lr
        hull = (np.fmin(lr[0], wald[0]), np.fmax(lr[1], wald[1]))
        if kind == "hull":
            return hull
        rich = self.default_interval_kind() == "profile"
        return np.where(rich, lr[0], hull[0]), np.where(rich, lr[1], hull[1])

    def default_interval_kind(self) -> np.ndarray:
        """(*batch,) the kind ``interval(kind="auto")`` gives each dataset: ``"profile"`` with
        at least ``PROFILE_MIN_CROSSINGS`` gap crossings, else ``"hull"``; ``"wald"``
        without a profile."""
        if self.profile is None:
            return np.full(np.shape(self.gap_crossings), "wald")
        return np.where(np.asarray(self.gap_crossings) >= PROFILE_MIN_CROSSINGS, "profile", "hull")

    def summary(self) -> dict:
        """The estimates and diagnostics as plain Python values (for JSON), unbatched data only."""
        if np.ndim(self.loss) != 0:
            raise ValueError("summary() is for unbatched data; index the arrays of a batched result")
        f = lambda a: float(a)
        return {
            "fit": list(self.fit),
            "estimates": {k: f(v) for k, v in self.estimates.items()},
            "std": {k: f(v) for k, v in self.std.items()},
            "units": {k: PARAM_UNITS.get(k, "") for k in self.fit},
            "interval_95": {k: [f(a) for a in self.interval(k)] for k in self.fit},
            "interval_95_kind": str(self.default_interval_kind()),
            "interval_95_profile": ({k: [f(a) for a in self.interval(k, kind="profile")] for k in self.fit}
                                    if self.profile is not None else None),
            "interval_95_wald": {k: [f(a) for a in self.interval(k, kind="wald")] for k in self.fit},
            "loss": f(self.loss),
            "chi2": f(self.chi2),
            "sigma2": f(self.sigma2),
            "noise_rad": {k: f(v) for k, v in self.noise.items()},
            "noise_estimated": bool(self.noise_estimated),
            "residual_rms_rad": {k: f(v) for k, v in self.residual_rms.items()},
            "misfit": {k: f(v) for k, v in self.misfit.items()},
            "n_residuals": int(self.n_residuals),
            "n_params": int(self.n_params),
            "condition_number": f(self.condition_number),
            "converged": bool(self.converged),
            "status": str(self.status),
            "iterations": int(self.iterations),
            "start": int(self.start),
            "start_values": {k: f(v[int(self.start)]) for k, v in self.starts.items()},
            "gap_crossings": int(self.gap_crossings),
            "gap_crossings_model": int(self.gap_crossings_model),
            "gap_entries_model": int(self.gap_entries_model),
            "jacobian": self.jacobian,
            "from_profile": bool(self.from_profile),
            "wall_time_s": float(self.wall_time),
        }


def _normal_quantile(p: float) -> float:
    # Inverse of the standard normal CDF by bisection on math.erf (no scipy dependency).
    lo, hi = -40.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1.0 + math.erf(mid / math.sqrt(2.0))) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------
# Checks (all before any simulation)
# --------------------------------------------------------------------------------------


def _parse_fit(fit) -> tuple:
    if isinstance(fit, str):
        names = tuple(s.strip() for s in fit.split(",") if s.strip())
    else:
        try:
            names = tuple(str(s) for s in fit)
        except TypeError:
            raise ValueError(f"fit must name Params fields, e.g. ('B',) or 'B,K,C'; got {fit!r}") from None
    if not names:
        raise ValueError("fit names no field; name the Params fields to estimate, e.g. fit=('B',)")
    fields = tuple(f.name for f in dataclasses.fields(Params))  # every field, present and future
    unknown = [k for k in names if k not in fields]
    if unknown:
        raise ValueError(f"fit: unknown Params field(s) {unknown}; fields: {fields}")
    dup = sorted({k for k in names if names.count(k) > 1})
    if dup:
        raise ValueError(f"fit names {dup} more than once")
    return names


def _check_unbatched(obj, what: str):
    for name, leaf in zip(_leaf_names(obj), jax.tree_util.tree_leaves(obj)):
        shape = np.shape(leaf)
        if shape != () and not (what == "gains" and name in ("kp", "ki", "kd") and shape == (3,)):
            raise ValueError(f"{what}.{name} must be unbatched (identify fits one plant), got shape {shape}")


def _leaf_names(obj):
    return [f.name for f in dataclasses.fields(obj)]


def _check_measured(measured) -> tuple:
    """Returns t (T,), y (D, T, 2), ref (T,), batch shape, all numpy float64."""
    if not isinstance(measured, Trajectory):
        raise ValueError(
            f"measured must be a jaxsim.Trajectory (build one with measured_trajectory), got {type(measured).__name__}"
        )
    t = np.asarray(measured.t, dtype=float)
    x = np.asarray(measured.x, dtype=float)
    ref = np.asarray(measured.ref, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValueError(f"measured.t must be 1-D with at least 2 samples, got shape {t.shape}")
    n = t.shape[0]
    if x.ndim < 2 or x.shape[-2:] != (n, 6):
        raise ValueError(f"measured.x must have shape (*batch, {n}, 6), got {x.shape}")
    if ref.shape != (n,):
        raise ValueError(f"measured.ref must have shape ({n},) like t, got {ref.shape}")
    if not np.isfinite(t).all():
        raise ValueError("measured.t contains NaN or inf")
    y = x[..., list(_STATE_COLUMNS)]
    for c, name in enumerate(CHANNELS):
        bad = ~np.isfinite(y[..., c])
        if bad.any():
            k = int(np.argmax(bad.reshape(-1, n).any(axis=0)))
            raise ValueError(f"measured {name} contains NaN or inf (first at sample {k}, t = {t[k]:g} s)")
    if not np.isfinite(ref).all():
        raise ValueError("measured.ref contains NaN or inf")
    dt_ = np.diff(t)
    if not (dt_ > 0).all():
        k = int(np.argmax(~(dt_ > 0)))
        raise ValueError(f"measured.t must be strictly increasing; t[{k + 1}] = {t[k + 1]:g} s after t[{k}] = {t[k]:g} s")
    if t[0] < 0:
        raise ValueError(f"measured.t must start at t >= 0 (the run starts at 0 s), got {t[0]:g} s")
    batch = x.shape[:-2]
    return t, y.reshape((-1, n, 2)), ref, batch


def _grid_indices(t: np.ndarray, dt: float) -> np.ndarray:
    k = np.rint(t / dt)
    bad = np.abs(k * dt - t) > 1e-9 * np.maximum(1.0, np.abs(t))
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"measured.t is not on the simulation's step grid: t[{i}] = {t[i]!r} s is not a whole number of "
            f"dt = {dt:g} s steps ({t[i] / dt!r}); resample the data or choose dt"
        )
    return k.astype(np.int64)


def _estimate_noise(y: np.ndarray) -> np.ndarray:
    """(D, T, 2) -> (D, 2) noise scales [rad] from second differences.

    For white noise of variance s^2 on a signal that is smooth at the sample rate, the
    second difference y[k+1] - 2 y[k] + y[k-1] has variance 6 s^2. The median absolute
    value (scaled by 1.4826, the normal MAD factor) ignores the few samples where the
    signal itself bends fast (gap crossings); quantised data of a resting signal can have a
    zero median, and then the RMS is used. Only a starting weight: ``identify``
    re-estimates the scales from the fit's residuals.
    """
    d = y[:, 2:, :] - 2.0 * y[:, 1:-1, :] + y[:, :-2, :]
    if d.shape[1] == 0:
        return np.full(y.shape[::2], 1.0)
    mad = 1.4826 * np.median(np.abs(d), axis=1) / math.sqrt(6.0)
    rms = np.sqrt(np.mean(d * d, axis=1) / 6.0)
    return np.maximum(np.where(mad > 0, mad, rms), _NOISE_FLOOR)


def _parse_noise(noise, d: int) -> np.ndarray:
    if isinstance(noise, Mapping):
        extra = [k for k in noise if k not in CHANNELS]
        missing = [k for k in CHANNELS if k not in noise]
        if extra or missing:
            raise ValueError(f"noise: give a scale [rad] for each of {CHANNELS}; unknown {extra}, missing {missing}")
        vals = [noise[k] for k in CHANNELS]
    else:
        vals = list(np.broadcast_to(np.asarray(noise, dtype=float), (2,))) if np.ndim(noise) <= 1 else None
        if vals is None:
            raise ValueError(f"noise must be a {{channel: rad}} mapping or two scales (theta1, theta_p), got {noise!r}")
    arr = np.asarray([np.asarray(v, dtype=float) for v in vals])
    if not (np.isfinite(arr).all() and (arr > 0).all()):
        raise ValueError(f"noise scales must be finite and > 0 [rad], got {arr.tolist()}")
    return np.broadcast_to(arr.T if arr.ndim > 1 else arr, (d, 2)).astype(float).copy()


def _median_filter(a: np.ndarray, width: int = 9) -> np.ndarray:
    """Running median along the last axis (edges padded with the end values)."""
    if a.shape[-1] < width:
        return a
    h = width // 2
    pad = np.concatenate([np.repeat(a[..., :1], h, -1), a, np.repeat(a[..., -1:], h, -1)], axis=-1)
    return np.median(np.lib.stride_tricks.sliding_window_view(pad, width, axis=-1), axis=-1)


def _count_data_crossings(r3: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """(D, T) measured deflection, (D,) gap [rad] -> (D,) flank-to-flank crossings.

    The positive flank holds r3 >= 0, the negative one r3 <= -gap; a crossing goes from
    above -gap/4 to below -3 gap/4 or back (hysteresis, so noise on one flank is not a
    crossing).
    """
    out = np.zeros(r3.shape[0], dtype=np.int64)
    for i in range(r3.shape[0]):
        hi, lo = -0.25 * gap[i], -0.75 * gap[i]
        state = np.where(r3[i] > hi, 1, np.where(r3[i] < lo, -1, 0))
        s = state[state != 0]
        out[i] = int(np.sum(s[1:] != s[:-1])) if s.size else 0
    return out


def _count_model_crossings(mode: np.ndarray) -> tuple:
    """(D, T) contact modes -> flank-to-flank crossings, gap entries (each (D,))."""
    crossings = np.zeros(mode.shape[0], dtype=np.int64)
    for i in range(mode.shape[0]):
        m = mode[i][mode[i] != 1]
        crossings[i] = int(np.sum(m[1:] != m[:-1]))
    entries = np.sum((mode[:, 1:] == 1) & (mode[:, :-1] != 1), axis=1)
    return crossings, entries


# --------------------------------------------------------------------------------------
# The residuals and their Jacobian: one jitted, batched evaluation
# --------------------------------------------------------------------------------------


def _with_values(base: Params, fit: tuple, values) -> Params:
    return dataclasses.replace(base, **{k: values[..., j] for j, k in enumerate(fit)})


@functools.partial(jax.jit, static_argnames=("fit", "static_options", "jac", "jac_temperature", "full"))
def _evaluate(log_values, base, gains, reference, dynamic_options, y, scale, index, *, fit, static_options,
              jac, jac_temperature, full):
    """Scaled residuals of M runs (D datasets x R runs each) and, optionally, J^T J, J^T r.

    Args:
        log_values: (M, p) log of the fitted fields, dataset-major (M = D R).
        base: unbatched ``Params`` (the fields not fitted).
        y: (D, T, 2) measured [theta1, theta_p] [rad]; scale: (D, 2) noise scales [rad].
        index: (T,) indices of the measured times in the saved simulation.
        jac: ``"none"``, ``"hard"`` (derivative of the residual's own model) or
            ``"smoothed"`` (derivative of the same loop with the smoothed switch at
            ``jac_temperature``; the residual stays the hard model).
        full: also return the residuals ``r`` (M, T, 2) and the simulated run at the
            measured times (``x`` (M, T, 6), ``u`` (M, T, 2), ``mode`` (M, T),
            ``controller_state`` (M, T, 2), ``diverged`` (M,)).

    Returns:
        dict with ``chi2`` (M,), ``channel_ss`` (M, 2) [scaled], and ``JTJ`` (M, p, p),
        ``JTr`` (M, p) unless jac is "none"; the arrays above if ``full``.
    """
    opts = dict(static_options)
    residual_temperature = opts.pop("mode_temperature", None)
    d = y.shape[0]

    def residual(lv, temperature):
        traj = simulate(_with_values(base, fit, jnp.exp(lv)), gains, reference, mode_temperature=temperature,
                        **opts, **dynamic_options)
        sim = traj.x[:, index][..., list(_STATE_COLUMNS)]  # (M, T, 2)
        sim = sim.reshape((d, -1) + sim.shape[1:])
        r = (sim - y[:, None]) / scale[:, None, None, :]
        return r.reshape((-1,) + r.shape[2:]), traj

    m, p = log_values.shape
    out = {}
    if jac == "none":
        r, traj = residual(log_values, residual_temperature)
    else:
        # Forward mode, one tangent per fitted field, shared by all M runs (each run's
        # residual depends on its own row only, so the block-diagonal Jacobian of all runs
        # comes out of p tangents, not M p). The primal does not depend on the tangent, so
        # vmap leaves it unbatched (out_axes None).
        basis = jnp.broadcast_to(jnp.eye(p, dtype=log_values.dtype)[:, None, :], (p, m, p))
        temperature = residual_temperature if jac == "hard" else jac_temperature
        f = lambda lv: residual(lv, temperature)
        r_j, jt, traj_j = jax.vmap(lambda v: jax.jvp(f, (log_values,), (v,), has_aux=True),
                                   out_axes=(None, 0, None))(basis)
        if jac == "hard":
            r, traj = r_j, traj_j
        else:
            r, traj = residual(log_values, residual_temperature)
        jmat = jnp.moveaxis(jt, 0, -1).reshape(m, -1, p)  # (M, 2T, p)
        flat = r.reshape(m, -1)
        # A run that diverged has NaN residuals; its normal equations are never used, but
        # keep them finite so that the batched linear algebra does not complain.
        ok = jnp.all(jnp.isfinite(flat), axis=1) & jnp.all(jnp.isfinite(jmat), axis=(1, 2))
        jmat = jnp.where(ok[:, None, None], jmat, 0.0)
        out["JTJ"] = jnp.einsum("mnp,mnq->mpq", jmat, jmat)
        out["JTr"] = jnp.einsum("mnp,mn->mp", jmat, jnp.where(ok[:, None], flat, 0.0))
    ss = jnp.sum(r * r, axis=1)  # (M, 2)
    out["channel_ss"] = jnp.where(jnp.isfinite(ss), ss, jnp.inf)
    out["chi2"] = jnp.sum(out["channel_ss"], axis=1)
    if full:
        out.update(r=r, x=traj.x[:, index], u=traj.u[:, index], mode=traj.mode[:, index],
                   controller_state=traj.controller_state[:, index], diverged=traj.diverged)
    return out


@dataclasses.dataclass
class _Problem:
    """Everything fixed during one ``identify`` call (host side)."""

    base: Params
    gains: Gains
    reference: Any
    dynamic_options: dict
    static_options: tuple
    fit: tuple
    y: jax.Array  # (D, T, 2)
    index: jax.Array  # (T,)
    jac: str
    jac_temperature: Optional[float]
    dtype: Any

    def evaluate(self, log_values: np.ndarray, scale: np.ndarray, jac: Optional[str] = None, full: bool = False):
        out = _evaluate(
            jnp.asarray(log_values, self.dtype), self.base, self.gains, self.reference, self.dynamic_options, self.y,
            jnp.asarray(scale, self.dtype), self.index, fit=self.fit, static_options=self.static_options,
            jac=self.jac if jac is None else jac,
            jac_temperature=None if self.jac_temperature is None else float(self.jac_temperature), full=full,
        )
        return {k: np.asarray(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------
# Levenberg-Marquardt on a batch of runs
# --------------------------------------------------------------------------------------


def _lm_step(jtj, jtr, lam, max_step):
    """(M, p, p), (M, p), (M,) -> (M, p) damped step, |step|_inf <= max_step.

    Marquardt's scaling: the damping adds lam * diag(J^T J), so the step does not depend on
    the units of the (log-)parameters; a floor on the diagonal keeps a parameter the data
    do not see from making the system singular.
    """
    p = jtj.shape[-1]
    diag = np.einsum("mii->mi", jtj)
    floor = 1e-12 * np.maximum(diag.max(axis=1, keepdims=True), 1e-300)
    a = jtj + (lam[:, None] * np.maximum(diag, floor))[:, :, None] * np.eye(p)
    step = -np.linalg.solve(a + 1e-300 * np.eye(p), jtr[..., None])[..., 0]
    big = np.max(np.abs(step), axis=1, keepdims=True)
    return np.where(big > max_step, step * (max_step / np.maximum(big, 1e-300)), step)


def _gn_length(jtj, jtr, sigma2):
    """Length of the undamped Gauss-Newton step in standard deviations, (M,).

    sqrt(step^T (J^T J) step / sigma^2) with step = -(J^T J)^-1 J^T r: how far, measured in
    the parameter's own standard errors, the linearised model says the optimum still is.
    """
    p = jtj.shape[-1]
    reg = 1e-14 * np.einsum("mii->m", jtj)[:, None, None] * np.eye(p)
    step = -np.linalg.solve(jtj + reg + 1e-300 * np.eye(p), jtr[..., None])[..., 0]
    q = np.einsum("mp,mpq,mq->m", step, jtj, step)
    return np.sqrt(np.maximum(q, 0.0) / np.maximum(sigma2, 1e-300))


def _step_length(jtj, step, sigma2):
    """Length of ``step`` in standard deviations of the estimate, (M,)."""
    q = np.einsum("mp,mpq,mq->m", step, jtj, step)
    return np.sqrt(np.maximum(q, 0.0) / np.maximum(sigma2, 1e-300))


def _levenberg_marquardt(problem: _Problem, log_values, scale, n_eff, *, max_iter, gn_tol, max_step, verbose,
                         phase, rows):
    """Batched Levenberg-Marquardt. Every run has its own damping and stops on its own.

    A run stops as ``"converged"`` when the undamped Gauss-Newton step is shorter than
    ``gn_tol`` standard deviations; as ``"local minimum"`` when a rejected step was already
    that short (no step the Jacobian proposes, down to a statistically invisible one,
    lowers the loss: on the hard-switch loss a local minimum that the Jacobian's linear
    model does not see); as ``"stalled"`` when the damping passed 1e5 first.

    Args:
        log_values: (M, p) starting log-values.
        scale: (D, 2) noise scales; n_eff: n - p, the residual degrees of freedom.

    Returns:
        log_values (M, p), the evaluation there (dict), status (M,), iterations run; one
        history row per iteration is appended to ``rows``.
    """
    m = log_values.shape[0]
    lv = np.array(log_values, dtype=float)
    cur = problem.evaluate(lv, scale)
    lam = np.full(m, 1e-3)
    status = np.full(m, "max_iter", dtype=object)
    active = np.isfinite(cur["chi2"])
    status[~active] = "diverged"
    rows.append((cur["chi2"].copy(), lv.copy(), lam.copy(), np.ones(m, bool), phase))
    it = 0
    while it < max_iter:
        sigma2 = cur["chi2"] / n_eff
        done = active & (_gn_length(cur["JTJ"], cur["JTr"], sigma2) < gn_tol)
        status[done] = "converged"
        active &= ~done
        if not active.any():
            break
        it += 1
        step = _lm_step(cur["JTJ"], cur["JTr"], lam, max_step)
        step[~active] = 0.0
        trial = lv + step
        new = problem.evaluate(trial, scale)
        better = active & np.isfinite(new["chi2"]) & (new["chi2"] < cur["chi2"])
        worse = active & ~better
        short = _step_length(cur["JTJ"], step, sigma2) < gn_tol
        lv = np.where(better[:, None], trial, lv)
        for k in cur:
            cur[k] = np.where(better.reshape((-1,) + (1,) * (cur[k].ndim - 1)), new[k], cur[k])
        # Damping: shrink after a success, grow fast after a failure (each failure costs a
        # whole batched simulation).
        lam = np.where(better, np.maximum(lam / 3.0, 1e-9), np.where(worse, lam * 10.0, lam))
        local = worse & short
        stalled = worse & ~short & (lam > 1e5)
        status[local] = "local minimum"
        status[stalled] = "stalled"
        active &= ~(local | stalled)
        rows.append((cur["chi2"].copy(), lv.copy(), lam.copy(), better, phase))
        if verbose:
            best = np.min(np.where(np.isfinite(cur["chi2"]), cur["chi2"], np.inf))
            print(f"  identify: phase {phase} iteration {it}: {int(active.sum())} of {m} runs active, "
                  f"best chi2 {best:.6g}", flush=True)
    return lv, cur, status, it


# --------------------------------------------------------------------------------------
# identify
# --------------------------------------------------------------------------------------


def _split_options(simulate_options: Mapping) -> tuple:
    allowed = [k for k in inspect.signature(simulate).parameters if k not in _OWN_OPTIONS]
    unknown = [k for k in simulate_options if k not in allowed]
    if unknown:
        own = [k for k in unknown if k in _OWN_OPTIONS]
        if own:
            raise ValueError(f"identify sets {own} itself (from the measured data and its own arguments)")
        raise ValueError(f"unknown simulate option(s) {unknown}; allowed: {allowed}")
    # Plain Python values (method and law names, dt, controller_period, ...) are static
    # arguments of the jitted evaluation; everything else (arrays, and pytrees such as a
    # disturbance signal or a Sensor) is traced, so that array leaves need not be hashable.
    static, dynamic = {}, {}
    for k, v in simulate_options.items():
        if v is None:
            continue
        if isinstance(v, (str, bool, int, float)):
            static[k] = v
        else:
            dynamic[k] = v
    return static, dynamic


def _default_starts(fit, params0, starts) -> dict:
    if starts is None:
        if "B" not in fit:
            return {k: np.asarray([float(getattr(params0, k))]) for k in fit}
        b0 = float(params0.B)
        return {"B": b0 * 10.0 ** np.linspace(-_B_START_DECADES, _B_START_DECADES, _B_START_COUNT)}
    if not isinstance(starts, Mapping) or not starts:
        raise ValueError("starts must be a non-empty {field: sequence of start values} mapping")
    extra = [k for k in starts if k not in fit]
    if extra:
        raise ValueError(f"starts: field(s) {extra} are not fitted (fit = {fit})")
    out = {k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in starts.items()}
    sizes = {v.shape for v in out.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 1:
        raise ValueError(f"starts: every field needs a 1-D sequence of the same length, got shapes {sorted(sizes)}")
    for k, v in out.items():
        if not (np.isfinite(v).all() and (v > 0).all()):
            raise ValueError(f"starts: every start value must be finite and > 0 (log-parameters), {k} has {v.tolist()}")
    return out


def identify(
    measured: Trajectory,
    params0: Params,
    *,
    fit: Sequence[str] | str,
    gains: Gains,
    controller: str = "switched",
    reference: Any = None,
    noise: Any = None,
    starts: Optional[Mapping[str, Sequence[float]]] = None,
    n_runs: int = 3,
    jacobian_temperature: Optional[float] = 1e-2,
    max_iter: int = 40,
    gn_tol: float = 0.05,
    max_step: float = 1.0,
    profile: bool = True,
    verbose: bool = False,
    **simulate_options: Any,
) -> IdentifyResult:
    """Estimate ``Params`` fields from measured closed-loop angles by Levenberg-Marquardt.

    Residuals are simulated minus measured theta1 and theta_p at the measured sample
    times, each channel divided by its noise scale. The simulation is the closed loop with
    the known ``gains``, ``controller``, reference and initial state (default: upright at
    rest, ``x0 = 0``); only the fields named in ``fit`` vary, as log-parameters.

    Args:
        measured: ``Trajectory`` of which only ``t`` (T,), the theta1 and theta_p columns
            of ``x`` ((*batch, T, 6); leading axes are repeated experiments) and ``ref``
            (T,) are read (``measured_trajectory`` builds one from arrays).
        params0: ``Params``, unbatched: the known fields, and the initial values of the
            fitted ones (each > 0).
        fit: the field names to estimate (e.g. ``("B",)``, ``"B,K,C"``); any ``Params``
            field.
        gains: the controller's ``Gains`` (unbatched), as they ran in the experiment.
            ``gains.B_hat`` is the backlash that controller assumed: give it when the
            controller ran with its own estimate; NaN (the default) means it used the
            plant's B, so every candidate B of the fit is also the controller's.
        controller: the scheme that ran, one of ``jaxsim.CONTROLLERS`` (``"switched"``,
            ``"drive_only"``, ``"preload"``, ``"backlash_inverse"``).
        reference: the reference the controller tracked; default: ``measured.ref`` held
            from each sample time to the next (exact when the data are on the step grid
            or the reference changes only at sample times). If given, ``measured.ref``
            must agree with it.
        noise: noise scales [rad] of (theta1, theta_p): a mapping ``{"theta1": s1,
            "theta_p": s2}`` or two numbers; default: estimated from the data (second
            differences), then re-estimated from the fit's residuals with a short refit.
        starts: ``{field: (S,) values}`` for the multi-start; fields not named start at
            ``params0``. Default: 13 values of B log-spaced over params0.B x 10^[-1.5, 1.5]
            when B is fitted, else ``params0`` alone.
        n_runs: Levenberg-Marquardt runs per dataset, from the ``n_runs`` starts with the
            lowest loss (all S starts with ``n_runs=None``); the lowest final loss wins.
        jacobian_temperature: the mode temperature T [rad] of the smoothed loop whose
            Jacobian makes the Gauss-Newton steps and the covariance (the residual stays
            the hard model); default 1e-2 rad. ``None``: the derivative of the hard-switch
            model itself, which drops the sensitivity of the switching times and, measured
            in docs/identify.md, leaves the fit stuck in local minima up to 4 % off.
        max_iter: iterations per phase.
        gn_tol: a run has converged when the undamped Gauss-Newton step is shorter than
            ``gn_tol`` standard deviations of the estimate.
        max_step: largest change of a log-parameter in one step (1: a factor e).
        profile: compute the likelihood-ratio profile of every fitted field (G = 89
            hard-switch simulations per field and dataset, in batches of the
            multi-start's size, so no new compile: about 1 s for one 20 s dataset here)
            for ``IdentifyResult.interval``, and the estimate moved to the profile's best
            point where that fits better (``from_profile``); ``False`` leaves the
            Levenberg-Marquardt end point and the Wald intervals only.
        verbose: print one line per iteration.
        **simulate_options: passed to ``simulate`` (``dt`` (default 1e-3 s), ``x0``,
            ``controller_state0``, ``method``, ``contact_law``, ``controller_period``,
            ``mode_temperature`` of the residual model, ...); ``t_final`` and
            ``save_every`` follow from the measured times.

    Returns:
        ``IdentifyResult``.

    Raises:
        ValueError: before any simulation, on: NaN or inf in the read data, a time axis
            that does not increase, lies off the step grid or is too short for the fitted
            parameters, data whose mesh deflection never leaves the positive flank when B
            is fitted ("the data never crosses the backlash gap"), unknown field or
            option names, non-positive or non-finite initial values; and afterwards if
            every start diverges.
    """
    wall0 = time.perf_counter()
    fit = _parse_fit(fit)
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    if not isinstance(params0, Params):
        raise ValueError(f"params0 must be a jaxsim.Params, got {type(params0).__name__}")
    if not isinstance(gains, Gains):
        raise ValueError(f"gains must be a jaxsim.Gains, got {type(gains).__name__}")
    _check_unbatched(params0, "params0")
    _check_unbatched(gains, "gains")
    params0.validate()
    gains.validate()
    for k in fit:
        v = float(getattr(params0, k))
        if not (math.isfinite(v) and v > 0):
            raise ValueError(
                f"params0.{k} = {v!r}: the initial value of a fitted field must be finite and > 0 "
                f"(it is fitted as log({k}))"
            )
    t, y, ref_meas, batch = _check_measured(measured)
    n_samples = t.shape[0]
    p = len(fit)
    if n_samples <= p:
        raise ValueError(f"too short: {n_samples} samples for {p} fitted parameters; need more samples than parameters")
    static, dynamic = _split_options(simulate_options)
    dt = float(static.pop("dt", DEFAULT_DT))
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0 [s], got {dt!r}")
    steps = _grid_indices(t, dt)
    if steps[-1] < 1:
        raise ValueError("too short: the measured horizon has no simulation step")
    save_every = int(np.gcd.reduce(np.concatenate([[steps[-1]], steps])))
    index = steps // save_every
    t_final = float(steps[-1]) * dt
    if n_runs is not None and (not isinstance(n_runs, (int, np.integer)) or n_runs < 1):
        raise ValueError(f"n_runs must be an int >= 1 or None, got {n_runs!r}")
    if jacobian_temperature is not None and not (float(jacobian_temperature) > 0):
        raise ValueError(f"jacobian_temperature must be > 0 [rad] or None, got {jacobian_temperature!r}")
    if not (max_step > 0 and gn_tol > 0 and int(max_iter) >= 0):
        raise ValueError("max_step and gn_tol must be > 0 and max_iter >= 0")
    start_values = _default_starts(fit, params0, starts)
    n_start = next(iter(start_values.values())).shape[0]
    d = y.shape[0]

    # The reference: measured.ref held over each step, unless given.
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(params0))
    n_steps = int(steps[-1])
    if reference is None:
        held = np.searchsorted(steps, np.arange(n_steps), side="right") - 1
        reference = samples(ref_meas[np.clip(held, 0, n_samples - 1)], dt, dtype=dtype)
    else:
        if not callable(reference) or not hasattr(reference, "piecewise_constant"):
            raise ValueError("reference must be a jaxsim reference (paper_reference, steps, samples, ...)")
        r_sim = reference_at(reference, t, dt)
        worst = float(np.max(np.abs(r_sim - ref_meas)))
        if worst > 1e-6 * (1.0 + float(np.max(np.abs(ref_meas)))):
            k = int(np.argmax(np.abs(r_sim - ref_meas)))
            raise ValueError(
                f"measured.ref disagrees with the given reference by up to {worst:g} rad "
                f"(at t = {t[k]:g} s: {ref_meas[k]:g} vs {r_sim[k]:g})"
            )

    # Noise scales (D, 2) [rad].
    noise_estimated = noise is None
    data_noise = _estimate_noise(y)  # (D, 2): the data's own noise level, for the misfit check
    scale = data_noise.copy() if noise_estimated else _parse_noise(noise, d)

    # B needs the pinion to leave the positive flank: the measured deflection
    # r3 = n theta1 - theta_p is >= 0 on it and <= -gap on the other. If, median-filtered,
    # it never goes below the noise band, nothing in the data depends on B.
    n_gear = float(params0.r1 / params0.r2)
    r3 = _median_filter(n_gear * y[..., 0] - y[..., 1])
    band = 3.0 * np.sqrt((n_gear * scale[:, 0]) ** 2 + scale[:, 1] ** 2)
    if "B" in fit:
        never = ~np.any(r3 < -band[:, None], axis=1)
        if never.any():
            i = int(np.argmax(never))
            raise ValueError(
                "the data never crosses the backlash gap; B cannot be identified from it (the measured mesh "
                f"deflection n theta1 - theta_p stays above -{band[i]:.3g} rad, the noise band"
                + (f", in dataset {i}" if d > 1 else "") + ")"
            )

    # The problem, for the jitted evaluations.
    # simulate checks its array arguments only when they are concrete, and identify traces
    # them: check them here (params0 and gains were validated above).
    for k, size in (("x0", 6), ("controller_state0", 2)):
        if k in dynamic:
            a = np.asarray(dynamic[k], dtype=float)
            if a.shape != (size,):
                raise ValueError(f"{k} must be unbatched, shape ({size},), for identify; got shape {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{k} contains NaN or inf")
            dynamic[k] = jnp.asarray(a, dtype)
    if controller not in ANTI_DRIVE_CONTROLLERS and "x0" in dynamic and float(dynamic["x0"][5]) != 0.0:
        raise ValueError(f"x0: the {controller} controller leaves the anti-drive open-circuit, so i_a (x0[5]) must be 0")
    static.update(t_final=t_final, dt=dt, save_every=save_every, controller=controller)
    base = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params0)
    gains = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), gains)
    jac = "hard" if jacobian_temperature is None else "smoothed"
    problem = _Problem(base=base, gains=gains, reference=reference, dynamic_options=dynamic,
                       static_options=tuple(sorted(static.items())), fit=fit, y=jnp.asarray(y, dtype),
                       index=jnp.asarray(index), jac=jac, jac_temperature=jacobian_temperature, dtype=dtype)

    # 1. Multi-start screen: the loss at every start, one batched simulation.
    log_starts = np.stack(
        [np.log(start_values[k]) if k in start_values else np.full(n_start, math.log(float(getattr(params0, k))))
         for k in fit], axis=-1)  # (S, p)
    screen = problem.evaluate(np.tile(log_starts, (d, 1)), scale, jac="none")
    n_total = 2 * n_samples
    start_loss = screen["chi2"].reshape(d, n_start) / n_total
    if not np.isfinite(start_loss).any(axis=1).all():
        i = int(np.argmax(~np.isfinite(start_loss).any(axis=1)))
        raise ValueError(f"every start diverged (dataset {i}); give starts closer to the plant")
    r_runs = n_start if n_runs is None else min(int(n_runs), n_start)
    order = np.argsort(np.where(np.isfinite(start_loss), start_loss, np.inf), axis=1, kind="stable")[:, :r_runs]
    lv0 = log_starts[order].reshape(d * r_runs, p)

    # 2. Levenberg-Marquardt from the best starts, all runs batched.
    rows: list = []
    n_eff = n_total - p
    lv, cur, status, iterations = _levenberg_marquardt(
        problem, lv0, scale, n_eff, max_iter=int(max_iter), gn_tol=gn_tol, max_step=max_step, verbose=verbose,
        phase=1, rows=rows)
    chi2_runs = np.where(np.isfinite(cur["chi2"]), cur["chi2"], np.inf).reshape(d, r_runs)
    win = np.argmin(chi2_runs, axis=1)
    pick = np.arange(d) * r_runs + win
    run_loss = chi2_runs / n_total
    run_values = np.exp(lv).reshape(d, r_runs, p)
    start_won = order[np.arange(d), win]
    # From here on every evaluation keeps the batch of M = D R runs (one compiled program):
    # each dataset's R rows are its winner and, in the refit, the winner moved by +-1, +-2
    # ... standard deviations along the covariance's longest axis, a local multi-start on
    # the rough hard-switch loss (the winner's own row keeps its loss, so it never hurts).
    lv_best = np.repeat(lv[pick], r_runs, axis=0)
    status_best = np.repeat(status[pick], r_runs)

    # 3. With estimated noise: per-channel scales from the winner's residuals (RMS with the
    # degrees of freedom shared out in proportion), then a short refit from the winner, so
    # that the pooled sigma^2 of the covariance applies to equally weighted residuals.
    refit_rows: list = []
    if noise_estimated:
        ss = cur["channel_ss"][pick] * scale**2  # unscaled sums of squares [rad^2]
        scale = np.maximum(np.sqrt(ss / (n_samples * (1.0 - p / n_total))), _NOISE_FLOOR)
        cov_w = (cur["chi2"][pick] / n_eff)[:, None, None] * _pinv(cur["JTJ"][pick])
        w, v = np.linalg.eigh(np.where(np.isfinite(cov_w), cov_w, 0.0))
        axis = v[:, :, -1] * np.sqrt(np.maximum(w[:, -1:], 0.0))  # (D, p): one std along the longest axis
        offsets = np.array([0.0] + [(1 if k % 2 == 0 else -1) * ((k + 1) // 2) for k in range(1, r_runs)])
        lv_best = lv_best + (offsets[None, :, None] * axis[:, None, :]).reshape(d * r_runs, p)
        lv_best, cur2, status_best, it2 = _levenberg_marquardt(
            problem, lv_best, scale, n_eff, max_iter=max(3, int(max_iter) // 4), gn_tol=gn_tol, max_step=max_step,
            verbose=verbose, phase=2, rows=refit_rows)
        iterations += it2
        chi2_refit = np.where(np.isfinite(cur2["chi2"]), cur2["chi2"], np.inf).reshape(d, r_runs)
        pick2 = np.arange(d) * r_runs + np.argmin(chi2_refit, axis=1)
        lv_best = np.repeat(lv_best[pick2], r_runs, axis=0)
        status_best = np.repeat(status_best[pick2], r_runs)

    # 4. The estimate, its covariance and the diagnostics, at the winner.
    rows0 = np.arange(d) * r_runs
    lv_best, status_best = lv_best[rows0], status_best[rows0]

    def at(lv):
        # The full evaluation at one point per dataset, in the batch of D R runs (the
        # compiled program of the refit).
        out = problem.evaluate(np.repeat(lv, r_runs, axis=0), scale, full=True)
        out = {k: v[rows0] for k, v in out.items()}
        cov = (out["chi2"] / n_eff)[:, None, None] * _pinv(out["JTJ"])
        return out, cov

    final, cov = at(lv_best)

    # 5. The likelihood-ratio profile of each field, batched like the screen. The
    # hard-switch loss is rough, and a profile point may fit better than the
    # Levenberg-Marquardt end point: the estimate then moves to the best point found, and
    # if it moved by more than PROFILE_RECENTRE standard deviations of a field, the
    # profile is taken again around it (once).
    profiles = None
    moved = np.zeros(d, bool)
    if profile:
        chunk = n_start  # the screen's batch of D x S runs: its compiled program serves here
        for attempt in range(2):
            lv_grid, chi2_grid = [], []
            std_now = np.sqrt(np.maximum(np.einsum("mii->mi", cov), 0.0))  # (D, p) at the current estimate
            for j in range(p):
                sd = std_now[:, j]
                ok = np.isfinite(sd) & (sd > 0)
                ridge = np.where(ok[:, None], cov[:, :, j] / np.where(ok, sd, 1.0)[:, None], 0.0)  # (D, p)
                pts = lv_best[:, None, :] + PROFILE_GRID[None, :, None] * ridge[:, None, :]  # (D, G, p)
                lv_grid.append(pts)
                chi2_grid.append(_chi2_on_grid(problem, pts, scale, chunk))
            grid_chi2 = np.stack(chi2_grid, axis=1).reshape(d, -1)  # (D, p G)
            grid_lv = np.stack(lv_grid, axis=1).reshape(d, -1, p)
            best = np.argmin(grid_chi2, axis=1)
            better = grid_chi2[np.arange(d), best] < final["chi2"]
            if not better.any():
                break
            lv_new = np.where(better[:, None], grid_lv[np.arange(d), best], lv_best)
            far = np.any(np.abs(lv_new - lv_best) > PROFILE_RECENTRE * std_now, axis=1) & better
            lv_best, moved = lv_new, moved | better
            final, cov = at(lv_best)
            if attempt == 1 or not far.any():
                break
        found = np.minimum(final["chi2"], np.min(grid_chi2, axis=1))
        s2 = np.maximum(final["chi2"] / n_eff, np.finfo(float).tiny)
        profiles = {k: {"values": np.exp(lv_grid[j][..., j]),
                        "delta_chi2": (chi2_grid[j] - found[:, None]) / s2[:, None],
                        "chi2_min": found} for j, k in enumerate(fit)}

    chi2 = final["chi2"]
    sigma2 = chi2 / n_eff
    jtj = final["JTJ"]
    std_log = np.sqrt(np.maximum(np.einsum("mii->mi", cov), 0.0))
    values = np.exp(lv_best)
    small = _gn_length(jtj, final["JTr"], sigma2) < gn_tol
    # A moved estimate is the lowest point of its profile: a local minimum of the
    # switched model along the ridge, at the grid's resolution.
    status_best = np.where(moved, "local minimum", status_best)
    status_best = np.where(small, "converged", np.where(status_best == "converged", "local minimum", status_best))
    converged = (status_best == "converged") | (status_best == "local minimum")
    cond = np.array([np.linalg.cond(a) if np.all(np.isfinite(a)) else np.inf for a in jtj])

    def shaped(a):
        a = np.asarray(a)
        return a.reshape(batch + a.shape[1:])

    if profiles is not None:
        profiles = {k: {name: shaped(a) for name, a in v.items()} for k, v in profiles.items()}
    res_rad = final["r"] * scale[:, None, :]
    rms = np.sqrt(np.mean(res_rad**2, axis=1))  # (D, 2)
    gap_hat = (values[:, fit.index("B")] if "B" in fit else np.full(d, float(params0.B))) / float(params0.r2)
    crossings = _count_data_crossings(r3, gap_hat)
    crossings_model, entries_model = _count_model_crossings(final["mode"])

    # The fitted run (hard model) at the measured times.
    fitted = Trajectory(
        t=jnp.asarray(t, dtype), ref=jnp.asarray(np.asarray(reference_at(reference, t, dt)), dtype),
        x=jnp.asarray(shaped(final["x"])), mode=jnp.asarray(shaped(final["mode"])), u=jnp.asarray(shaped(final["u"])),
        controller_state=jnp.asarray(shaped(final["controller_state"])),
        diverged=jnp.asarray(shaped(final["diverged"])),
    )
    est = {k: shaped(values[:, j]) for j, k in enumerate(fit)}
    out_params = dataclasses.replace(params0, **{k: jnp.asarray(v, dtype) for k, v in est.items()})
    return IdentifyResult(
        params=out_params,
        fit=fit,
        estimates=est,
        std={k: shaped(values[:, j] * std_log[:, j]) for j, k in enumerate(fit)},
        covariance=shaped(cov),
        loss=shaped(chi2 / n_total),
        chi2=shaped(chi2),
        sigma2=shaped(sigma2),
        noise={c: shaped(scale[:, i]) for i, c in enumerate(CHANNELS)},
        noise_estimated=noise_estimated,
        residual_rms={c: shaped(rms[:, i]) for i, c in enumerate(CHANNELS)},
        misfit={c: shaped(rms[:, i] / data_noise[:, i]) for i, c in enumerate(CHANNELS)},
        n_residuals=n_total,
        n_params=p,
        condition_number=shaped(cond),
        converged=shaped(converged),
        status=shaped(status_best.astype(str)),
        iterations=int(iterations),
        start=shaped(start_won),
        starts={k: (start_values[k] if k in start_values else np.full(n_start, float(getattr(params0, k))))
                for k in fit},
        start_loss=shaped(start_loss),
        run_loss=shaped(run_loss),
        run_start=shaped(order),
        run_estimates={k: shaped(run_values[..., j]) for j, k in enumerate(fit)},
        gap_crossings=shaped(crossings),
        gap_crossings_model=shaped(crossings_model),
        gap_entries_model=shaped(entries_model),
        jacobian="hard" if jacobian_temperature is None else f"smoothed, T = {float(jacobian_temperature):g} rad",
        fitted=fitted,
        residuals=shaped(res_rad),
        history=_history(rows, refit_rows, fit, d, batch, n_total),
        profile=profiles,
        from_profile=shaped(moved),
        wall_time=time.perf_counter() - wall0,
    )


def _chi2_on_grid(problem: "_Problem", points: np.ndarray, scale: np.ndarray, chunk: int) -> np.ndarray:
    """Hard-switch chi2 (D, G) at log-parameter points (D, G, p), ``chunk`` points per dataset per call.

    Every call has the same shape (the last chunk is padded with its own last point), so
    one compiled program serves them all.
    """
    d, g, p = points.shape
    out = np.empty((d, g))
    for a in range(0, g, chunk):
        idx = np.minimum(np.arange(a, a + chunk), g - 1)
        c = problem.evaluate(points[:, idx].reshape(d * chunk, p), scale, jac="none")["chi2"]
        c = np.where(np.isfinite(c), c, np.inf).reshape(d, chunk)
        n = min(chunk, g - a)
        out[:, a:a + n] = c[:, :n]
    return out


def _profile_interval(values: np.ndarray, delta: np.ndarray, q: float) -> tuple:
    """(lo, hi) of the outermost profile points with delta <= q, interpolated in log(value).

    ``values`` and ``delta`` (*batch, G), the values increasing along the last axis; an
    end of the set at the end of the grid gives 0 (lo) or inf (hi).
    """
    lv = np.log(values)
    inside = delta <= q
    g = delta.shape[-1]
    any_in = inside.any(axis=-1)
    i_lo = np.argmax(inside, axis=-1)
    i_hi = g - 1 - np.argmax(inside[..., ::-1], axis=-1)
    take = lambda a, i: np.take_along_axis(a, np.clip(i, 0, g - 1)[..., None], axis=-1)[..., 0]

    def edge(i_in, i_out, open_value):
        d_in, d_out = take(delta, i_in), take(delta, i_out)
        l_in, l_out = take(lv, i_in), take(lv, i_out)
        f = np.clip((q - d_in) / np.where(d_out > d_in, d_out - d_in, 1.0), 0.0, 1.0)
        f = np.where(np.isfinite(d_out), f, 0.0)  # a diverged neighbour: stop at the inside point
        bound = np.exp(l_in + f * (l_out - l_in))
        at_end = (i_out < 0) | (i_out > g - 1)
        return np.where(at_end, open_value, bound)

    lo = edge(i_lo, i_lo - 1, 0.0)
    hi = edge(i_hi, i_hi + 1, np.inf)
    return np.where(any_in, lo, np.nan), np.where(any_in, hi, np.nan)


def reference_at(reference, t, dt) -> np.ndarray:
    """What ``simulate`` reports as r(t) at the times ``t`` [s]: piecewise-constant signals
    at the step's midpoint value (docs/model.md, "References"), smooth ones at t."""
    tk = jnp.asarray(t, jnp.result_type(*jax.tree_util.tree_leaves(reference)))
    return np.asarray(jax.vmap(reference)(tk + 0.5 * dt if reference.piecewise_constant else tk))


def _pinv(a: np.ndarray) -> np.ndarray:
    """Batched inverse of symmetric positive semi-definite matrices (pseudo-inverse if singular)."""
    out = np.empty_like(a)
    for i, m in enumerate(a):
        out[i] = np.linalg.pinv(m, hermitian=True) if np.all(np.isfinite(m)) else np.nan
    return out


def _history(rows, refit_rows, fit, d, batch, n_total) -> IdentifyHistory:
    def stack(rs):
        if not rs:
            return None, None, None, None
        shape = (len(rs),) + batch + (rs[0][0].shape[0] // d,)
        lv = np.stack([r[1] for r in rs])
        return (np.stack([r[0] for r in rs]).reshape(shape) / n_total,
                {f: np.exp(lv[..., j]).reshape(shape) for j, f in enumerate(fit)},
                np.stack([r[2] for r in rs]).reshape(shape), np.stack([r[3] for r in rs]).reshape(shape))

    loss, values, damping, accepted = stack(rows)
    refit_loss, refit_values, _, _ = stack(refit_rows)
    return IdentifyHistory(loss=loss, values=values, damping=damping, accepted=accepted, refit_loss=refit_loss,
                           refit_values=refit_values)
