"""The metrics of a run: one vocabulary for ``summarize``, sweeps, tuning and reports.

``METRICS`` names every per-run metric with its unit and definition; ``summarize``
computes all of them from a ``Trajectory`` (any batch shape). Sweeps store exactly these
columns, tuning losses and study reports use these names, and nothing else defines a
metric.
"""

from __future__ import annotations

import functools
import math
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._metrics import STEP_FIELDS, _check_options, control_energy, count_switches, effort, rmse_arrays, segment_starts_from_ref, segment_stepinfo
from ._modes import GAP
from ._simulate import Trajectory

FAILURE_ERROR = math.pi / 2
"""A run whose tracking error |theta1 - r| ever exceeds this [rad] has lost the pendulum."""

# name -> (unit, definition). Step metrics per reference segment k are ``seg{k}_<field>``
# with the fields and units of ``STEP_UNITS``.
METRICS: dict[str, tuple[str, str]] = {
    "rmse": ("rad", "sqrt(mean((theta1 - r)^2)) over the saved samples (the paper's RMSE)"),
    "max_abs_error": ("rad", "max |theta1 - r| over the saved samples"),
    "final_abs_error": ("rad", "|theta1 - r| at the last sample"),
    "mode_switches": ("count", "changes of the contact mode between consecutive saved samples"),
    "gap_entries": ("count", "saved samples in the gap (p = 1) whose predecessor is not"),
    "time_in_gap": ("s", "sum over saved samples in the gap of the interval that follows each (left Riemann sum)"),
    "peak_V_d": ("V", "max |V_d| (applied, after saturation)"),
    "peak_V_a": ("V", "max |V_a| (applied, after saturation)"),
    "peak_i_d": ("A", "max |i_d|"),
    "peak_i_a": ("A", "max |i_a|"),
    "energy_d": ("J", "integral |V_d i_d| dt, trapezoid rule (regenerated power counts as spent)"),
    "energy_a": ("J", "integral |V_a i_a| dt, trapezoid rule"),
    "effort_d": ("V^2 s", "integral V_d^2 dt, trapezoid rule"),
    "effort_a": ("V^2 s", "integral V_a^2 dt, trapezoid rule"),
    "overshoot_ms": ("rad^2", "mean over the samples of max(0, s (theta1 - r))^2, s the sign of the last change of r "
                              "(the first from theta1(0) to r(0)): the excursion past the reference in the direction "
                              "of travel, squared"),
    "voltage_excess_ms": ("V^2", "mean over the samples of max(0, |V_d| - V_lim)^2 + max(0, |V_a| - V_lim)^2, V_lim "
                                 "the voltage_limit option (default inf: 0); a headroom below the saturation"),
    "diverged": ("bool", "the state left divergence_threshold or became non-finite (floats NaN, counts -1)"),
    "lost": ("bool", "not diverged, but |theta1 - r| > pi/2 rad at some sample"),
    "not_settled": ("bool", "neither, but theta1 is outside the settling band of the last segment at t_final "
                            "(not judged where that segment has no step: its level equals theta1 at its start)"),
    "failed": ("bool", "diverged or lost or not_settled (the causes are exclusive, in this order)"),
}

STEP_UNITS: dict[str, str] = {
    "rise_time": "s", "transient_time": "s", "settling_time": "s", "settling_min": "rad", "settling_max": "rad",
    "overshoot": "%", "undershoot": "%", "peak": "rad", "peak_time": "s",
}
"""Units of the per-segment step metrics ``seg{k}_<field>`` (MATLAB ``stepinfo`` fields)."""

_FLAGS = ("diverged", "lost", "not_settled", "failed")


def metric_names(n_segments: int) -> list[str]:
    """Every metric key for a reference with ``n_segments`` constant pieces, in output order."""
    head = ["rmse", "max_abs_error", "final_abs_error"]
    seg = [f"seg{k}_{f}" for k in range(n_segments) for f in STEP_FIELDS]
    return head + seg + [k for k in METRICS if k not in head]


def metric_unit(name: str) -> str:
    """Unit of a metric key (``seg{k}_<field>`` included)."""
    if name in METRICS:
        return METRICS[name][0]
    if name.startswith("seg") and "_" in name:
        field = name.split("_", 1)[1]
        if field in STEP_UNITS:
            return STEP_UNITS[field]
    raise KeyError(f"unknown metric {name!r}; known: {list(METRICS)} and seg<k>_<{', '.join(STEP_UNITS)}>")


