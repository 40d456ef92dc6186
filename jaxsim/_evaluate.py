"""Every metric of ``summarize``, streamed: accumulators carried through the simulation.

``evaluate`` runs the same closed loop as ``simulate`` but hands the saved samples, a
few at a time, to ``MetricsObserver``, which folds them into per-run accumulators: no
(batch, T) array is ever materialised, so memory is O(batch) whatever the horizon.

The numbers are ``summarize``'s, definition for definition (tests/test_evaluate.py checks
every key against ``summarize(simulate(...))``):

* sums and extrema (RMSE, error bounds, peaks, mode switches, gap entries) are running
  sums / maxima over the samples; the trapezoid integrals and the time in the gap are
  sums over the samples times the (uniform) sample spacing, the first and last sample
  weighted as the rule weights them (the same sums as summarize's up to rounding);
* the per-segment MATLAB ``stepinfo`` fields follow ``jaxsim._metrics._stepinfo_masked``
  online, segment by segment (segments are static index ranges of the sample grid).
  Each event keeps the sample pair it happens on, and the crossing is interpolated
  once, after the loop, from the state the segment closed with: the rise pairs (the
  first sample at or past the upper limit, the last pass upward through the lower one
  before it); the settling exit (the pair after the last sample outside the band; NaN
  if the segment ends outside it); the
  transient exit, with the band relative to the running peak error, which is exact:
  the sample that sets the final peak error lies outside its own band, so the last
  violation of the final band is never earlier than the final peak, after which the
  running peak is final. Overshoot, undershoot and peak come from the extremes of the
  response (normalising is monotone), SettlingMin / Max from the extremes after the
  rise. The rise limits are compared as products, (y - yinit) sign(dy) >= hi |dy|,
  instead of dividing every sample: the same decisions except within a rounding of
  the threshold.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._adjoint import ADJOINT_METRICS, AdjointObserver, unsupported
from ._metrics import STEP_FIELDS, _is_traced, check_segment_starts
from ._modes import GAP
from ._signals import paper_reference
from ._simulate import Sample, prepare, run
from ._summary import _with_flags, metric_names, reference_segments


def _crossing(xp, t0, t1, v0, v1, level):
    """Time where the line from (t0, v0) to (t1, v1) hits ``level``, clipped to [t0, t1].

    ``jaxsim._metrics._crossing_time`` with the two samples given: the same operations in
    the same order, so the same bits.
    """
    dv = v1 - v0
    flat = dv == 0
    frac = xp.where(flat, 1.0, (level - v0) / xp.where(flat, 1.0, dv))
    return t0 + xp.clip(frac, 0.0, 1.0) * (t1 - t0)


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


GRADIENTS = ("autodiff", "adjoint")
"""The ``gradient`` options of ``evaluate``."""

# Sample-runs (saved samples x runs) from which evaluate folds blocks of 8 samples
# instead of 4 (see MetricsObserver): 1024 runs of 20 s at dt = 1 ms are 2.0e7.
LONG_BLOCKS = 1 << 24


# What each run-wide metric is computed from (MetricsObserver.finish / finalize).
_ACCUMULATORS = {
    "rmse": ("sse",), "max_abs_error": ("max_err",), "final_abs_error": ("final_error",),
    "mode_switches": ("switches",), "gap_entries": ("entries",), "time_in_gap": ("gap_n", "last_mode"),
    "peak_V_d": ("pk_vd",), "peak_V_a": ("pk_va",), "peak_i_d": ("pk_id",), "peak_i_a": ("pk_ia",),
    "energy_d": ("s_pd",), "energy_a": ("s_pa",), "effort_d": ("s_fd",), "effort_a": ("s_fa",),
    "overshoot_ms": ("over",), "voltage_excess_ms": ("vex",),
}


@dataclasses.dataclass(frozen=True)
class MetricsObserver:
    """Accumulates ``summarize``'s metrics block by block (the observer of ``evaluate``).

    The loop hands over blocks of a few saved samples; the block's samples are folded in
    one after the other by the same per-sample rules, unrolled, so that XLA fuses each
    accumulator's updates over the block into one vectorised kernel. Why this shape,
    measured on the 2-core Xeon (float64, 1024 runs, 20 s): each accumulator is its own
    CPU kernel, so updating them once per sample cost about as much as the simulation
    step itself (~60 kernels per sample); reductions over a block axis cost ~0.7 ns per
    element, an unrolled chain of 4 elementwise updates ~0.09 ns. Longer blocks run
    faster and compile slower (AMD EPYC, alternating processes): for 1024 runs of 20 s,
    blocks of 8 ran in 0.64-0.65 s against 0.70-0.82 s for blocks of 4; for one 2.8 s
    run, the first call (compile-bound) took 10-20 % longer. So ``evaluate`` takes 8 for
    workloads of at least ``LONG_BLOCKS`` sample-runs and 4 below; 25 took over two
    minutes to compile, so the unrolled chain must stay short.

    The last sample is folded by the loop too (``pads``): the loop runs whole blocks past
    it, and the block that holds it keeps the state after it (a select per accumulator
    per block, on a condition shared by every lane), so nothing is folded outside the
    loop. Measured (AMD EPYC, 2 cores, float64, 1024 runs of 20 s, every metric, cold
    processes in alternation): folding the last sample after the loop, as a separate
    copy of the per-sample updates, made 28 of the 70 kernels outside it and 28 % of the
    program's LLVM IR (the selects add 5 %); without it the compile takes 10-15 % less
    CPU time (4.8-6.2 s against 5.4-6.8 s), the run as long, the same bits but the
    trapezoid integrals' last one (4e-16).

    After the loop, ``finish`` hands over the accumulators the requested metrics need and
    the segments' stepinfo states; ``finalize`` turns them into the metrics (a few
    elementwise formulas, the nine stepinfo fields of every segment and the failure
    flags), on the host when the run is concrete (``evaluate``).

    The running segment's stepinfo state is carried through the loop and, after each
    block, written into that segment's column of a table the loop never reads (each leaf
    (*lanes, n_segments), lanes first as ``finish`` hands it over), so a closing segment
    needs no branch: after the loop each column holds its segment's state as it closed.
    Computed in the compiled program, the fields were ~14 small kernels after the loop;
    handed over as the states and finished on the host, the program (AMD EPYC, 2 cores,
    float64, 1024 x 20 s, every metric, cold processes alternating, three pairs)
    compiled in 2.44-2.69 s instead of 2.84-3.27 s (3.7-4.1 s of CPU instead of
    4.2-4.4 s), and ran as fast (in one process, alternating). When
    every segment starts on a multiple of the block length (the paper's reference and
    every staircase on the step grid), ``block_length`` picks such blocks: each lies in
    one segment and is folded without masks or branches. Otherwise a branch per block
    sends the blocks that open or close a segment to a masked fold, sample by sample.
    Measured (AMD EPYC, 2 cores, float64, 1024 runs, 20 s, paper reference) against a
    branch per block between a mask-free and a masked fold, both unrolled, with the
    fields computed as each segment closed: compile 2.2-2.4 s instead of 2.7-3.2 s in
    alternating processes, with the same bits. A reference that jumps at an odd sample
    (the branch) compiles in 3.5-3.9 s and runs within 10 % of the aligned case.

    Attributes:
        starts: segment start times [s] (static).
        first_index, last_index: each segment's first and last sample index (-1: none),
            from ``segment_tables``; segments are contiguous runs of samples.
        settling_threshold: the settling band, a fraction of each step.
        rise_limits: (lo, hi) fractions of the step for the rise time.
        voltage_limit: V_lim of ``voltage_excess_ms`` [V].
        max_block: the longest block [samples].
        keys: the metrics to return (default all): the compiled program computes only
            what they need.
        n_samples: the run's saved samples, the last one's index ``n_samples - 1``.
    """

    starts: tuple
    first_index: tuple
    last_index: tuple
    settling_threshold: float = 0.02
    rise_limits: tuple = (0.1, 0.9)
    voltage_limit: float = float("inf")
    max_block: int = 4
    keys: Optional[tuple] = None
    n_samples: int = 0

    pads = True
    """The loop folds every sample, the last included, in whole blocks (``_simulate._loop``)."""

    def block_length(self, n_saved: int) -> int:
        # The loop pads the run to whole blocks, so any length tiles it. At most one sample
        # longer than the shortest segment: a block then holds parts of at most two
        # segments, and closes at most one.
        n = n_saved + 1
        lengths = [b - a + 1 for a, b in zip(self.first_index, self.last_index) if a >= 0]
        free = min([self.max_block, n] + [k + 1 for k in lengths])
        # Blocks that start where the segments start (the paper's and every staircase
        # reference on the step grid) fold without masks or branches: preferred unless
        # they would be shorter than 4 samples while unaligned ones are longer.
        aligned = max(d for d in range(1, min(self.max_block, n) + 1) if self._aligned(d))
        return aligned if aligned >= min(4, free) else free

    def _aligned(self, n_b: int) -> bool:
        """Whether blocks of ``n_b`` samples starting at multiples of ``n_b`` lie in one segment each."""
        return all(a % n_b == 0 for a in self.first_index if a >= 0)

    # -- state ------------------------------------------------------------------------

    def init(self, z0, n_saved, ref_at, time_at):
        dtype = z0.dtype
        shape = z0.shape[1:]
        zero = jnp.zeros(shape, dtype)
        izero = jnp.zeros(shape, jnp.int32)
        false = jnp.zeros(shape, bool)
        zt = jnp.zeros((), dtype)
        n_seg = len(self.starts)
        # Each segment's level: the reference at its middle sample (summarize's yfinal).
        yfinal = jnp.stack([ref_at((int(a) + int(b) + 1) // 2) if b >= 0 else jnp.asarray(jnp.nan, dtype)
                            for a, b in zip(self.first_index, self.last_index)]) if n_seg else jnp.zeros((0,), dtype)
        if n_saved != self.n_samples:
            raise ValueError(f"MetricsObserver was built for {self.n_samples} samples, the run saves {n_saved}")
        # prev_*: the last sample folded (after the loop: the run's last sample); bad: its
        # divergence flag.
        glob = dict(sse=zero, max_err=zero, switches=izero, entries=izero, gap_n=izero, pk_vd=zero, pk_va=zero,
                    pk_id=zero, pk_ia=zero, s_pd=zero, s_pa=zero, s_fd=zero, s_fa=zero, over=zero, direction=zero,
                    prev_mode=izero, prev_y=zero, prev_r=zt, bad=false)
        if np.isfinite(self.voltage_limit):
            glob["vex"] = zero
        seg = dict(yinit=zero, risen=false, lo_j=izero, lo_y0=zero, lo_y1=zero, hi_j=izero, hi_y0=zero, hi_y1=zero,
                   smin=zero, smax=zero, ymin=zero, ymax=zero, pk=zero, pk_j=izero, s_viol=false, s_j=izero,
                   s_y0=zero, s_y1=zero, m_err=zero, r_viol=false, r_j=izero, r_y0=zero, r_y1=zero)
        # One column of stepinfo state per segment (see ``_fold``): after the loop each
        # column holds its segment's state as it closed.
        segs = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape + (n_seg,), a.dtype), seg)
        return dict(glob=glob, seg=seg, segs=segs, yfinal=yfinal)

    def block(self, state, samples: Sample, after):
        return self._fold(state, samples), None

    def finish(self, state, stacked, last, n_samples):
        """What the requested metrics need of the state, lanes first: the accumulators
        and, for stepinfo metrics, the segments' states (``finalize`` turns them into the
        metrics).

        Every sample is folded (``pads``): the last sample's values are the accumulators'
        prev_* (``last`` is not computed).
        """
        g = state["glob"]
        _, leaves, entries = self._needs()
        raw = {k: g[k] for k in leaves if k in g}
        if "final_error" in leaves:
            raw["final_error"] = jnp.abs(g["prev_y"] - g["prev_r"])
        if "last_mode" in leaves:
            raw["last_mode"] = g["prev_mode"]
        raw["bad"] = g["bad"]
        if entries:
            raw.update(self._segment_states(state))
        return raw

    def finalize(self, raw, h, dtype, xp=jnp) -> dict:
        """The metrics from ``finish``'s accumulators (any batch shape in front).

        A few elementwise formulas per run, and the stepinfo fields of every segment from
        its state as it closed (``_fields``); ``xp`` is ``numpy`` for concrete arrays:
        they are then computed on the host, where the compiled program would spend its
        compile time on one small kernel per metric or field (see ``Finalizer``).

        Args:
            raw: ``finish``'s dict, its lanes reshaped to the batch.
            h: the sample spacing [s], a scalar of ``dtype``.
            dtype: the run's float dtype.
        """
        n = self.n_samples
        g = raw
        formulas = {
            "rmse": lambda: xp.sqrt(g["sse"] / n), "max_abs_error": lambda: g["max_err"],
            "final_abs_error": lambda: g["final_error"],
            "mode_switches": lambda: g["switches"], "gap_entries": lambda: g["entries"],
            "time_in_gap": lambda: h * (g["gap_n"] - (g["last_mode"] == GAP)).astype(dtype),
            "peak_V_d": lambda: g["pk_vd"], "peak_V_a": lambda: g["pk_va"],
            "peak_i_d": lambda: g["pk_id"], "peak_i_a": lambda: g["pk_ia"],
            # Trapezoid integrals: h times the samples' weighted sum (the end samples halved).
            "energy_d": lambda: h * g["s_pd"], "energy_a": lambda: h * g["s_pa"],
            "effort_d": lambda: h * g["s_fd"], "effort_a": lambda: h * g["s_fa"],
            "overshoot_ms": lambda: g["over"] / n,
            "voltage_excess_ms": lambda: g["vex"] / n if "vex" in g else xp.zeros(g["bad"].shape, dtype),
        }
        wanted, _, entries = self._needs()
        out = {k: f() for k, f in formulas.items() if k in wanted}
        if entries:
            table = self._segment_fields(g, h, dtype, xp)  # (9, n_segments, *batch)
            for i, k in entries:
                out[f"seg{k}_{STEP_FIELDS[i]}"] = table[i, k]
        out = _with_flags(out, g["bad"], self.starts, xp=xp)
        return {k: out[k] for k in (metric_names(len(self.starts)) if self.keys is None else self.keys)}

    def _needs(self):
        """(the metrics to compute, the accumulators and the stepinfo (field, segment) entries
        they read): the requested metrics and what their flags are made of."""
        names = metric_names(len(self.starts))
        wanted = set(names if self.keys is None else self.keys)
        if wanted & {"lost", "not_settled", "failed"}:
            last = len(self.starts) - 1
            wanted |= {"max_abs_error"} | ({f"seg{last}_settling_time", f"seg{last}_overshoot"} if self.starts else set())
        leaves = [a for m, acc in _ACCUMULATORS.items() if m in wanted for a in acc]
        entries = [(i, k) for k in range(len(self.starts)) for i, f in enumerate(STEP_FIELDS)
                   if f"seg{k}_{f}" in wanted]
        return wanted, tuple(dict.fromkeys(leaves)), entries

    def assemble(self, lanes, t, ref, batch_shape):
        return {k: v.reshape(batch_shape + v.shape[1:]) for k, v in lanes.items()} if batch_shape else lanes

    # -- folding a block ----------------------------------------------------------------

    def _fold(self, state, s: Sample):
        """Fold the samples of ``s`` into the state.

        The loop's last block may run past the run's last sample (``pads``): its first
        ``kept`` samples are the run's, and it keeps the state after them.
        """
        n_b = s.j.shape[0]
        kept = self.n_samples % n_b  # 0: the run fills whole blocks
        if kept:
            last_block = s.j[0] == self.n_samples - kept  # the same for every lane

        def keep(states):
            # The state after the block, or after its kept samples in the last block.
            if not kept:
                return states[-1]
            return jax.tree_util.tree_map(lambda a, b: jnp.where(last_block, a, b), states[kept - 1], states[-1])

        g = state["glob"]
        y_prev = g["prev_y"]  # the sample before the block
        gs = []
        # Jitted so that the unrolled samples trace and lower the updates once, not once
        # per sample; XLA inlines the calls (the same bits, the same kernels). Measured
        # (AMD EPYC, 1024 x 20 s, every metric, one process alternating, 12 rounds):
        # tracing 0.21 s instead of 0.25 s and lowering 0.14 s instead of 0.17 s (medians).
        global_at = jax.jit(self._global)
        segment_at = jax.jit(self._segment_update)
        for q in range(n_b):  # unrolled: see the class docstring
            g = global_at(g, s.j[q], s.z[q], s.mode[q], s.u[q], s.ref[q], s.bad[q])
            gs.append(g)
        state = dict(state, glob=keep(gs))
        if not self.starts:
            return state
        first_np = np.asarray(self.first_index)
        present = first_np >= 0
        if not present.any():
            return state
        starts_late = first_np[present].min() > 0  # samples before the first segment
        # The segment of sample j: the last present segment whose first sample is <= j
        # (-1 before the first); segments without samples are skipped.
        which = jnp.asarray(np.flatnonzero(present), jnp.int32)
        opening = jnp.asarray(first_np[present], jnp.int32)
        segment_of = lambda jj: (lambda pos: jnp.where(pos >= 0, which[jnp.maximum(pos, 0)], -1))(
            jnp.sum(jj[..., None] >= opening, axis=-1) - 1)
        firsts = jnp.asarray(np.where(present, first_np, np.iinfo(np.int32).max), jnp.int32)
        lasts = jnp.asarray(np.where(present, self.last_index, -1), jnp.int32)
        j = s.j.astype(jnp.int32)
        ys = [s.z[q, 0] for q in range(n_b)]
        prevs = [y_prev] + ys[:-1]
        segs = state["segs"]
        # The running segment's state is carried as it is (``seg``); after each block it is
        # also written into its segment's column, which the loop never reads: the last
        # write to a column is its segment's state as it closed, and the writes need no
        # branch.
        put = lambda segs, k, c: jax.tree_util.tree_map(
            lambda buf, v: jax.lax.dynamic_update_index_in_dim(buf, v, k, buf.ndim - 1), segs, c)
        c = state["seg"]

        def unmasked(c, segs, k, opens):
            # A block inside segment k that can open it only at its first sample.
            new, yfinal, news = c, state["yfinal"][k], []
            for q in range(n_b):  # unrolled: see the class docstring
                new = segment_at(new, ys[q], prevs[q], j[q], yfinal, opens if q == 0 else jnp.asarray(False))
                news.append(new)
            new = keep(news)
            return new, put(segs, k, new)

        if self._aligned(n_b):
            # Every block lies in one segment: no masks.
            seg = segment_of(j[0])
            k = jnp.maximum(seg, 0)
            new, new_segs = unmasked(c, segs, k, j[0] == firsts[k])
            if starts_late:  # a block before the first segment leaves the state as it is
                inside = seg >= 0
                new = jax.tree_util.tree_map(lambda a, b: jnp.where(inside, a, b), new, c)
                new_segs = jax.tree_util.tree_map(lambda a, b: jnp.where(inside, a, b), new_segs, segs)
            return dict(state, seg=new, segs=new_segs)
        # Blocks may straddle a boundary: those inside one segment that neither open nor
        # close it (nearly all) take the unmasked fold; the others fold sample by sample,
        # each masked by its segment and written into its column, in a loop (one copy of the
        # update, not n_b: their run time is negligible, their compile time is not).
        seg_of = segment_of(j)  # (B,)
        k_of = jnp.maximum(seg_of, 0)
        inside = (seg_of >= 0) & (j <= lasts[k_of])
        opens = inside & (j == firsts[k_of])
        closes = inside & (j == lasts[k_of])
        ys_b = jnp.stack(ys)
        prevs_b = jnp.stack(prevs)

        def masked(args):
            def one(q, carry):
                c, segs = carry
                new = self._segment_update(c, ys_b[q], prevs_b[q], j[q], state["yfinal"][k_of[q]], opens[q])
                c = jax.tree_util.tree_map(lambda a, b: jnp.where(inside[q], a, b), new, c)
                return c, put(segs, k_of[q], c)

            return jax.lax.fori_loop(0, n_b, one, args)

        plain = jnp.all(inside) & ~jnp.any(opens | closes)
        c, segs = jax.lax.cond(plain, lambda args: unmasked(*args, k_of[0], jnp.asarray(False)), masked, (c, segs))
        return dict(state, seg=c, segs=segs)

    def _segment_states(self, state):
        """The segments' stepinfo states as they closed, (*lanes, n_segments) each (the
        loop keeps them lanes first), with each segment's level ``yfinal``."""
        segs = state["segs"]
        out = {f"seg_{n}": a for n, a in segs.items()}
        out["seg_yfinal"] = jnp.broadcast_to(state["yfinal"], segs["yinit"].shape)
        return out

    def _segment_fields(self, g, h, dtype, xp):
        """The stepinfo table (9, n_segments, *batch) from ``_segment_states``' arrays
        (``finalize``'s ``raw``, batch in front).

        Elementwise over the segments, so it is traced and compiled once whatever their
        number.
        """
        n_seg = len(self.starts)
        c = {k[4:]: xp.moveaxis(v, -1, 0) for k, v in g.items() if k.startswith("seg_")}  # (n_segments, *batch)
        size = c["yinit"].shape[1:]
        col = lambda a: xp.asarray(a).reshape((-1,) + (1,) * len(size))
        firsts = np.asarray(self.first_index)
        present = firsts >= 0
        k = np.arange(n_seg)
        table = self._fields(c, col(k), c["yfinal"], h, col(np.where(present, firsts, 0)), dtype, xp)
        return xp.where(col(present)[None], table, xp.asarray(np.nan, dtype))

    def _global(self, g, j, z, mode, u, r, bad):
        """One sample of the run-wide accumulators (minimal state: each is a kernel)."""
        y = z[0]
        later = j > 0
        e = y - r
        v_d, v_a, i_d, i_a = u[0], u[1], z[4], z[5]
        w = jnp.where(later & (j < self.n_samples - 1), 1.0, 0.5).astype(y.dtype)  # trapezoid weight
        # The direction of the last change of r (the first from theta1(0) to r(0)).
        jump = r - jnp.where(later, g["prev_r"], y)
        direction = jnp.where(jump != 0, jnp.sign(jump), g["direction"])
        past = jnp.maximum(0.0, direction * e)
        in_gap = mode == GAP
        new = dict(
            sse=g["sse"] + e * e,
            max_err=jnp.maximum(g["max_err"], jnp.abs(e)),
            switches=g["switches"] + (later & (mode != g["prev_mode"])).astype(jnp.int32),
            entries=g["entries"] + (later & in_gap & (g["prev_mode"] != GAP)).astype(jnp.int32),
            gap_n=g["gap_n"] + in_gap.astype(jnp.int32),
            pk_vd=jnp.maximum(g["pk_vd"], jnp.abs(v_d)), pk_va=jnp.maximum(g["pk_va"], jnp.abs(v_a)),
            pk_id=jnp.maximum(g["pk_id"], jnp.abs(i_d)), pk_ia=jnp.maximum(g["pk_ia"], jnp.abs(i_a)),
            s_pd=g["s_pd"] + w * jnp.abs(v_d * i_d), s_pa=g["s_pa"] + w * jnp.abs(v_a * i_a),
            s_fd=g["s_fd"] + w * (v_d * v_d), s_fa=g["s_fa"] + w * (v_a * v_a),
            over=g["over"] + past * past, direction=direction, prev_mode=mode, prev_y=y, prev_r=r, bad=bad,
        )
        if "vex" in g:
            excess = jnp.maximum(0.0, jnp.abs(u) - self.voltage_limit)
            new["vex"] = g["vex"] + jnp.sum(excess * excess, axis=0)
        return new

    def _segment_update(self, c, y, y_prev, j, yfinal, opens):
        """One sample j of the current segment's stepinfo state (``opens``: its first sample).

        The online form of ``jaxsim._metrics._stepinfo_masked`` (see the module docstring).
        Events keep the sample pair they happen on (its index and the two values), and the
        crossings are interpolated once, when the segment closes (``_fields``).
        """
        lo, hi = self.rise_limits
        st = self.settling_threshold
        yinit = jnp.where(opens, y, c["yinit"])
        dy = yfinal - yinit
        ady = jnp.abs(dy)
        sgn = jnp.sign(dy)
        # The normalised response (y - yinit) / dy against the rise limits, as products.
        up = (y - yinit) * sgn >= hi * ady
        below_prev = (y_prev - yinit) * sgn < lo * ady
        none = jnp.full_like(c["lo_j"], -1)
        was_risen = ~opens & c["risen"]
        rises = ~was_risen & up
        lo_pair = ~opens & ~was_risen & below_prev  # the pair (j - 1, j) passes `lo` upward
        lo_j = jnp.where(lo_pair, j, jnp.where(opens, none, c["lo_j"]))
        hi_j = jnp.where(rises, j, jnp.where(opens, none, c["hi_j"]))
        risen = was_risen | up
        smin = jnp.where(rises, y, jnp.where(risen, jnp.minimum(c["smin"], y), c["smin"]))
        smax = jnp.where(rises, y, jnp.where(risen, jnp.maximum(c["smax"], y), c["smax"]))
        ymin = jnp.where(opens, y, jnp.minimum(c["ymin"], y))
        ymax = jnp.where(opens, y, jnp.maximum(c["ymax"], y))
        dev = jnp.abs(y - yinit)
        new_peak = opens | (dev > c["pk"])
        # Settling: the pair after the last sample outside |y - yfinal| <= st |dy|.
        err = jnp.abs(y - yfinal)
        s_prev = ~opens & c["s_viol"]
        s_j = jnp.where(s_prev, j, jnp.where(opens, none, c["s_j"]))
        # Transient: the same with the band relative to the running peak error.
        m_err = jnp.maximum(jnp.where(opens, 0.0, c["m_err"]), err)
        r_prev = ~opens & c["r_viol"]
        r_j = jnp.where(r_prev, j, jnp.where(opens, none, c["r_j"]))
        keep = lambda ev, a, b: jnp.where(ev, a, b)
        return dict(
            yinit=yinit, risen=risen,
            lo_j=lo_j, lo_y0=keep(lo_pair, y_prev, c["lo_y0"]), lo_y1=keep(lo_pair, y, c["lo_y1"]),
            hi_j=hi_j, hi_y0=keep(rises, y_prev, c["hi_y0"]), hi_y1=keep(rises, y, c["hi_y1"]),
            smin=smin, smax=smax, ymin=ymin, ymax=ymax,
            pk=jnp.where(new_peak, dev, c["pk"]), pk_j=jnp.where(new_peak, j, c["pk_j"]),
            s_viol=~(err <= st * ady), s_j=s_j, s_y0=keep(s_prev, y_prev, c["s_y0"]), s_y1=keep(s_prev, y, c["s_y1"]),
            m_err=m_err, r_viol=~(err <= st * m_err), r_j=r_j, r_y0=keep(r_prev, y_prev, c["r_y0"]),
            r_y1=keep(r_prev, y, c["r_y1"]),
        )

    def _fields(self, c, k, yfinal, h, first, dtype, xp):
        """The nine stepinfo fields of the segment k that closes, (9, *size)."""
        nan = xp.asarray(np.nan, dtype)
        start = xp.asarray(np.asarray(self.starts, dtype))[k]
        # Sample j's time from the segment start, as sampled (j cast first: numpy would
        # promote int32 x float32 to float64).
        time = lambda jj: jj.astype(dtype) * h - start
        lo, hi = self.rise_limits
        st = self.settling_threshold
        yinit = c["yinit"]
        dy = yfinal - yinit
        ok = (dy != 0) & xp.isfinite(dy)
        scale = xp.where(ok, dy, 1.0)
        norm = lambda v: (v - yinit) / scale
        t_first = time(first)
        t_hi = xp.where(c["hi_j"] == first, t_first,
                        _crossing(xp, time(c["hi_j"] - 1), time(c["hi_j"]), norm(c["hi_y0"]), norm(c["hi_y1"]), hi))
        t_lo = xp.where(c["lo_j"] < 0, t_first,
                        _crossing(xp, time(c["lo_j"] - 1), time(c["lo_j"]), norm(c["lo_y0"]), norm(c["lo_y1"]), lo))

        def exit_time(jj, y0, y1, tol):
            return _crossing(xp, time(jj - 1), time(jj), y0, y1, yfinal + xp.sign(y0 - yfinal) * tol)

        settle = xp.where(c["s_viol"], nan, xp.where(c["s_j"] >= 0, exit_time(c["s_j"], c["s_y0"], c["s_y1"],
                                                                                 st * xp.abs(dy)), t_first))
        transient = xp.where(c["r_viol"], nan, xp.where(c["r_j"] >= 0, exit_time(c["r_j"], c["r_y0"], c["r_y1"],
                                                                                    st * c["m_err"]), t_first))
        # The normalised extremes are the extremes of y, mapped (monotone in y).
        y_hi, y_lo = xp.where(scale > 0, c["ymax"], c["ymin"]), xp.where(scale > 0, c["ymin"], c["ymax"])
        fields = dict(
            rise_time=xp.where(c["risen"], t_hi - t_lo, nan),
            transient_time=transient,
            settling_time=settle,
            settling_min=xp.where(c["risen"], c["smin"], nan),
            settling_max=xp.where(c["risen"], c["smax"], nan),
            overshoot=xp.maximum(0.0, 100.0 * (norm(y_hi) - 1.0)),
            undershoot=xp.maximum(0.0, -100.0 * norm(y_lo)),
            peak=c["pk"],
            peak_time=time(c["pk_j"]),
        )
        needs_ok = ("rise_time", "settling_time", "settling_min", "settling_max", "overshoot", "undershoot")
        return xp.stack([xp.where(ok, fields[f], nan) if f in needs_ok else fields[f] for f in STEP_FIELDS])


