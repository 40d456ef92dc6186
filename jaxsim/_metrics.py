"""Step-response and trajectory metrics, written branch-free so they jit and vmap.

Two step-metric definitions are offered, because users compare against both:

* :func:`stepinfo` follows MATLAB ``stepinfo`` as documented since R2021a (SettlingTime
  relative to ``|yfinal - yinit|``, TransientTime relative to the peak error), with
  threshold crossings interpolated linearly between samples.
* :func:`stepinfo_python_control` follows python-control 0.10 ``step_info``: no
  ``yinit`` (implicitly 0), sample times only, SettlingMin/Max clamped against
  ``yfinal``.

Both are written for ONE response (``t`` (T,), ``y`` (T,)); batch with ``jax.vmap``.
Every "first/last sample where ..." is a masked reduction over the sample index (a max
of ``where(cond, index, -1)``), every "value over the samples where ..." is a masked
min/max, and every missing value (never rises, never settles) is a ``where`` to NaN. No
Python branch or ``lax.cond`` looks at traced data, so the functions are jittable and
vmappable, and the interpolated crossing times are differentiable in ``y`` almost
everywhere (the double-``where`` trick keeps the guarded divisions NaN-free).

:func:`segment_stepinfo` applies :func:`stepinfo` to each constant piece of a staircase
reference (the paper's reference reverses at t = 10 s), by masking the samples of each
segment rather than slicing, so it also jits.

The remaining helpers (RMSE, mode switches, electrical energy, voltage effort) are plain
reductions over the last (sample) axis and accept leading batch axes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "StepInfo",
    "stepinfo",
    "stepinfo_python_control",
    "segment_stepinfo",
    "segment_starts_from_ref",
    "rmse_arrays",
    "count_switches",
    "control_energy",
    "effort",
    "cvar",
    "STEP_FIELDS",
]


class StepInfo(NamedTuple):
    """Step-response characteristics. A NamedTuple, hence a pytree: under ``jax.vmap``
    or :func:`segment_stepinfo` every field gains the same leading axes.

    Times are in the units of ``t`` [s]; values in the units of ``y`` (e.g. [rad]).
    Fields that do not exist for a response (it never rises, never settles) are NaN, as
    in MATLAB.

    Attributes:
        rise_time: MATLAB ``RiseTime``: time to go from ``rise_limits[0]`` to
            ``rise_limits[1]`` of the way from ``yinit`` to ``yfinal`` [s].
        transient_time: MATLAB ``TransientTime``: first time after which
            ``|y - yfinal| <= ST * max|y - yfinal|`` [s] (MATLAB's "SettlingTime" before
            R2021a). NaN from :func:`stepinfo_python_control`, which has no such field.
        settling_time: MATLAB ``SettlingTime``: first time after which
            ``|y - yfinal| <= ST * |yfinal - yinit|`` [s].
        settling_min: MATLAB ``SettlingMin``: min of ``y`` once the response has risen
            (from the first sample at or past the upper rise threshold).
        settling_max: MATLAB ``SettlingMax``: max of ``y`` once the response has risen.
        overshoot: MATLAB ``Overshoot`` [%], relative to ``yfinal - yinit``.
        undershoot: MATLAB ``Undershoot`` [%], relative to ``yfinal - yinit``.
        peak: MATLAB ``Peak``: peak of ``|y - yinit|`` on the sample grid.
        peak_time: MATLAB ``PeakTime``: the (first) sample time of the peak [s].
    """

    rise_time: jax.Array
    transient_time: jax.Array
    settling_time: jax.Array
    settling_min: jax.Array
    settling_max: jax.Array
    overshoot: jax.Array
    undershoot: jax.Array
    peak: jax.Array
    peak_time: jax.Array


STEP_FIELDS: tuple[str, ...] = StepInfo._fields
"""The MATLAB ``stepinfo`` fields, in order: rise_time ... peak_time."""


# --------------------------------------------------------------------------------------
# Branch-free building blocks
# --------------------------------------------------------------------------------------


def _first_index(cond):
    """Index of the first True of ``cond`` (T,), and whether there is one."""
    # argmax of a boolean returns the first maximum; on an all-False mask it returns 0,
    # which is why the existence flag travels with it.
    return jnp.argmax(cond), jnp.any(cond)


def _last_index(cond):
    """Index of the last True of ``cond`` (T,), or -1 if there is none."""
    idx = jnp.arange(cond.shape[-1])
    return jnp.max(jnp.where(cond, idx, -1))


def _masked_max(x, mask):
    return jnp.max(jnp.where(mask, x, -jnp.inf))


def _masked_min(x, mask):
    return jnp.min(jnp.where(mask, x, jnp.inf))


def _crossing_time(t, v, i, level, interpolate):
    """Time where the linear interpolant of ``v`` between samples i and i+1 hits ``level``.

    With ``interpolate=False`` (a static Python bool) the signal is read as a staircase
    held from each sample to the next, so the crossing is the sample time ``t[i+1]``.

    Args:
        t: (T,) sample times [s].
        v: (T,) sampled signal.
        i: integer index with ``0 <= i < T - 1`` for a meaningful answer; it is clipped,
            so out-of-range indices give a finite (to-be-masked) value.
        level: the crossing level, between ``v[i]`` and ``v[i+1]``.
        interpolate: static; linear interpolation (True) or staircase (False).

    Returns:
        Scalar time in ``[t[i], t[i+1]]``.
    """
    n = t.shape[-1]
    i0 = jnp.clip(i, 0, n - 1)
    i1 = jnp.clip(i + 1, 0, n - 1)
    t0, t1, v0, v1 = t[i0], t[i1], v[i0], v[i1]
    if not interpolate:
        return t1
    dv = v1 - v0
    # Double where: a flat pair (or a clipped i0 == i1) must not divide by zero, even in
    # the branch that is discarded, or its NaN leaks into gradients.
    flat = dv == 0
    frac = jnp.where(flat, 1.0, (level - v0) / jnp.where(flat, 1.0, dv))
    return t0 + jnp.clip(frac, 0.0, 1.0) * (t1 - t0)


def _settle_time(t, y, mask, first, last, yfinal, tol, interpolate):
    """MATLAB-style settling: first time after which ``|y - yfinal| <= tol`` to the end.

    The last violating sample ``i`` (``|y[i] - yfinal| > tol``) is followed by a sample
    inside the band; the exit is interpolated on the segment [i, i+1] at the band edge on
    the side of ``y[i]`` (``yfinal + sign(y[i] - yfinal) * tol``). That edge is crossed
    exactly once on the segment even when the interpolant also crosses ``yfinal`` (the
    response passes through the band between two samples), which interpolating
    ``|y - yfinal|`` instead would get wrong.

    Returns ``t[first]`` if no sample violates, NaN if the last sample violates. A NaN
    sample is outside the band (a comparison with NaN is False, so "not inside" rather
    than "outside" is the test): a response that ends in NaN has not settled.
    """
    viol = mask & ~(jnp.abs(y - yfinal) <= tol)
    i = _last_index(viol)
    n = t.shape[-1]
    side = jnp.sign(y[jnp.clip(i, 0, n - 1)] - yfinal)
    t_exit = _crossing_time(t, y, i, yfinal + side * tol, interpolate)
    return jnp.where(i < 0, t[first], jnp.where(i >= last, jnp.nan, t_exit))


def _stepinfo_masked(t, y, mask, yinit, yfinal, settling_threshold, rise_limits, interpolate):
    """MATLAB ``stepinfo`` over the samples where ``mask`` is True.

    ``mask`` (T,) must select one contiguous run of samples (all of them for
    :func:`stepinfo`, one reference segment for :func:`segment_stepinfo`); samples
    outside it are ignored. An empty mask gives all-NaN.
    """
    n = t.shape[-1]
    idx = jnp.arange(n)
    first, nonempty = _first_index(mask)
    last = _last_index(mask)

    dy = yfinal - yinit
    ok = nonempty & (dy != 0) & jnp.isfinite(dy)
    # ynorm runs from 0 (yinit) to 1 (yfinal) for upward and downward steps alike, so all
    # threshold tests below are one-sided ">=" tests whatever the step direction.
    ynorm = (y - yinit) / jnp.where(ok, dy, 1.0)
    lo, hi = rise_limits[0], rise_limits[1]

    # Rise. The upper crossing is the first sample at or past `hi`; the lower crossing is
    # the LAST sample below `lo` before it (so a response that dips under `lo` again, or
    # starts with an undershoot, is timed on its final pass from lo to hi). Each crossing
    # is interpolated on the segment ending at the first sample past the threshold. A
    # response already past `lo` (or `hi`) at its first sample gets t[first] for that
    # crossing: there is nothing before the data to interpolate with.
    above_hi = mask & (ynorm >= hi)
    i_hi, risen = _first_index(above_hi)
    t_hi = jnp.where(i_hi == first, t[first], _crossing_time(t, ynorm, i_hi - 1, hi, interpolate))
    i_lo = _last_index(mask & (ynorm < lo) & (idx < i_hi))
    t_lo = jnp.where(i_lo < 0, t[first], _crossing_time(t, ynorm, i_lo, lo, interpolate))
    rise_time = jnp.where(risen, t_hi - t_lo, jnp.nan)

    # SettlingMin/Max: over the samples from the upper crossing on (no clamping).
    after_rise = mask & (idx >= i_hi)
    settling_min = jnp.where(risen, _masked_min(y, after_rise), jnp.nan)
    settling_max = jnp.where(risen, _masked_max(y, after_rise), jnp.nan)

    # SettlingTime (R2021a+): band relative to the step size. TransientTime: band relative
    # to the peak error, i.e. the pre-R2021a "SettlingTime".
    err = jnp.abs(y - yfinal)
    settling_time = _settle_time(
        t, y, mask, first, last, yfinal, settling_threshold * jnp.abs(dy), interpolate
    )
    # A non-finite peak error (the response, or yfinal, ran off to inf or NaN) makes the
    # band itself inf or NaN, inside which everything or nothing would be: MATLAB reports
    # such a response as not settled. A zero peak error is a response that never left
    # yfinal, and _settle_time's t[first] is right for it.
    e_max = _masked_max(err, mask)
    transient_time = jnp.where(
        jnp.isfinite(e_max),
        _settle_time(t, y, mask, first, last, yfinal, settling_threshold * e_max, interpolate),
        jnp.nan,
    )

    overshoot = jnp.maximum(0.0, 100.0 * (_masked_max(ynorm, mask) - 1.0))
    undershoot = jnp.maximum(0.0, -100.0 * _masked_min(ynorm, mask))

    # Peak and PeakTime stay on the sample grid, as MATLAB's do.
    dev = jnp.where(mask, jnp.abs(y - yinit), -jnp.inf)
    i_pk = jnp.argmax(dev)
    peak = dev[i_pk]
    # argmax stops at a NaN sample: the peak is then NaN, and so is its time (not the
    # NaN sample's time).
    peak_time = jnp.where(jnp.isnan(peak), jnp.nan, t[i_pk])

    nan = jnp.asarray(jnp.nan, dtype=t.dtype)
    return StepInfo(
        rise_time=jnp.where(ok, rise_time, nan),
        transient_time=jnp.where(nonempty, transient_time, nan),
        settling_time=jnp.where(ok, settling_time, nan),
        settling_min=jnp.where(ok, settling_min, nan),
        settling_max=jnp.where(ok, settling_max, nan),
        overshoot=jnp.where(ok, overshoot, nan),
        undershoot=jnp.where(ok, undershoot, nan),
        peak=jnp.where(nonempty, peak, nan),
        peak_time=jnp.where(nonempty, peak_time, nan),
    )


def _as_float_arrays(t, y):
    dtype = jnp.result_type(jnp.asarray(t), jnp.asarray(y), float)
    return jnp.asarray(t, dtype=dtype), jnp.asarray(y, dtype=dtype), dtype


def _is_traced(*values) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(values))


def _check_times(fn: str, t) -> None:
    """Concrete sample times [s]: finite and strictly increasing."""
    if _is_traced(t):
        return
    tn = np.asarray(t, dtype=float)
    if not np.all(np.isfinite(tn)):
        raise ValueError(f"{fn}: t [s] must be finite (got a NaN or inf sample time)")
    bad = np.flatnonzero(~(np.diff(tn) > 0))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"{fn}: t [s] must be strictly increasing, got t[{k}] = {float(tn[k]):.10g} "
                         f"then t[{k + 1}] = {float(tn[k + 1]):.10g}")


def _check_options(fn: str, settling_threshold, rise_limits) -> None:
    """Concrete ST in (0, 1) and rise limits 0 <= lo < hi <= 1 (fractions of the step)."""
    try:
        lo, hi = rise_limits
    except (TypeError, ValueError):
        raise ValueError(f"{fn}: rise_limits must be a pair (lo, hi) of fractions of the step, "
                         f"got {rise_limits!r}") from None
    if not _is_traced(settling_threshold):
        st = np.asarray(settling_threshold, dtype=float)
        if not np.all((st > 0.0) & (st < 1.0)):
            raise ValueError(f"{fn}: settling_threshold is a fraction of the step in (0, 1) "
                             f"(0.02 is 2 %), got {settling_threshold!r}")
    if not _is_traced(lo, hi):
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if not np.all((0.0 <= lo) & (lo < hi) & (hi <= 1.0)):
            raise ValueError(f"{fn}: rise_limits (lo, hi) must satisfy 0 <= lo < hi <= 1 "
                             f"(fractions of the step), got {rise_limits!r}")


def _check_level(fn: str, name: str, value) -> None:
    """A concrete, explicitly given yinit / yfinal [units of y] must be finite."""
    if value is None or _is_traced(value):
        return
    v = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{fn}: {name} [units of y] must be finite, got {value!r}")


def _check_1d(t, y):
    # Shapes are static, so this check runs at trace time and costs nothing afterwards.
    if t.ndim != 1 or y.shape != t.shape:
        raise ValueError(
            f"expected t and y of the same shape (T,), got {t.shape} and {y.shape}; "
            "batch with jax.vmap"
        )
    if t.shape[0] < 2:
        raise ValueError("need at least two samples")


# --------------------------------------------------------------------------------------
# Public step metrics
# --------------------------------------------------------------------------------------


def stepinfo(
    t, y, *, yinit=None, yfinal=None, settling_threshold=0.02, rise_limits=(0.1, 0.9), interpolate=True
):
    """Step-response characteristics with MATLAB's ``stepinfo`` (R2021a+) definitions.

    Corresponds to MATLAB ``stepinfo(y, t, yfinal, yinit, 'SettlingTimeThreshold', ST,
    'RiseTimeLimits', RT)`` for response data. Definitions, with
    ``ynorm = (y - yinit) / (yfinal - yinit)``:

    * RiseTime: from the last crossing of ``RT[0]`` before the first crossing of
      ``RT[1]`` to that crossing, both in ``ynorm``, interpolated linearly.
    * SettlingTime: first time after which ``|y - yfinal| <= ST * |yfinal - yinit|``;
      the last exit from the band is interpolated to the band edge between the last
      violating sample and the next one. ``t[0]`` if the response never leaves the
      band; NaN if it is still outside at the last sample.
    * TransientTime: the same with the band ``ST * max|y - yfinal|``.
    * SettlingMin/Max: min/max of ``y`` from the first sample at or past ``RT[1]`` on.
    * Overshoot = ``max(0, 100 (max ynorm - 1))``, Undershoot = ``max(0, -100 min ynorm)``.
    * Peak = ``max |y - yinit|`` and PeakTime its sample time (no interpolation).

    Times are the values of ``t`` (not shifted to start at 0): a response sampled from
    ``t[0] = 0`` gives MATLAB's numbers. Downward steps (``yfinal < yinit``) are handled
    through ``ynorm``. ``yfinal == yinit`` makes everything that depends on the step size
    NaN.

    Args:
        t: (T,) increasing sample times [s].
        y: (T,) response samples.
        yinit: scalar value before the step; default 0, as MATLAB's data syntax.
        yfinal: scalar steady-state value; default ``y[-1]``, as MATLAB's data syntax
            (for a system MATLAB uses the DC gain: pass it here).
        settling_threshold: scalar ST, fraction of the step size (default 0.02).
        rise_limits: (lo, hi) fractions of the step for the rise time (default
            (0.1, 0.9)).
        interpolate: static Python bool. True (default): linear interpolation between
            samples, as MATLAB does for continuous-time responses. False: the response
            is a staircase held between samples, so every crossing is the first sample
            past the threshold and SettlingTime is the sample after the last violation;
            this reproduces MATLAB for discrete-time systems (its MIMO example
            ``ss(A, B, C, D, 0.2)`` reports RiseTime 0.4, SettlingTime 3, TransientTime
            2.8, all sample times). When jitting this function directly, mark it static
            (``jax.jit(stepinfo, static_argnames="interpolate")``).

    All of ``yinit``, ``yfinal``, ``settling_threshold`` and ``rise_limits`` may be traced
    arrays (scalars per response), so they can be batched with ``jax.vmap``.

    Returns:
        :class:`StepInfo` of scalars.

    Raises:
        ValueError: for concrete arguments only (traced ones are not known until they
            run): ``t`` [s] not finite and strictly increasing, a non-finite ``yinit`` or
            ``yfinal`` given explicitly, ``settling_threshold`` not in (0, 1),
            ``rise_limits`` not 0 <= lo < hi <= 1, or shapes that do not match. A
            response ``y`` with NaN or inf samples is data, not an error: what it makes
            undefined is NaN, as in MATLAB.
    """
    _check_options("stepinfo", settling_threshold, rise_limits)
    _check_level("stepinfo", "yinit", yinit)
    _check_level("stepinfo", "yfinal", yfinal)
    t, y, dtype = _as_float_arrays(t, y)
    _check_1d(t, y)
    _check_times("stepinfo", t)
    yinit = jnp.zeros((), dtype) if yinit is None else jnp.asarray(yinit, dtype)
    yfinal = y[-1] if yfinal is None else jnp.asarray(yfinal, dtype)
    mask = jnp.ones(t.shape, dtype=bool)
    return _stepinfo_masked(
        t, y, mask, yinit, yfinal, jnp.asarray(settling_threshold, dtype),
        _limits(rise_limits, dtype), bool(interpolate),
    )


def _limits(rise_limits, dtype):
    return (jnp.asarray(rise_limits[0], dtype), jnp.asarray(rise_limits[1], dtype))


def stepinfo_python_control(t, y, *, yfinal=None, settling_threshold=0.02, rise_limits=(0.1, 0.9)):
    """Step-response characteristics with python-control's ``step_info`` definitions.

    Matches ``control.step_info(y, T=t, yfinal=yfinal, SettlingTimeThreshold=ST,
    RiseTimeLimits=RT)`` (python-control 0.10) on response data, which differs from
    MATLAB's :func:`stepinfo` in these ways:

    * no ``yinit``: thresholds are fractions of ``yfinal`` itself (a step from 0);
    * ``yfinal = 0`` means "not given" (as python-control's ``if yfinal:``), so the last
      sample is used;
    * all times are sample times, no interpolation: RiseTime is the difference of the
      first samples with ``sign(yf) (y - RT yf) >= 0``, SettlingTime the sample after
      the last one with ``|y / yf - 1| >= ST`` (note ``>=``), or ``t[0]``;
    * SettlingMin/Max are clamped against ``yfinal``:
      ``min(min(y after rise), yf)`` and ``max(max(y after rise), yf)``;
    * Overshoot uses ``|max(sign(yf) y)| - |yf|``, Undershoot the sample minimising
      ``sign(yf) y``; Peak is ``max |y|`` (not relative to any ``yinit``).

    Where python-control raises (the response never reaches a rise threshold) this
    returns NaN for RiseTime and SettlingMin/Max instead; a non-finite ``yfinal`` gives
    NaN everywhere but Peak/PeakTime = inf, as python-control. TransientTime is NaN:
    python-control does not define it.

    Args:
        t: (T,) increasing sample times [s].
        y: (T,) response samples.
        yfinal: scalar steady-state value; ``None`` or 0 selects ``y[-1]``.
        settling_threshold: scalar ST (default 0.02).
        rise_limits: (lo, hi) fractions of ``yfinal`` (default (0.1, 0.9)).

    Returns:
        :class:`StepInfo` of scalars.

    Raises:
        ValueError: for concrete arguments only: ``t`` [s] not finite and strictly
            increasing, ``settling_threshold`` not in (0, 1), ``rise_limits`` not
            0 <= lo < hi <= 1, or shapes that do not match. A non-finite ``yfinal`` is
            allowed (python-control's unstable-system case, see above).
    """
    _check_options("stepinfo_python_control", settling_threshold, rise_limits)
    t, y, dtype = _as_float_arrays(t, y)
    _check_1d(t, y)
    _check_times("stepinfo_python_control", t)
    n = t.shape[0]
    idx = jnp.arange(n)
    yf = y[-1] if yfinal is None else jnp.asarray(yfinal, dtype)
    yf = jnp.where(yf != 0, yf, y[-1])
    valid = jnp.isfinite(yf)
    sgn = jnp.sign(yf)
    lo, hi = _limits(rise_limits, dtype)
    st = jnp.asarray(settling_threshold, dtype)

    i_lo, has_lo = _first_index(sgn * (y - lo * yf) >= 0)
    i_hi, has_hi = _first_index(sgn * (y - hi * yf) >= 0)
    rise_time = jnp.where(has_lo & has_hi, t[i_hi] - t[i_lo], jnp.nan)

    # With yf == 0 (an all-zero tail) this divides by zero exactly as python-control does.
    outside = jnp.abs(y / yf - 1) >= st
    settled = _last_index(outside) + 1
    settling_time = jnp.where(settled < n, t[jnp.clip(settled, 0, n - 1)], jnp.nan)

    after_rise = idx >= i_hi
    settling_min = jnp.where(has_hi, jnp.minimum(_masked_min(y, after_rise), yf), jnp.nan)
    settling_max = jnp.where(has_hi, jnp.maximum(_masked_max(y, after_rise), yf), jnp.nan)

    dy_os = jnp.abs(jnp.max(sgn * y)) - jnp.abs(yf)
    overshoot = jnp.where(dy_os > 0, jnp.abs(100.0 * dy_os / yf), 0.0)

    y_us = y[jnp.argmin(sgn * y)]
    undershoot = jnp.where(sgn * y_us < 0, -100.0 * y_us / yf, 0.0)

    i_pk = jnp.argmax(jnp.abs(y))
    peak = jnp.abs(y[i_pk])
    peak_time = jnp.where(jnp.isnan(peak), jnp.nan, t[i_pk])  # a NaN sample: no peak time

    nan = jnp.asarray(jnp.nan, dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    return StepInfo(
        rise_time=jnp.where(valid, rise_time, nan),
        transient_time=nan,
        settling_time=jnp.where(valid, settling_time, nan),
        settling_min=jnp.where(valid, settling_min, nan),
        settling_max=jnp.where(valid, settling_max, nan),
        overshoot=jnp.where(valid, overshoot, nan),
        undershoot=jnp.where(valid, undershoot, nan),
        peak=jnp.where(valid, peak, inf),
        peak_time=jnp.where(valid, peak_time, inf),
    )


# --------------------------------------------------------------------------------------
# Piecewise-constant references
# --------------------------------------------------------------------------------------


def segment_stepinfo(
    t, y, ref, segment_starts, *, settling_threshold=0.02, rise_limits=(0.1, 0.9), interpolate=True
):
    """MATLAB-style :func:`stepinfo` for each constant piece of a staircase reference.

    Segment ``k`` holds the samples with ``segment_starts[k] <= t < segment_starts[k+1]``
    (the last runs to the end), matching the right-continuous staircase of
    ``jaxsim._signals.PiecewiseConstant``; a sample within a few ulps of a start time
    counts as at it. For each segment:

    * ``yinit`` = ``y`` at the segment's first sample (the output when the reference
      jumps; for a continuous state this is still the previous segment's response);
    * ``yfinal`` = ``ref`` at the segment's middle sample (the segment's level, read where
      neither a rounding of the jump time nor a jump at the last sample, e.g. a square
      wave reversing exactly at t_final, can reach);
    * times are measured from ``segment_starts[k]``, so e.g. the second segment's
      settling time is the time since the reversal, not since t = 0;
    * only the segment's own samples enter (masked reductions, no traced slicing), so a
      segment that has not settled by its end gets NaN even if it settles later.

    Args:
        t: (T,) increasing sample times [s].
        y: (T,) output samples.
        ref: (T,) reference samples, constant on each segment.
        segment_starts: (S,) segment start times [s], increasing; normally a static tuple
            such as ``(0.0, 10.0)`` for the paper's reference, or the output of
            :func:`segment_starts_from_ref`. An array (even a traced one) also works.
        settling_threshold: scalar ST (default 0.02).
        rise_limits: (lo, hi) rise-time fractions (default (0.1, 0.9)).
        interpolate: static Python bool, as in :func:`stepinfo`.

    Returns:
        :class:`StepInfo` whose fields have shape (S,). Segments without samples are NaN.

    Raises:
        ValueError: for concrete arguments only: ``t`` [s] not finite and strictly
            increasing, ``segment_starts`` [s] not finite and strictly increasing,
            ``settling_threshold`` not in (0, 1), ``rise_limits`` not 0 <= lo < hi <= 1,
            or shapes that do not match.
    """
    _check_options("segment_stepinfo", settling_threshold, rise_limits)
    t, y, dtype = _as_float_arrays(t, y)
    _check_1d(t, y)
    _check_times("segment_stepinfo", t)
    ref = jnp.asarray(ref, dtype)
    if ref.shape != t.shape:
        raise ValueError(f"segment_stepinfo: ref must have the shape of t {t.shape}, got {ref.shape}")
    starts = jnp.atleast_1d(jnp.asarray(segment_starts, dtype))
    if starts.ndim != 1:
        raise ValueError("segment_stepinfo: segment_starts [s] must be one-dimensional")
    if not _is_traced(starts):
        check_segment_starts(starts, "segment_stepinfo: ")
    ends = jnp.concatenate([starts[1:], jnp.full((1,), jnp.inf, dtype)])
    st = jnp.asarray(settling_threshold, dtype)
    limits = _limits(rise_limits, dtype)
    n = t.shape[0]

    # Saved times are often k * dt computed in floating point, so a sample meant to be at
    # the jump can land an ulp before it; a tolerance of a few ulps of the time scale
    # assigns it to the new segment.
    eps = 16 * jnp.finfo(dtype).eps

    def one(start, end):
        # The open end of the last segment stays inf (inf - inf would be NaN).
        end_adj = jnp.where(jnp.isfinite(end), end - eps * (1 + jnp.abs(end)), jnp.inf)
        mask = (t >= start - eps * (1 + jnp.abs(start))) & (t < end_adj)
        first, _ = _first_index(mask)
        last = jnp.clip(_last_index(mask), 0, n - 1)
        level = ref[(first + last + 1) // 2]
        return _stepinfo_masked(t - start, y, mask, y[first], level, st, limits, bool(interpolate))

    return jax.vmap(one)(starts, ends)


def check_segment_starts(starts, prefix: str = "") -> None:
    """A ValueError (its message led by ``prefix``) unless the concrete segment start
    times [s] are finite and strictly increasing."""
    sn = np.asarray(starts, dtype=float)
    if not (np.all(np.isfinite(sn)) and np.all(np.diff(sn) > 0)):
        raise ValueError(f"{prefix}segment_starts [s] must be finite and strictly increasing, got {tuple(sn.tolist())}")


def segment_starts_from_ref(t, ref, *, atol=0.0):
    """Start times of the constant pieces of a concrete staircase reference (numpy).

    Not traceable: the result is meant to be passed as the static ``segment_starts`` of
    :func:`segment_stepinfo`.

    Args:
        t: (T,) sample times [s].
        ref: (T,) reference samples.
        atol: changes of ``ref`` between consecutive samples up to ``atol`` are not
            jumps (default 0: any change is).

    Returns:
        Tuple of floats: ``t[0]``, then the time of the first sample at each new level.
    """
    t = np.asarray(t, dtype=float)
    ref = np.asarray(ref, dtype=float)
    if t.ndim != 1 or ref.shape != t.shape:
        raise ValueError(f"expected t and ref of the same shape (T,), got {t.shape} and {ref.shape}")
    jumps = np.flatnonzero(np.abs(np.diff(ref)) > atol) + 1
    return (float(t[0]),) + tuple(float(t[k]) for k in jumps)


# --------------------------------------------------------------------------------------
# Trajectory metrics (last axis = samples; leading axes are batch)
# --------------------------------------------------------------------------------------


def rmse_arrays(y, ref):
    """Root-mean-square tracking error, as the paper's RMSE.

    Args:
        y: (..., T) output samples (e.g. pendulum angle [rad]).
        ref: (..., T) reference samples on the same grid (broadcastable).

    Returns:
        (...) ``sqrt(mean((y - ref)^2))`` over the samples, in the units of ``y``. The
        sample grid is whatever the caller saved: a uniform grid weights time uniformly.
    """
    e = jnp.asarray(y) - jnp.asarray(ref)
    return jnp.sqrt(jnp.mean(e * e, axis=-1))


def count_switches(mode):
    """Number of changes of an integer mode sequence.

    Args:
        mode: (..., T) integer modes (e.g. contact mode per saved sample).

    Returns:
        (...) int32 count of ``k`` with ``mode[k] != mode[k-1]``. Switches between saved
        samples that revert before the next sample are not seen.
    """
    mode = jnp.asarray(mode)
    return jnp.sum(mode[..., 1:] != mode[..., :-1], axis=-1, dtype=jnp.int32)


def _trapezoid(t, f):
    t = jnp.asarray(t)
    dt = jnp.diff(t, axis=-1)
    return jnp.sum(0.5 * (f[..., 1:] + f[..., :-1]) * dt, axis=-1)


def control_energy(t, v, i):
    """Electrical energy delivered, ``integral |v i| dt``, by the trapezoid rule.

    The absolute value counts regenerated power as spent (a motor drive without energy
    recovery), so the result is the input energy, not the net one.

    Args:
        t: (T,) or (..., T) sample times [s].
        v: (..., T) terminal voltage [V].
        i: (..., T) armature current [A].

    Returns:
        (...) energy [J].
    """
    p = jnp.abs(jnp.asarray(v) * jnp.asarray(i))
    return _trapezoid(t, p)


def effort(t, v):
    """Control effort ``integral v^2 dt`` by the trapezoid rule.

    Args:
        t: (T,) or (..., T) sample times [s].
        v: (..., T) control voltage [V].

    Returns:
        (...) effort [V^2 s].
    """
    v = jnp.asarray(v)
    return _trapezoid(t, v * v)


def cvar(values, alpha: float = 0.95):
    """Conditional value at risk at level ``alpha``: the mean of the worst ``1 - alpha``.

    The empirical CVaR of Rockafellar and Uryasev (2000), alpha being the confidence
    level as in their paper: of n samples the largest floor((1 - alpha) n) count fully
    and the next one with the fractional remainder, all divided by (1 - alpha) n. It
    equals ``VaR + mean(max(x - VaR, 0)) / (1 - alpha)`` with VaR the alpha quantile
    (inverted CDF). ``alpha = 0`` is the mean; ``alpha >= 1 - 1/n`` is the maximum.
    Larger values are worse. Differentiable almost everywhere (through the sort), and
    jittable.

    Args:
        values: (n,) per-sample losses, e.g. RMSE [rad] (any shape; flattened).
        alpha: confidence level in [0, 1) (a Python float: it fixes the weights).

    Returns:
        Scalar CVaR in the units of ``values``: a JAX scalar for a JAX array, a Python
        float for host data (numpy arrays, lists).
    """
    alpha = float(alpha)
    if not (0.0 <= alpha < 1.0):
        raise ValueError(f"cvar: alpha is the confidence level, in [0, 1) (0.95: the worst 5 %), got {alpha!r}")
    # Host data (numpy, lists) stays in numpy float64 whatever JAX's precision mode.
    xp = jnp if isinstance(values, jax.Array) else np
    values = xp.ravel(xp.asarray(values, dtype=None if xp is jnp else float))
    n = values.shape[0]
    if n == 0:
        raise ValueError("cvar needs at least one value")
    k = (1.0 - alpha) * n
    full = min(n, int(math.floor(k + 1e-9)))
    w = np.zeros(n)
    w[:full] = 1.0
    if full < n:
        w[full] = k - full
    w /= k
    worst_first = -xp.sort(-values)
    out = xp.sum(xp.asarray(w, values.dtype) * worst_first)
    return out if xp is jnp else float(out)
