"""Every metric of ``summarize``, streamed: accumulators carried through the simulation.

``evaluate`` runs the same closed loop as ``simulate`` but hands each saved sample to
``MetricsObserver``, which folds it into per-run accumulators: no (batch, T) array is ever
materialised, so memory is O(batch) and the cost is the simulation's plus a few
elementwise updates per sample.

The numbers are ``summarize``'s, definition for definition (tests/test_evaluate.py checks
every key against ``summarize(simulate(...))``):

* sums and extrema (RMSE, error bounds, peaks, mode switches, gap entries and time) are
  running sums / maxima over the samples;
* the trapezoid integrals add ``0.5 (f_prev + f) (t - t_prev)`` per sample;
* the per-segment MATLAB ``stepinfo`` fields follow ``jaxsim._metrics._stepinfo_masked``
  online, segment by segment (segments are static index ranges of the sample grid):
  the rise crossings are interpolated when the normalised response first reaches the
  upper limit and on the last pass below the lower one before it; SettlingMin / Max
  accumulate from the rise on; the settling time is the interpolated exit after the
  last sample outside the band (NaN if the segment ends outside it); the transient time
  uses the band relative to the running peak error, which is exact: the sample that sets
  the final peak error lies outside its own band, so the last violation of the final
  band is never earlier than the final peak, after which the running peak is final.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._metrics import STEP_FIELDS
from ._modes import GAP
from ._signals import paper_reference
from ._simulate import Sample, prepare, run
from ._summary import _with_flags, metric_names, reference_segments


def _crossing(t0, t1, v0, v1, level):
    """Time where the line from (t0, v0) to (t1, v1) hits ``level``, clipped to [t0, t1].

    ``jaxsim._metrics._crossing_time`` with the two samples given: the same operations in
    the same order, so the same bits.
    """
    dv = v1 - v0
    flat = dv == 0
    frac = jnp.where(flat, 1.0, (level - v0) / jnp.where(flat, 1.0, dv))
    return t0 + jnp.clip(frac, 0.0, 1.0) * (t1 - t0)


def segment_tables(n_samples: int, h: float, starts: Sequence[float], dtype) -> dict[str, np.ndarray]:
    """Static per-sample tables of the reference segments on the sample grid.

    A sample belongs to segment k if ``starts[k] <= t < starts[k+1]`` up to the few-ulp
    tolerance of ``segment_stepinfo``, computed in ``dtype`` exactly as the traced code
    computes the sample times (``j * h``).

    Returns:
        ``segment`` (T,) int32 index (-1: in none), ``first`` / ``last`` (T,) bool (the
        sample opens / closes its segment), ``last_index`` (S,) the last sample of each
        segment (-1 if it has none).
    """
    dtype = np.dtype(dtype)
    t = np.arange(n_samples, dtype=dtype) * np.asarray(h, dtype)
    eps = dtype.type(16) * np.finfo(dtype).eps
    starts = np.asarray(starts, dtype)
    seg = np.full(n_samples, -1, np.int32)
    for k, start in enumerate(starts):
        lo = t >= start - eps * (1 + abs(start))
        if k + 1 < len(starts):
            end = starts[k + 1]
            lo &= t < end - eps * (1 + abs(end))
        seg[lo] = k
    first = np.zeros(n_samples, bool)
    last = np.zeros(n_samples, bool)
    last_index = np.full(len(starts), -1, np.int64)
    for k in range(len(starts)):
        idx = np.flatnonzero(seg == k)
        if idx.size:
            first[idx[0]] = True
            last[idx[-1]] = True
            last_index[k] = idx[-1]
    return {"segment": seg, "first": first, "last": last, "last_index": last_index}


def _pack(d: dict, dtype, order: dict):
    """Stack per-lane accumulators of any dtype into one (n, *size) array of ``dtype``.

    The loop then carries one buffer whose update XLA fuses into one kernel (a
    concatenation of elementwise results), instead of one kernel per accumulator:
    measured (batch 1024, 20 s, float64, all metrics) 1.3x the bare simulation against
    2.3x unpacked. Counts and flags are exact in the float dtype (counts < 2^24).
    """
    return jnp.stack([jnp.asarray(d[k]).astype(dtype) for k in order])


def _unpack(a, template: dict) -> dict:
    return {k: a[i].astype(v.dtype) for i, (k, v) in enumerate(template.items())}


@dataclasses.dataclass(frozen=True)
class MetricsObserver:
    """Accumulates ``summarize``'s metrics sample by sample (the observer of ``evaluate``).

    Attributes:
        starts: segment start times [s] (static).
        first_index, last_index: each segment's first and last sample index (-1: none),
            from ``segment_tables``; segments are contiguous runs of samples.
        settling_threshold: the settling band, a fraction of each step.
        rise_limits: (lo, hi) fractions of the step for the rise time.
        voltage_limit: V_lim of ``voltage_excess_ms`` [V].
    """

    starts: tuple
    first_index: tuple
    last_index: tuple
    settling_threshold: float = 0.02
    rise_limits: tuple = (0.1, 0.9)
    voltage_limit: float = float("inf")

    def block_length(self, n_saved: int) -> int:
        return n_saved  # no block-level work: one scan over all samples

    def block(self, state, outs, j0, after):
        return state, outs

    # -- state ------------------------------------------------------------------------

    def _templates(self, shape, dtype):
        zero = jnp.zeros(shape, dtype)
        izero = jnp.zeros(shape, jnp.int32)
        false = jnp.zeros(shape, bool)
        glob = dict(sse=zero, max_err=zero, final_err=zero, switches=izero, entries=izero, gap_time=zero,
                    pk_vd=zero, pk_va=zero, pk_id=zero, pk_ia=zero, e_d=zero, e_a=zero, f_d=zero, f_a=zero,
                    over=zero, vex=zero, direction=zero,
                    prev_mode=izero, pw_d=zero, pw_a=zero, pf_d=zero, pf_a=zero, prev_y=zero, diverged=false)
        seg = dict(yinit=zero, risen=false, t_hi=zero, t_lo=zero, smin=zero, smax=zero, s_viol=false,
                   s_any=false, s_exit=zero, m_err=zero, r_viol=false, r_any=false, r_exit=zero, ymax=zero,
                   ymin=zero, peak=zero, peak_t=zero)
        return glob, seg

    def init(self, z0, n_saved, ref_at):
        dtype = z0.dtype
        shape = z0.shape[1:]
        n_seg = len(self.starts)
        # Each segment's level: the reference at its last sample (summarize's yfinal).
        yfinal = jnp.stack([ref_at(int(i)) if i >= 0 else jnp.asarray(jnp.nan, dtype)
                            for i in self.last_index]) if n_seg else jnp.zeros((0,), dtype)
        glob, seg = self._templates(shape, dtype)
        order = {**glob, **(seg if n_seg else {})}
        acc = _pack(order, dtype, order)
        out = jnp.full((len(STEP_FIELDS), n_seg) + shape, jnp.nan, dtype)
        zero_t = jnp.zeros((), dtype)
        return dict(acc=acc, prev_t=zero_t, first_t=zero_t, prev_r=zero_t, out=out, yfinal=yfinal)

    def update(self, state, s: Sample):
        dtype = s.z.dtype
        glob_t, seg_t = self._templates(s.z.shape[1:], dtype)
        n_glob = len(glob_t)
        acc = state["acc"]
        g = _unpack(acc[:n_glob], glob_t)
        y = s.z[0]
        j = s.j
        t = s.t
        later = j > 0
        e = y - s.ref
        ae = jnp.abs(e)
        v_d, v_a, i_d, i_a = s.u[0], s.u[1], s.z[4], s.z[5]
        p_d, p_a, f_d, f_a = jnp.abs(v_d * i_d), jnp.abs(v_a * i_a), v_d * v_d, v_a * v_a
        in_gap = s.mode == GAP
        h = t - state["prev_t"]
        trap = lambda new, old: jnp.where(later, 0.5 * (old + new) * h, 0.0)
        # The direction of the last change of r (the first from theta1(0) to r(0)).
        jump = s.ref - jnp.where(later, state["prev_r"], y)
        direction = jnp.where(jump != 0, jnp.sign(jump), g["direction"])
        past = jnp.maximum(0.0, direction * e)
        excess = jnp.maximum(0.0, jnp.abs(s.u) - self.voltage_limit)
        new_g = dict(
            sse=g["sse"] + e * e,
            max_err=jnp.maximum(g["max_err"], ae),
            final_err=ae,
            switches=g["switches"] + (later & (s.mode != g["prev_mode"])).astype(jnp.int32),
            entries=g["entries"] + (later & in_gap & (g["prev_mode"] != GAP)).astype(jnp.int32),
            gap_time=g["gap_time"] + jnp.where(later & (g["prev_mode"] == GAP), h, 0.0),
            pk_vd=jnp.maximum(g["pk_vd"], jnp.abs(v_d)), pk_va=jnp.maximum(g["pk_va"], jnp.abs(v_a)),
            pk_id=jnp.maximum(g["pk_id"], jnp.abs(i_d)), pk_ia=jnp.maximum(g["pk_ia"], jnp.abs(i_a)),
            e_d=g["e_d"] + trap(p_d, g["pw_d"]), e_a=g["e_a"] + trap(p_a, g["pw_a"]),
            f_d=g["f_d"] + trap(f_d, g["pf_d"]), f_a=g["f_a"] + trap(f_a, g["pf_a"]),
            over=g["over"] + past * past, vex=g["vex"] + jnp.sum(excess * excess, axis=0), direction=direction,
            prev_mode=s.mode, pw_d=p_d, pw_a=p_a, pf_d=f_d, pf_a=f_a, prev_y=y, diverged=s.bad,
        )
        new_state = dict(state, prev_t=t, prev_r=s.ref)
        if not self.starts:
            return dict(new_state, acc=_pack(new_g, dtype, glob_t)), None
        c = _unpack(acc[n_glob:], seg_t)
        first_index = np.asarray(self.first_index)
        present = first_index >= 0
        firsts = jnp.asarray(np.where(present, first_index, np.iinfo(np.int32).max), jnp.int32)
        lasts = jnp.asarray(np.where(present, self.last_index, -1), jnp.int32)
        seg_of = jnp.sum(j >= firsts) - 1  # the segment whose run of samples j is in
        k = jnp.maximum(seg_of, 0)
        inside = (seg_of >= 0) & (j <= lasts[k])
        opens = inside & (j == firsts[k])
        closes = inside & (j == lasts[k])
        start = jnp.asarray(self.starts, t.dtype)[k]
        yfinal = state["yfinal"][k]
        t_rel = t - start
        first_t = jnp.where(opens, t_rel, state["first_t"])
        new_c = self._segment_update(c, y, g["prev_y"], t_rel, state["prev_t"] - start, yfinal, opens)
        new_c = jax.tree_util.tree_map(lambda a, b: jnp.where(inside, a, b), new_c, c)
        out = jax.lax.cond(closes, lambda o: o.at[:, k].set(self._fields(new_c, first_t, yfinal)), lambda o: o,
                           state["out"])
        return dict(new_state, acc=_pack({**new_g, **new_c}, dtype, {**glob_t, **seg_t}), first_t=first_t, out=out), None

    def _segment_update(self, c, y, y_prev, t, t_prev, yfinal, opens):
        """One sample of the current segment's stepinfo state (``opens``: its first sample)."""
        lo, hi = self.rise_limits
        st = self.settling_threshold
        yinit = jnp.where(opens, y, c["yinit"])
        dy = yfinal - yinit
        ok = (dy != 0) & jnp.isfinite(dy)
        scale = jnp.where(ok, dy, 1.0)
        ynorm = (y - yinit) / scale
        ynorm_prev = (y_prev - yinit) / scale
        # Rise: before the first sample at or past `hi`, each pass below `lo` moves t_lo.
        was_risen = jnp.where(opens, False, c["risen"])
        now_risen = ynorm >= hi
        rises = ~was_risen & now_risen
        t_lo = jnp.where(opens, t, c["t_lo"])
        t_lo = jnp.where(~opens & ~was_risen & (ynorm_prev < lo), _crossing(t_prev, t, ynorm_prev, ynorm, lo), t_lo)
        t_hi = jnp.where(rises, jnp.where(opens, t, _crossing(t_prev, t, ynorm_prev, ynorm, hi)), c["t_hi"])
        risen = was_risen | now_risen
        smin = jnp.where(rises, y, jnp.where(risen, jnp.minimum(c["smin"], y), c["smin"]))
        smax = jnp.where(rises, y, jnp.where(risen, jnp.maximum(c["smax"], y), c["smax"]))
        # Settling: the exit after the last sample outside the band |y - yfinal| <= st |dy|.
        err = jnp.abs(y - yfinal)
        err_prev = y_prev - yfinal
        tol_s = st * jnp.abs(dy)
        s_prev = jnp.where(opens, False, c["s_viol"])
        s_exit = jnp.where(s_prev, _crossing(t_prev, t, y_prev, y, yfinal + jnp.sign(err_prev) * tol_s), c["s_exit"])
        s_viol = err > tol_s
        s_any = jnp.where(opens, False, c["s_any"]) | s_viol
        # Transient: the same with the band relative to the (running) peak error.
        m_err = jnp.maximum(jnp.where(opens, 0.0, c["m_err"]), err)
        tol_r = st * m_err
        r_prev = jnp.where(opens, False, c["r_viol"])
        r_exit = jnp.where(r_prev, _crossing(t_prev, t, y_prev, y, yfinal + jnp.sign(err_prev) * tol_r), c["r_exit"])
        r_viol = err > tol_r
        r_any = jnp.where(opens, False, c["r_any"]) | r_viol
        # Overshoot, undershoot, peak (first sample of the largest |y - yinit|).
        ymax = jnp.where(opens, ynorm, jnp.maximum(c["ymax"], ynorm))
        ymin = jnp.where(opens, ynorm, jnp.minimum(c["ymin"], ynorm))
        dev = jnp.abs(y - yinit)
        new_peak = opens | (dev > c["peak"])
        peak = jnp.where(new_peak, dev, c["peak"])
        peak_t = jnp.where(new_peak, t, c["peak_t"])
        return dict(yinit=yinit, risen=risen, t_hi=t_hi, t_lo=t_lo, smin=smin, smax=smax, s_viol=s_viol,
                    s_any=s_any, s_exit=s_exit, m_err=m_err, r_viol=r_viol, r_any=r_any, r_exit=r_exit, ymax=ymax,
                    ymin=ymin, peak=peak, peak_t=peak_t)

    def _fields(self, c, first_t, yfinal):
        """The nine stepinfo fields of the segment that closes, (9, *size)."""
        nan = jnp.asarray(jnp.nan, c["yinit"].dtype)
        dy = yfinal - c["yinit"]
        ok = (dy != 0) & jnp.isfinite(dy)
        fields = dict(
            rise_time=jnp.where(c["risen"], c["t_hi"] - c["t_lo"], nan),
            transient_time=jnp.where(c["r_viol"], nan, jnp.where(c["r_any"], c["r_exit"], first_t)),
            settling_time=jnp.where(c["s_viol"], nan, jnp.where(c["s_any"], c["s_exit"], first_t)),
            settling_min=jnp.where(c["risen"], c["smin"], nan),
            settling_max=jnp.where(c["risen"], c["smax"], nan),
            overshoot=jnp.maximum(0.0, 100.0 * (c["ymax"] - 1.0)),
            undershoot=jnp.maximum(0.0, -100.0 * c["ymin"]),
            peak=c["peak"],
            peak_time=c["peak_t"],
        )
        needs_ok = ("rise_time", "settling_time", "settling_min", "settling_max", "overshoot", "undershoot")
        return jnp.stack([jnp.where(ok, fields[f], nan) if f in needs_ok else fields[f] for f in STEP_FIELDS])

    def finish(self, state, stacked, last: Sample, t, ref, batch_shape, size):
        state, _ = self.update(state, last)
        glob_t, _ = self._templates(last.z.shape[1:], last.z.dtype)
        g = _unpack(state["acc"][:len(glob_t)], glob_t)
        n = t.shape[0]
        out = {
            "rmse": jnp.sqrt(g["sse"] / n), "max_abs_error": g["max_err"], "final_abs_error": g["final_err"],
            "mode_switches": g["switches"], "gap_entries": g["entries"], "time_in_gap": g["gap_time"],
            "peak_V_d": g["pk_vd"], "peak_V_a": g["pk_va"], "peak_i_d": g["pk_id"], "peak_i_a": g["pk_ia"],
            "energy_d": g["e_d"], "energy_a": g["e_a"], "effort_d": g["f_d"], "effort_a": g["f_a"],
            "overshoot_ms": g["over"] / n, "voltage_excess_ms": g["vex"] / n,
        }
        for k in range(len(self.starts)):
            for i, field in enumerate(STEP_FIELDS):
                out[f"seg{k}_{field}"] = state["out"][i, k]
        out = _with_flags(out, g["diverged"], self.starts)
        if batch_shape:
            out = {k: v.reshape(batch_shape) for k, v in out.items()}
        return out


