"""Running a sweep: chunked, sharded over devices, resumable, with per-sample metrics.

The data path of one chunk (one jitted function; ``evaluate`` shards it over the devices
and blocks each device's share, as every batched call does):

    sample columns (b,) -> Params / Gains leaves with a batch axis -> evaluate (the
    closed loop with streamed metrics, batch-minor inside) -> per-sample metrics (b,)
    [+ trajectories, only when asked for: a second simulation that stores them]

No (b, T) array exists unless trajectories are asked for, so a chunk's memory is O(b).

Why the chunk sizes are multiples of 16 per device: XLA's CPU backend runs elementwise
loops in vector lanes, with a scalar remainder loop whose rounding can differ in the last
ulp (seen on a batch of 8 against one of 64). With every device batch a multiple of 16
each sample takes the same vector path whatever the chunk size or the device count, so a
sample's result is the same bits in a one-device run, a two-device run and a run split
over machines. Padding rows repeat the chunk's last sample and are dropped.

The directory layout, chunk files and results are ``jaxsim._sweep_store``'s.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ._interrupts import keep_interrupts
from ._progress import Progress
from ._summary import metric_names as _metric_names
from ._sensor import SENSOR_FIELDS, Sensor
from ._sweep_spec import (Sweep, base_values, chunk_plan, make_disturbance, make_reference, row_seeds, sample_table,
                          segment_starts, sensor_active, swept_fields)
from ._sweep_store import SweepResult, finish, metadata, open_out_dir

LANES = 16
"""Per-device batches are multiples of this (see the module docstring)."""

MAX_CHUNK_PER_DEVICE = 4096
"""Samples per device in one chunk, at most: a chunk's metrics are O(samples) in memory and
its device share runs in cache-sized lane blocks, so the cap only bounds the work lost to
an interruption and the progress granularity."""

DEFAULT_MEMORY_BUDGET = 512 << 20
"""Default memory budget of one chunk's computation [bytes] (512 MiB: 160 samples of the
20 s default scenario; per-sample speed hardly depends on the chunk size above 16)."""

# --------------------------------------------------------------------------------------
# Chunk plan and memory
# --------------------------------------------------------------------------------------


def bytes_per_sample(spec: Sweep, trajectories_every: int | None = None) -> int:
    """Estimated memory one sample adds to a chunk's peak [bytes].

    The metrics are streamed (``jaxsim.evaluate``): per run the loop carries the
    closed-loop state, its RK4 stages and the metric accumulators, a few hundred words
    whatever the horizon; 512 words is the estimate, with a margin. Stored trajectories
    (``trajectories_every``) add x, u and the mode per kept step, on device and on the
    host. The process adds a fixed ~0.5 GB (Python, JAX, the compile) on top of the
    chunks.
    """
    itemsize = 8 if spec.dtype == "float64" else 4
    n_seg = len(segment_starts(spec))
    per = (512 + 16 * n_seg) * itemsize
    if trajectories_every:
        per += (spec.n_steps // trajectories_every + 1) * 11 * itemsize * 2
    return int(per)


def auto_chunk_size(spec: Sweep, memory_budget: int = DEFAULT_MEMORY_BUDGET, n_devices: int = 1,
                    trajectories_every: int | None = None) -> int:
    """Largest multiple of ``16 n_devices`` whose estimated memory fits the budget.

    Capped at one controller's block of samples (chunks never straddle two controllers),
    rounded up to the lane multiple, and at ``MAX_CHUNK_PER_DEVICE`` samples per device;
    at least one lane block per device, even if that exceeds the budget.
    """
    unit = LANES * n_devices
    per = bytes_per_sample(spec, trajectories_every)
    k = max(1, int(memory_budget // (per * unit)))
    k = min(k, max(1, math.ceil(spec.n_points * spec.n_draws / unit)), max(1, MAX_CHUNK_PER_DEVICE // LANES))
    return k * unit


# --------------------------------------------------------------------------------------
# The jitted chunk
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Static:
    """Everything that fixes the compiled chunk function (hashable)."""

    controller: str
    t_final: float
    dt: float
    method: str
    contact_law: str
    controller_period: float | None
    divergence_threshold: float
    metrics_every: int
    settling_threshold: float
    starts: tuple[float, ...]
    trajectories_every: int | None
    anti_windup: str = "clamp"
    features: tuple[bool, bool] = (True, True)  # simulate's _features: (friction, B_hat), of the whole table


# The controllers that share one compiled chunk: the drive-only PID runs inside the
# switched controller's program (simulate's _drive_only flag, a traced argument), so a
# sweep of both compiles once. Measured (AMD EPYC, 2 cores, float64, 4096 runs, 20 s): a
# compile of the metrics program costs 2.2-2.6 s, and the drive-only runs take 1.13x as
# long in the switched program (2.52 s against 2.23 s). Every sweep of either controller
# uses it, so a row's numbers do not depend on which other controllers the sweep holds.
_SHARED = ("switched", "drive_only")


def _static(spec: Sweep, controller: str, trajectories_every: int | None, table: Mapping[str, np.ndarray]) -> _Static:
    program = "switched" if controller in _SHARED else controller
    return _Static(program, float(spec.t_final), float(spec.dt), spec.method, spec.contact_law,
                   None if spec.controller_period is None else float(spec.controller_period),
                   float(spec.divergence_threshold), int(spec.metrics_every), float(spec.settling_threshold),
                   segment_starts(spec), trajectories_every, spec.anti_windup, _features(spec, table))


def _features(spec: Sweep, table: Mapping[str, np.ndarray]) -> tuple[bool, bool]:
    """(friction, B_hat): whether any row of the sweep has friction or a controller backlash
    estimate. The chunk function traces every value, so without this it would compute
    friction torques of zero and a second mode estimate in every run (the forward run
    1.3-1.6x slower; ``jaxsim._simulate.static_features``). Decided on the whole table, so
    every chunk and shard runs one program."""
    from types import SimpleNamespace

    from ._simulate import FRICTION_FIELDS, static_features
    from ._sweep_spec import base_values

    base = base_values(spec)
    columns = SimpleNamespace(**{f: np.asarray(table[f] if f in table else base[f], dtype=float)
                                 for f in (*FRICTION_FIELDS, "B_hat")})
    return static_features(columns, columns)  # the columns stand for both params and gains


def _chunk_metrics(cols, base_p, base_g, reference, disturbance, sensor, drive_only, st: _Static, devices: tuple):
    """Simulate one chunk of samples and reduce each run to its metrics (streamed).

    Args:
        cols: dict of (b,) sample values of the swept atomic fields [SI].
        base_p: ``Params`` with scalar leaves (the values of the fields not swept).
        base_g: ``Gains`` with (3,) gains and scalar N.
        reference: jaxsim reference.
        disturbance: the rows' disturbance signal (leaves batched over the rows where it
            varies per row) or None.
        sensor: the rows' ``Sensor`` ((b,) leaves) or None.
        drive_only: a boolean scalar for the switched program (True: the drive-only
            controller's runs, see ``_SHARED``), else None.
        st: static options.

    Returns:
        ``(accumulators, finalize, trajectories)``: the streamed metrics' accumulators and
        the ``Finalizer`` that turns them into the (b,) metrics (on the host, after the
        jit: the last formulas compile to one small kernel per metric), and the
        (b, T', ...) trajectories if requested (else an empty dict).
    """
    import jax.numpy as jnp

    from ._evaluate import evaluate
    from ._params import GAIN_FIELDS, PARAM_FIELDS, Gains
    from ._simulate import simulate

    b = next(iter(cols.values())).shape[0]
    params = dataclasses.replace(base_p, **{f: v for f, v in cols.items() if f in PARAM_FIELDS})
    dtype = base_p.m.dtype
    gains = Gains.from_flat({f: v for f, v in cols.items() if f in GAIN_FIELDS}, dtype, default=base_g)
    options = dict(
        t_final=st.t_final, dt=st.dt, controller=st.controller, method=st.method, contact_law=st.contact_law,
        controller_period=st.controller_period, divergence_threshold=st.divergence_threshold,
        # x0 carries the batch axis, so the runs are batched even if only gains vary.
        x0=jnp.zeros((b, 6), dtype), devices=devices, disturbance=disturbance, sensor=sensor,
        anti_windup=st.anti_windup, _drive_only=drive_only, _features=st.features,
    )
    raw, finalize = evaluate(params, gains, reference, segment_starts=st.starts,
                             settling_threshold=st.settling_threshold, save_every=st.metrics_every, _raw=True,
                             **options)
    trajectories = {}
    if st.trajectories_every:  # the only path that stores trajectories
        traj = simulate(params, gains, reference, save_every=st.trajectories_every, **options)
        trajectories = dict(traj_x=traj.x, traj_u=traj.u, traj_mode=traj.mode)
    return raw, finalize, trajectories


@functools.lru_cache(maxsize=32)
def _compiled(st: _Static, devices: tuple):
    """The jitted chunk function for these static options; ``evaluate`` shards it over ``devices``."""
    import jax

    return jax.jit(functools.partial(_chunk_metrics, st=st, devices=devices))


def _base_pytrees(spec: Sweep, dtype):
    from ._params import GAIN_FIELDS, PARAM_FIELDS, Gains, Params
    from ._sweep_spec import base_values

    base = base_values(spec)
    p = Params.from_dict({k: base[k] for k in PARAM_FIELDS}, dtype=dtype)
    g = Gains.from_flat({k: base[k] for k in GAIN_FIELDS}, dtype)
    return p, g


def _check_dtype(spec: Sweep):
    import jax
    import jax.numpy as jnp

    if spec.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError('sweep dtype "float64" needs 64-bit JAX: call jax.config.update("jax_enable_x64", True) '
                         'before creating arrays, or set dtype = "float32"')
    return jnp.float64 if spec.dtype == "float64" else jnp.float32


def compute_chunk(spec: Sweep, table: Mapping[str, np.ndarray], start: int, stop: int, *,
                  devices: Sequence | None = None, chunk_size: int | None = None,
                  trajectories_every: int | None = None) -> dict[str, np.ndarray]:
    """Run samples ``[start, stop)`` of a sweep (one controller) and return their columns.

    Args:
        spec: the sweep.
        table: its :func:`sample_table`.
        start, stop: sample range, within one controller's block.
        devices: JAX devices to shard over (default all ``jax.devices()``).
        chunk_size: the padded batch (default ``stop - start``), rounded up to a multiple
            of ``16 len(devices)``.
        trajectories_every: also return the trajectories every k steps.

    Returns:
        dict of (stop - start,) columns: the table's columns for these rows, then metrics.
    """
    import jax
    import jax.numpy as jnp

    dtype = _check_dtype(spec)
    devices = tuple(jax.devices() if devices is None else devices)
    unit = LANES * len(devices)
    n = stop - start
    padded = math.ceil(max(n, chunk_size or n) / unit) * unit
    controllers = set(table["controller"][start:stop].tolist())
    if len(controllers) != 1:
        raise ValueError(f"chunk [{start}, {stop}) spans controllers {sorted(controllers)}")
    controller = controllers.pop()
    rows = np.minimum(np.arange(start, start + padded), stop - 1)  # pad by repeating the last row
    fields = swept_fields(spec)
    cols = {f: jnp.asarray(table[f][rows], dtype) for f in fields}
    if not cols:  # nothing swept: a placeholder column gives the batch axis
        cols = {"_pad": jnp.zeros((padded,), dtype)}
    base_p, base_g = _base_pytrees(spec, dtype)
    reference = make_reference(spec.reference, dtype=dtype)
    # Per-row scenario: the disturbance signal and the sensor, seeded by grid point and
    # draw (built here, outside jit, from concrete values).
    point, draw = table["point"][rows], table["draw"][rows]
    scale = table["disturbance_scale"][rows] if "disturbance_scale" in fields else None
    disturbance = make_disturbance(spec, point, draw, scale, dtype=dtype)
    sensor = None
    if sensor_active(spec):
        base = base_values(spec)
        sensor = Sensor(**{f: jnp.asarray(table[f][rows] if f in fields else np.full(padded, base[f]), dtype)
                           for f in SENSOR_FIELDS[:-1]},
                        seed=jnp.asarray(row_seeds(spec, "sensor", point, draw)))
    fn = _compiled(_static(spec, controller, trajectories_every, table), devices)
    drive_only = jnp.asarray(controller == "drive_only") if controller in _SHARED else None
    raw, finalize, trajectories = fn(cols, base_p, base_g, reference, disturbance, sensor, drive_only)
    out = {k: np.asarray(a)[:n] for k, a in {**finalize.on_host(raw), **trajectories}.items()}
    result = {k: table[k][start:stop] for k in table}
    result.update((k, out[k]) for k in metric_names(spec) + [k for k in out if k.startswith("traj_")] if k in out)
    return result


def metric_names(spec: Sweep) -> list[str]:
    """The metric columns of a sweep, in output order (``jaxsim.METRICS``' vocabulary)."""
    return _metric_names(len(segment_starts(spec)))


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------


def _parse_shard(shard) -> tuple[int, int] | None:
    """A shard as ``(i, N)`` with ``0 <= i < N``, from ``"i/N"`` or a pair of ints; None stays None."""
    import re

    from ._sweep_spec import _is_int

    if shard is None:
        return None
    if isinstance(shard, str):
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", shard, re.ASCII)
        if m is None:
            raise ValueError(f"shard must look like I/N with integers 0 <= I < N (e.g. 0/4), got {shard!r}")
        i, n = int(m.group(1)), int(m.group(2))
    elif isinstance(shard, (tuple, list)) and len(shard) == 2 and all(_is_int(v) for v in shard):
        i, n = int(shard[0]), int(shard[1])
    else:
        raise ValueError(f"shard must be 'I/N' or a pair of integers (I, N), got {shard!r}")
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard index must satisfy 0 <= I < N, got {i}/{n}")
    return i, n


def run_sweep(
    spec: Sweep,
    out_dir: str | None = None,
    *,
    chunk_size: int | None = None,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
    devices: Sequence | None = None,
    shard: Any = None,
    max_chunks: int | None = None,
    trajectories_every: int | None = None,
    progress: bool | None = None,
    on_chunk: Callable[[int, Mapping[str, np.ndarray]], None] | None = None,
) -> SweepResult | None:
    """Run a sweep in chunks; resumable when ``out_dir`` is given.

    Everything is checked before any compute: the definition, its resolved base point and
    every sample row, the options, and the directory (see ``jaxsim._sweep_store``).

    Args:
        spec: the sweep definition.
        out_dir: directory for ``sweep.json``, ``chunks/``, ``results.npz`` and
            ``results.csv``: a new or empty one, or one jaxsim created for this same
            sweep (resumed: its verified chunks are kept). Any other non-empty
            directory, one of another sweep (the refusal says what changed) and one a
            running sweep holds are refused. It is locked for the whole run. None: run
            in memory.
        chunk_size: samples per chunk (a multiple of 16); default from ``memory_budget``.
            A resumed sweep keeps its stored chunk size.
        memory_budget: bytes one chunk may use (estimate: :func:`bytes_per_sample`), > 0.
        devices: JAX devices to shard each chunk over (default all local devices).
        shard: ``(i, N)`` or ``"i/N"``: compute only chunks ``j`` with ``j % N == i``
            (one of N machines); the merge of all N directories equals one run
            (:func:`merge_shards`).
        max_chunks: stop after computing this many chunks (an int >= 1; for tests and
            time boxing).
        trajectories_every: also keep the trajectories every k steps (a multiple of
            ``spec.metrics_every``), written to ``trajectories.npz``. Part of the
            directory's fingerprint: a resume must pass the same value.
        progress: print a progress line to stderr (default: when stderr is a terminal or
            the sweep has more than one chunk).
        on_chunk: called as ``on_chunk(j, arrays)`` after chunk ``j`` is computed (and
            written).

    Returns:
        The :class:`SweepResult` when every chunk is done, else None (an interrupted,
        time-boxed or sharded run; rerun or merge to finish).

    Raises:
        ValueError: an invalid definition or option, or a directory that is refused.
        OSError: ``out_dir`` cannot be created or written.
    """
    import contextlib

    import jax

    from ._sweep_spec import check_run_options

    table = sample_table(spec)  # validates the definition and every row: errors surface before any compute
    check_run_options(spec, chunk_size=chunk_size, trajectories_every=trajectories_every, max_chunks=max_chunks,
                      memory_budget=memory_budget, lanes=LANES)
    sh = _parse_shard(shard)
    if sh is not None and out_dir is None:
        raise ValueError("a sharded run needs out_dir (its chunks are merged later)")
    _check_dtype(spec)
    devices = tuple(jax.devices() if devices is None else devices)
    default = lambda: auto_chunk_size(spec, memory_budget, len(devices), trajectories_every)
    if out_dir is None:
        store = contextlib.nullcontext(None)
    else:
        store = open_out_dir(out_dir, spec, trajectories_every=trajectories_every, chunk_size=chunk_size,
                             default_size=default)
    # The directory stays locked until this block is left, whether by return, error or Ctrl-C.
    with store as sd:
        size = sd.chunk_size if sd is not None else (chunk_size or default())
        meta = sd.meta if sd is not None else metadata(spec, size, trajectories_every)
        plan = chunk_plan(spec, size)
        mine = [j for j in range(len(plan)) if sh is None or j % sh[1] == sh[0]]
        held: dict[int, dict[str, np.ndarray]] = {}
        todo = []
        for j in mine:
            got = sd.read(j, plan[j]) if sd is not None else None  # a chunk that does not verify: notice, recompute
            if got is None:
                todo.append(j)
            elif sh is None:
                held[j] = got
        done_rows = sum(plan[j][1] - plan[j][0] for j in mine if j not in todo)
        total_rows = sum(plan[j][1] - plan[j][0] for j in mine)
        if progress is None:
            progress = sys.stderr.isatty() or len(todo) > 1
        bar = Progress(total_rows, done_rows, label=spec.name, enabled=progress)
        computed = 0
        with keep_interrupts():  # a Ctrl-C that lands in a gc callback still stops the run
            for j in todo:
                if max_chunks is not None and computed >= max_chunks:
                    break
                start, stop = plan[j]
                arrays = compute_chunk(spec, table, start, stop, devices=devices, chunk_size=size,
                                       trajectories_every=trajectories_every)
                if sd is not None:
                    sd.write(j, arrays)
                if sh is None:
                    held[j] = arrays
                computed += 1
                bar.update(stop - start, failed=int(np.sum(arrays["failed"])))
                if on_chunk is not None:
                    on_chunk(j, arrays)
        if sh is not None or len(held) < len(plan):
            return None
        return finish(out_dir, spec, meta, [held[j] for j in range(len(plan))], trajectories_every)


# --------------------------------------------------------------------------------------
# Dask
# --------------------------------------------------------------------------------------


def _dask_task(spec_dict: dict, chunk_size: int, chunks: list[tuple[int, int, int]],
               trajectories_every: int | None) -> tuple[str, list[tuple[int, dict[str, np.ndarray]]]]:
    """Compute a list of ``(j, start, stop)`` chunks in a worker process (Dask task).

    Returns:
        ``(fingerprint, [(j, arrays), ...])``: the sweep's fingerprint as this worker
        computes it (its jaxsim and JAX versions included), so the driver can refuse
        chunks from a different installation.
    """
    import jax

    spec = Sweep.from_dict(spec_dict)
    if spec.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    table = sample_table(spec)
    fingerprint = spec.fingerprint(trajectories_every)
    return fingerprint, [(j, compute_chunk(spec, table, a, b, chunk_size=chunk_size,
                                           trajectories_every=trajectories_every)) for j, a, b in chunks]


def run_dask(spec: Sweep, out_dir: str, *, n_shards: int = 2, client: Any = None, chunk_size: int | None = None,
             memory_budget: int = DEFAULT_MEMORY_BUDGET, trajectories_every: int | None = None,
             progress: bool | None = None) -> SweepResult:
    """Run a sweep as ``n_shards`` Dask tasks (one per shard of the chunk plan).

    The driver holds ``out_dir``'s lock for the whole run and writes each shard's chunks
    into it as its task finishes, so an interrupted distributed sweep resumes like a
    local one, and the result equals a single local run. Needs ``dask.distributed`` (the
    ``distributed`` extra).

    Args:
        spec: the sweep.
        out_dir: the result directory (on the driver; workers need no shared disk), as
            :func:`run_sweep`'s.
        n_shards: number of tasks (an int >= 1); the pending chunks are dealt round-robin.
        client: a ``distributed.Client`` (e.g. of a multi-machine cluster); default a
            ``LocalCluster`` with ``n_shards`` single-threaded worker processes.
        chunk_size, memory_budget, trajectories_every, progress: as :func:`run_sweep`
            (the default chunk size assumes one device per worker).

    Returns:
        The :class:`SweepResult`.

    Raises:
        ValueError: as :func:`run_sweep`; also when a worker computes the sweep under
            another fingerprint (another jaxsim or JAX version): its chunks are not used.
    """
    from ._sweep_spec import _is_int, check_run_options
    from ._sweep_store import merge_into

    sample_table(spec)  # validates before anything starts
    check_run_options(spec, chunk_size=chunk_size, trajectories_every=trajectories_every,
                      memory_budget=memory_budget, lanes=LANES)
    if not (_is_int(n_shards) and n_shards >= 1):
        raise ValueError(f"n_shards must be an integer >= 1, got {n_shards!r}")
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as err:
        raise ImportError("run_dask needs dask.distributed: pip install 'jaxsim-backlash[distributed]'") from err
    with open_out_dir(out_dir, spec, trajectories_every=trajectories_every, chunk_size=chunk_size,
                      default_size=lambda: auto_chunk_size(spec, memory_budget, 1, trajectories_every)) as sd:
        size = sd.chunk_size
        plan = chunk_plan(spec, size)
        todo = [j for j in range(len(plan)) if sd.read(j, plan[j]) is None]
        shards = [[(j, *plan[j]) for j in todo[i::n_shards]] for i in range(n_shards)]
        shards = [s for s in shards if s]
        own = client is None and bool(shards)
        if own:
            cluster = LocalCluster(n_workers=max(1, len(shards)), threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        bar = Progress(spec.n_samples, spec.n_samples - sum(plan[j][1] - plan[j][0] for j in todo), label=spec.name,
                       enabled=sys.stderr.isatty() if progress is None else progress, min_interval=0.0)
        try:
            futures = [client.submit(_dask_task, spec.to_dict(), size, s, trajectories_every, pure=False)
                       for s in shards]
            for fut in as_completed(futures):
                fingerprint, results = fut.result()
                if fingerprint != sd.fingerprint:
                    raise ValueError("a Dask worker computes this sweep under another fingerprint (another jaxsim "
                                     "or JAX version?): its chunks are not used; install the driver's versions on "
                                     "the workers")
                for j, arrays in results:
                    sd.write(j, arrays)
                    bar.update(len(arrays["sample"]), failed=int(np.sum(arrays["failed"])))
        finally:
            if own:
                client.close()
                cluster.close()
        return merge_into(sd, spec, (), trajectories_every)