def rmse(traj: Trajectory) -> jax.Array:
    """Paper's RMSE of theta1 against the reference over the saved samples [rad].

    Args:
        traj: a ``Trajectory`` (any batch shape).

    Returns:
        (*batch) sqrt(mean((theta1 - r)^2)) over the T saved samples (t = 0 included, a
        uniform grid of spacing save_every * dt). NaN for diverged runs.
    """
    return rmse_arrays(traj.x[..., 0], traj.ref)


def reference_segments(reference, t_final: float) -> tuple[float, ...]:
    """Start times [s] of the constant pieces of a staircase reference; () for a smooth one.

    Needs the reference's concrete values (a reference built inside a jitted function is
    traced: pass the segment starts explicitly there).
    """
    if not getattr(reference, "piecewise_constant", False):
        return ()
    try:
        jumps = reference.jump_times(float(t_final))
    except jax.errors.TracerArrayConversionError:
        raise ValueError("the reference's values are traced (built inside jit): pass segment_starts explicitly, "
                         "e.g. reference_segments(ref, t_final) computed outside") from None
    return (0.0,) + tuple(float(t) for t in jumps)


def step_direction(y0, ref):
    """Sign of the last change of the reference at each sample, (*batch, T).

    The first change is from the initial output ``y0`` (*batch) to ``ref[0]``; 0 until the
    reference has changed.
    """
    prev = jnp.concatenate([jnp.broadcast_to(y0[..., None], y0.shape + (1,)),
                            jnp.broadcast_to(ref[:-1], y0.shape + ref[:-1].shape)], axis=-1)
    jump = ref - prev
    idx = jnp.arange(ref.shape[-1])
    last = jax.lax.cummax(jnp.where(jump != 0, idx, -1), axis=jump.ndim - 1)
    sign_at = jnp.take_along_axis(jnp.sign(jump), jnp.clip(last, 0, None), axis=-1)
    return jnp.where(last >= 0, sign_at, 0.0)


def summarize(traj: Trajectory, segment_starts: Optional[Sequence[float]] = None, *,
              settling_threshold: float = 0.02, voltage_limit: float = math.inf) -> dict:
    """Every metric of ``METRICS`` for each run of a trajectory, as (*batch) arrays.

    Args:
        traj: a ``Trajectory``.
        segment_starts: start times [s] of the constant pieces of the reference, for the
            per-segment step metrics; default: ``traj.segment_starts`` (those of the
            reference ``simulate`` ran, as ``evaluate`` takes them: none for a smooth
            reference, a jump at t_final not counted), else found from ``traj.ref`` (needs
            concrete values; pass them explicitly under jit, e.g.
            ``reference_segments(ref, t_final)``).
        settling_threshold: the settling band of the step metrics, a fraction of each
            step (MATLAB's SettlingTimeThreshold, default 0.02).
        voltage_limit: V_lim of ``voltage_excess_ms`` [V] (default inf).

    Returns:
        dict keyed by ``metric_names(len(segment_starts))``: ``rmse``, ``max_abs_error``,
        ``final_abs_error`` [rad]; per segment k ``seg{k}_<field>`` (MATLAB ``stepinfo``
        definitions with yinit = the output at the segment's first sample, yfinal = the
        segment's reference level, times from the segment start); ``mode_switches``,
        ``gap_entries`` (int32), ``time_in_gap`` [s]; peak voltages [V] and currents [A];
        ``energy_d``/``energy_a`` [J] and ``effort_d``/``effort_a`` [V^2 s];
        ``overshoot_ms`` [rad^2] and ``voltage_excess_ms`` [V^2] (smooth penalties); the flags
        ``diverged``, ``lost``, ``not_settled``, ``failed``. A diverged run's float
        metrics are NaN and its counts -1.
    """
    if segment_starts is None:
        segment_starts = getattr(traj, "segment_starts", None)
    if segment_starts is None:
        t = np.asarray(traj.t)
        # A jump at the last sample starts no segment (the run ends there; as
        # ``reference_segments`` leaves out a jump at t_final).
        segment_starts = [s for s in segment_starts_from_ref(t, np.asarray(traj.ref)) if s < t[-1]] or [float(t[0])]
    starts = tuple(float(s) for s in segment_starts)
    if starts:  # segment_stepinfo's own check, on the concrete value (inside the jit it is traced)
        _check_options("segment_stepinfo", settling_threshold, (0.1, 0.9))
    out = _summarize(traj, starts, settling_threshold, voltage_limit)
    return {k: out[k] for k in metric_names(len(starts)) if k in out}  # jit returns keys sorted