def evaluate(
    params,
    gains,
    reference: Any = None,
    *,
    metrics: Optional[Sequence[str]] = None,
    segment_starts: Optional[Sequence[float]] = None,
    settling_threshold: float = 0.02,
    voltage_limit: float = float("inf"),
    **simulate_options: Any,
) -> dict:
    """The metrics of every run, streamed through the simulation: ``summarize`` without the trajectory.

    Runs the closed loop exactly as ``simulate(params, gains, reference, **simulate_options)``
    does and returns what ``summarize`` would return for that trajectory (same keys, same
    definitions, ``jaxsim.METRICS``), computed by accumulators carried through the loop:
    memory is O(batch) whatever the horizon, and the metrics cost a few elementwise updates
    per saved sample. ``save_every`` sets the metric grid, as it sets the trajectory's.

    Args:
        params: ``Params`` (any batch shape on the leaves).
        gains: ``Gains``.
        reference: a jaxsim reference (default ``paper_reference()``).
        metrics: the keys to return (default all of ``metric_names(n_segments)``).
        segment_starts: start times [s] of the reference's constant pieces for the step
            metrics; default from the reference (``reference_segments``; none for a smooth
            one). Needed explicitly only when the reference's leaves are traced.
        settling_threshold: the settling band, a fraction of each step, in (0, 1).
        voltage_limit: V_lim of ``voltage_excess_ms`` [V] (default inf: no excess).
        **simulate_options: any option of ``simulate`` (t_final, dt, controller, method,
            save_every, controller_period, contact_law, checkpoint, mode_temperature, x0,
            controller_state0, divergence_threshold).

    Returns:
        dict of (*batch) arrays (floats NaN and counts -1 for diverged runs).

    Raises:
        ValueError: for unknown metric names or invalid options, before any tracing.
    """
    if not (0.0 < float(settling_threshold) < 1.0):
        raise ValueError(f"settling_threshold must be in (0, 1) (a fraction of the step), got {settling_threshold!r}")
    if reference is None:
        # Concrete even when evaluate itself is traced, so its segments are known statically.
        with jax.ensure_compile_time_eval():
            reference = paper_reference(dtype=jnp.result_type(params.m))
    setup = prepare(params, gains, reference, **simulate_options)
    if segment_starts is None:
        segment_starts = reference_segments(reference, setup.t_final)
    starts = tuple(float(s) for s in segment_starts)
    if list(starts) != sorted(starts):
        raise ValueError(f"segment_starts must be increasing [s], got {list(starts)}")
    names = metric_names(len(starts))
    if metrics is not None:
        unknown = [m for m in metrics if m not in names]
        if unknown:
            raise ValueError(f"unknown metric(s) {unknown}; available: {names}")
    opts = setup.options
    n_samples = opts["n_steps"] // opts["save_every"] + 1
    dtype = setup.dtype
    h = np.asarray(opts["save_every"], dtype) * np.asarray(setup.dt, dtype)
    tab = segment_tables(n_samples, h, starts, dtype)
    first_index = [int(np.argmax(tab["segment"] == k)) if i >= 0 else -1 for k, i in enumerate(tab["last_index"])]
    if not float(voltage_limit) >= 0:
        raise ValueError(f"voltage_limit must be >= 0 [V] (inf: none), got {voltage_limit!r}")
    observer = MetricsObserver(starts, tuple(first_index), tuple(int(i) for i in tab["last_index"]),
                               float(settling_threshold), voltage_limit=float(voltage_limit))
    out = run(setup, observer)  # a dict through jit: keys come back sorted
    return {k: out[k] for k in (names if metrics is None else metrics)}


__all__ = ["evaluate", "MetricsObserver", "segment_tables"]