# The keywords evaluate passes on to simulate's preparation (t_final, dt, controller, ...).
_SIMULATE_OPTIONS = tuple(name for name in inspect.signature(prepare).parameters
                          if name not in ("params", "gains", "reference"))


def _check_option_names(caller: str, options) -> None:
    """A TypeError naming the caller (not an internal function) for an unknown keyword."""
    for name in options:
        if name not in _SIMULATE_OPTIONS:
            close = difflib.get_close_matches(name, _SIMULATE_OPTIONS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise TypeError(f"{caller}() got an unexpected keyword argument {name!r}{hint}")


def evaluate(
    params,
    gains,
    reference: Any = None,
    *,
    metrics: Optional[Sequence[str]] = None,
    segment_starts: Optional[Sequence[float]] = None,
    settling_threshold: float = 0.02,
    voltage_limit: float = float("inf"),
    gradient: str = "autodiff",
    switch_times: bool = False,
    _raw: bool = False,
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
        metrics: the keys to return (default all of ``metric_names(n_segments)``); only
            what they need is computed (``metrics=["rmse"]`` compiles and runs faster).
        segment_starts: start times [s] of the reference's constant pieces for the step
            metrics; default from the reference (``reference_segments``; none for a smooth
            one). Needed explicitly only when the reference's leaves are traced.
        settling_threshold: the settling band, a fraction of each step, in (0, 1).
        voltage_limit: V_lim of ``voltage_excess_ms`` [V] (default inf: no excess).
        gradient: how reverse mode differentiates the run: ``"autodiff"`` (default: JAX's
            own derivatives of the loop, every metric and option) or ``"adjoint"`` (the
            hand-written adjoint of ``jaxsim._adjoint``: several times cheaper gain
            gradients, for ``metrics`` among ``rmse`` and ``diverged`` and the options that
            module covers; reverse mode only, since ``jax.jvp`` cannot pass through it;
            each device's lanes in one block unless ``lane_block`` is given).
        switch_times: with ``gradient="adjoint"``, add to the gradient how the mesh's mode
            switches move in time (the saltation term of ``jaxsim._adjoint._saltation``):
            the gradient of the continuous-time loss rather than the exact derivative of
            the fixed-step loop, whose switches sit on the step grid. On the 20 s paper run
            it brings the back-calculation gradient from 1.02 % to 0.55 % of the
            event-located truth (docs/tuning.md), for about 20 % more backward time.
            Gains and initial state only (not the plant parameters).
        **simulate_options: any option of ``simulate`` (t_final, dt, controller, method,
            save_every, controller_period, contact_law, checkpoint, mode_temperature, x0,
            controller_state0, divergence_threshold).

    Returns:
        dict of (*batch) arrays (floats NaN and counts -1 for diverged runs). With the
        internal ``_raw=True`` (``gradient="autodiff"``): the loop's accumulators and the
        ``Finalizer`` that turns them into that dict.

    Raises:
        ValueError: for unknown metric names or invalid options, before any tracing.
    """
    if _raw and gradient != "autodiff":
        raise ValueError("_raw=True is for gradient='autodiff'")
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")
    if switch_times and gradient != "adjoint":
        raise ValueError("switch_times=True is a term of the hand-written adjoint: pass gradient='adjoint'")
    if not (0.0 < float(settling_threshold) < 1.0):
        raise ValueError(f"settling_threshold must be in (0, 1) (a fraction of the step), got {settling_threshold!r}")
    if reference is None:
        # Concrete even when evaluate itself is traced, so its segments are known statically.
        with jax.ensure_compile_time_eval():
            reference = paper_reference(dtype=jnp.result_type(params.m))
    if gradient == "adjoint" and simulate_options.get("lane_block") is None:
        # The adjoint runs each device's lanes in one block: as fast as cache-sized blocks
        # (1.0717 s against 1.0766 s for 4096 x 2 s value-and-gradients, alternating) and
        # a loop level less to compile (5.6 s against 6.4 s in the same run).
        simulate_options = dict(simulate_options, lane_block=0)
    _check_option_names("evaluate", simulate_options)
    setup = prepare(params, gains, reference, **simulate_options)
    if segment_starts is None:
        segment_starts = reference_segments(reference, setup.t_final)
    starts = tuple(float(s) for s in segment_starts)
    check_segment_starts(starts)
    late = [s for s in starts if s >= setup.t_final]
    if late:
        raise ValueError(f"segment_starts [s] must lie before t_final = {setup.t_final:g} s (a segment that "
                         f"starts at or after the run's end has no samples), got {starts}")
    names = metric_names(len(starts))
    if isinstance(metrics, str):
        raise ValueError(f"metrics is a list of metric names, e.g. [{metrics!r}], got the string {metrics!r}")
    if metrics is not None:
        unknown = [m for m in metrics if m not in names]
        if unknown:
            raise ValueError(f"unknown metric(s) {unknown}; available: {names}")
    opts = setup.options
    n_samples = opts["n_steps"] // opts["save_every"] + 1
    if gradient == "adjoint":
        return _evaluate_adjoint(setup, metrics, n_samples, switch_times)
    dtype = setup.dtype
    h = np.asarray(opts["save_every"], dtype) * np.asarray(setup.dt, dtype)
    tab = segment_tables(n_samples, h, starts, dtype)
    first_index = [int(np.argmax(tab["segment"] == k)) if i >= 0 else -1 for k, i in enumerate(tab["last_index"])]
    try:
        voltage_limit = float(voltage_limit)
    except (TypeError, ValueError):
        raise ValueError(f"voltage_limit must be a number >= 0 [V] (inf: none), got {voltage_limit!r}") from None
    if not voltage_limit >= 0:
        raise ValueError(f"voltage_limit must be >= 0 [V] (inf: none), got {voltage_limit!r}")
    observer = MetricsObserver(starts, tuple(first_index), tuple(int(i) for i in tab["last_index"]),
                               float(settling_threshold), voltage_limit=float(voltage_limit),
                               keys=None if metrics is None else tuple(dict.fromkeys(metrics)), n_samples=n_samples,
                               max_block=8 if n_samples * int(np.prod(setup.batch_shape)) >= LONG_BLOCKS else 4)
    finalize = Finalizer(observer, float(h), dtype.name)
    raw = run(setup, observer)
    return (raw, finalize) if _raw else finalize(raw)


@dataclasses.dataclass(frozen=True)
class Finalizer:
    """The last step of ``evaluate``: the metrics from the loop's accumulators.

    A pytree without leaves (static), so a jitted function can return it beside the
    accumulators (``evaluate(..., _raw=True)``) and the caller finish on the host, as
    ``jaxsim.sweep`` does. Concrete accumulators are finished on the host: in the compiled
    program the last formulas were one small kernel per metric (~35), each costing ~10-30
    ms of compile to run for microseconds. Measured (AMD EPYC, 2 cores, 1024 x 20 s, every
    metric, cold processes alternating, four of each): the program compiled in 2.86-2.93 s
    instead of 3.03-3.27 s, and the first call took 4.1-4.5 s instead of 4.6-4.8 s.

    Attributes:
        observer: the run's ``MetricsObserver``.
        h: the sample spacing [s]; dtype: the run's float dtype (its name).
    """

    observer: MetricsObserver
    h: float
    dtype: str

    def __call__(self, raw) -> dict:
        """The metrics, traced into the caller's program or computed on the host."""
        if _is_traced(raw):
            return self.observer.finalize(raw, np.asarray(self.h, self.dtype), np.dtype(self.dtype))
        out = self.on_host(raw)
        # A transfer (jnp.asarray would compile a copy per dtype), in the metrics' order.
        return dict(zip(out, jax.device_put(list(out.values()))))

    def on_host(self, raw) -> dict:
        """The metrics as numpy arrays, from concrete accumulators."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.observer.finalize(jax.device_get(raw), np.asarray(self.h, self.dtype), np.dtype(self.dtype),
                                          xp=np)


jax.tree_util.register_static(Finalizer)


def adjoint_unsupported(params, gains, reference=None, **simulate_options) -> Optional[str]:
    """What of these ``simulate`` options ``evaluate(gradient="adjoint")`` does not cover (None: all).

    The same validation as ``evaluate`` (a ValueError for invalid options), nothing traced.
    """
    if reference is None:
        with jax.ensure_compile_time_eval():
            reference = paper_reference(dtype=jnp.result_type(params.m))
    return _unsupported(prepare(params, gains, reference, **simulate_options))


def _unsupported(setup) -> Optional[str]:
    temperature, sensor = setup.arrays[6], setup.arrays[8]
    return unsupported(setup.options, sensor=sensor, temperature=temperature)


def _evaluate_adjoint(setup, metrics, n_samples, switch_times=False) -> dict:
    """``evaluate``'s RMSE through ``jaxsim._adjoint.tracking_sse``."""
    if metrics is None or not set(metrics) <= set(ADJOINT_METRICS):
        raise ValueError(f"gradient='adjoint' computes the metrics {ADJOINT_METRICS} only; pass metrics= a "
                         f"subset of them (got {'all' if metrics is None else list(metrics)})")
    why = _unsupported(setup)
    if why is not None:
        raise ValueError(f"gradient='adjoint' does not cover {why}; use gradient='autodiff'")
    out = run(setup, AdjointObserver(switch_times=switch_times))
    bad = out["diverged"]
    rmse = jnp.sqrt(out["sse"] / n_samples)
    got = {"rmse": jnp.where(bad, jnp.asarray(jnp.nan, rmse.dtype), rmse), "diverged": bad}
    return {k: got[k] for k in metrics}


__all__ = ["adjoint_unsupported", "evaluate", "GRADIENTS", "MetricsObserver", "segment_tables"]