# One compiled program per trajectory shape and segment list, instead of some sixty
# operations dispatched (and, for each new shape, compiled) one by one.
@functools.partial(jax.jit, static_argnames=("starts",))
def _summarize(traj: Trajectory, starts: tuple, settling_threshold, voltage_limit) -> dict:
    y = traj.x[..., 0]
    err = jnp.abs(y - traj.ref)
    out = {"rmse": rmse(traj), "max_abs_error": jnp.max(err, axis=-1), "final_abs_error": err[..., -1]}

    if starts:
        def per_run(theta1):
            return segment_stepinfo(traj.t, theta1, traj.ref, starts, settling_threshold=settling_threshold)

        fn = per_run
        for _ in range(y.ndim - 1):
            fn = jax.vmap(fn)
        info = fn(y)
        for k in range(len(starts)):
            for field in STEP_FIELDS:
                out[f"seg{k}_{field}"] = getattr(info, field)[..., k]
    mode = traj.mode
    in_gap = mode == GAP
    out["mode_switches"] = count_switches(mode)
    out["gap_entries"] = jnp.sum(in_gap[..., 1:] & ~in_gap[..., :-1], axis=-1, dtype=jnp.int32)
    out["time_in_gap"] = jnp.sum(jnp.where(in_gap[..., :-1], jnp.diff(traj.t), 0.0), axis=-1)
    v_d, v_a, i_d, i_a = traj.u[..., 0], traj.u[..., 1], traj.x[..., 4], traj.x[..., 5]
    out["peak_V_d"] = jnp.max(jnp.abs(v_d), axis=-1)
    out["peak_V_a"] = jnp.max(jnp.abs(v_a), axis=-1)
    out["peak_i_d"] = jnp.max(jnp.abs(i_d), axis=-1)
    out["peak_i_a"] = jnp.max(jnp.abs(i_a), axis=-1)
    out["energy_d"] = control_energy(traj.t, v_d, i_d)
    out["energy_a"] = control_energy(traj.t, v_a, i_a)
    out["effort_d"] = effort(traj.t, v_d)
    out["effort_a"] = effort(traj.t, v_a)
    past = jnp.maximum(0.0, step_direction(y[..., 0], traj.ref) * (y - traj.ref))
    out["overshoot_ms"] = jnp.mean(past * past, axis=-1)
    excess = jnp.maximum(0.0, jnp.abs(traj.u) - voltage_limit)
    out["voltage_excess_ms"] = jnp.mean(jnp.sum(excess * excess, axis=-1), axis=-1)
    return _with_flags(out, traj.diverged, starts)


def _with_flags(out: dict, diverged, starts, xp=jnp) -> dict:
    """Mask a diverged run's metrics (floats NaN, counts -1) and add the failure flags.

    ``out`` may hold a subset of the metrics (``evaluate(metrics=...)``): the flags whose
    inputs are missing (``max_abs_error``, the last segment's settling time) are left out.
    ``xp``: ``jax.numpy``, or ``numpy`` for concrete arrays on the host.
    """
    for k, v in out.items():
        out[k] = xp.where(diverged, xp.asarray(np.nan if v.dtype.kind == "f" else -1, v.dtype), v)
    out["diverged"] = diverged
    settle, over = f"seg{len(starts) - 1}_settling_time", f"seg{len(starts) - 1}_overshoot"
    if "max_abs_error" in out and (not starts or (settle in out and over in out)):
        lost = ~diverged & (out["max_abs_error"] > FAILURE_ERROR)
        # Outside the settling band of the last reference segment at t_final. A last
        # segment without a step (its level equals theta1 at its start: a regulation run,
        # a step after t_final) has no band, 2 % of nothing: its step-relative fields are
        # NaN (the overshoot among them, which is finite wherever there is a step), and
        # the run is not judged unsettled.
        unsettled = (xp.isnan(out[settle]) & ~xp.isnan(out[over])) if starts else xp.zeros_like(diverged)
        out["lost"] = lost
        out["not_settled"] = ~diverged & ~lost & unsettled
        out["failed"] = diverged | lost | unsettled
    return {k: out[k] for k in metric_names(len(starts)) if k in out}
