"""Sweep storage: the directory layout, chunk files, metadata, results and merging.

A sweep directory holds::

    sweep.json          metadata: the definition, its fingerprint, the chunk plan, units
    chunks/chunk_NNNNNN.npz   one file per chunk of samples (written atomically)
    results.npz, results.csv  every sample's row, once all chunks exist
    trajectories.npz    decimated trajectories, if they were asked for

Every file is written to a temporary name, fsynced and renamed (atomic on POSIX), so an
interrupted sweep leaves only whole chunks; a rerun skips them and computes the rest
with the same chunk plan, which makes the result bit-identical to an uninterrupted run.
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ._summary import FAILURE_ERROR, METRICS, STEP_UNITS
from ._sweep_spec import Sweep, chunk_plan, sample_table, segment_starts

_META = "sweep.json"
_CHUNKS = "chunks"
_RESULTS_NPZ = "results.npz"
_RESULTS_CSV = "results.csv"
_TRAJ_NPZ = "trajectories.npz"



def _atomic_write(path: str, write: Callable[[Any], None], mode: str = "wb") -> None:
    """Write through ``write(fileobj)`` to a temporary file, fsync, then ``os.replace``."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, mode) as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _chunk_path(out_dir: str, j: int) -> str:
    return os.path.join(out_dir, _CHUNKS, f"chunk_{j:06d}.npz")


def write_chunk(out_dir: str, j: int, arrays: Mapping[str, np.ndarray]) -> None:
    os.makedirs(os.path.join(out_dir, _CHUNKS), exist_ok=True)
    _atomic_write(_chunk_path(out_dir, j), lambda fh: np.savez(fh, **arrays))


def read_chunk(out_dir: str, j: int) -> dict[str, np.ndarray] | None:
    """A chunk's arrays, or None if missing or unreadable (then it is recomputed)."""
    path = _chunk_path(out_dir, j)
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except Exception:  # a damaged file (written outside the atomic path): recompute
        return None


def metadata(spec: Sweep, chunk_size: int) -> dict[str, Any]:
    import jax

    return {
        "format": "jaxsim-sweep/1",
        "name": spec.name,
        "fingerprint": spec.fingerprint(),
        "chunk_size": int(chunk_size),
        "n_samples": spec.n_samples,
        "n_chunks": len(chunk_plan(spec, chunk_size)),
        "segment_starts": list(segment_starts(spec)),
        "jax_version": jax.__version__,
        "metrics": {k: {"unit": u, "definition": d} for k, (u, d) in METRICS.items()},
        "step_metric_units": STEP_UNITS,
        "failure_error_rad": FAILURE_ERROR,
        "spec": spec.to_dict(),
    }


def open_out_dir(out_dir: str, spec: Sweep, chunk_size: int | None, default_size: Callable[[], int]) -> int:
    """Create or check ``out_dir``; return the chunk size to use."""
    meta_path = os.path.join(out_dir, _META)
    if os.path.exists(meta_path):
        with open(meta_path) as fh:
            meta = json.load(fh)
        if meta.get("fingerprint") != spec.fingerprint():
            raise ValueError(f"{out_dir} holds a different sweep ({meta.get('name')!r}); "
                             "use another --out directory or delete it")
        if chunk_size is not None and chunk_size != meta["chunk_size"]:
            raise ValueError(f"{out_dir} was started with chunk_size {meta['chunk_size']}, got {chunk_size}: "
                             "a resumed sweep must keep its chunk plan")
        return int(meta["chunk_size"])
    size = default_size() if chunk_size is None else int(chunk_size)
    os.makedirs(out_dir, exist_ok=True)
    meta = metadata(spec, size)
    _atomic_write(meta_path, lambda fh: json.dump(meta, fh, indent=1), mode="w")
    return size




class SweepResult:
    """All samples of a finished sweep: one row per sample, in sample order.

    Attributes:
        columns: dict of (n_samples,) numpy columns: ``sample``, ``controller``,
            ``point``, ``draw``, the swept fields [SI], then the metrics (see
            ``METRIC_UNITS`` and ``seg{k}_{stepinfo field}``).
        meta: the sweep's metadata (definition, chunk size, metric units, ...).
        trajectories: dict ``t`` (T',), ``x`` (n, T', 6), ``u`` (n, T', 2), ``mode``
            (n, T') if requested, else None.
    """

    def __init__(self, columns: dict[str, np.ndarray], meta: dict[str, Any],
                 trajectories: dict[str, np.ndarray] | None = None):
        self.columns = columns
        self.meta = meta
        self.trajectories = trajectories

    def __len__(self) -> int:
        return len(self.columns["sample"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    @property
    def names(self) -> list[str]:
        return list(self.columns)

    @property
    def spec(self) -> Sweep:
        return Sweep.from_dict(self.meta["spec"])

    def where(self, **equals: Any) -> np.ndarray:
        """Boolean row mask where every given column equals the given value."""
        mask = np.ones(len(self), bool)
        for k, v in equals.items():
            mask &= self.columns[k] == v
        return mask

    def n_diverged(self) -> int:
        return int(np.sum(self.columns["diverged"]))

    def n_failed(self) -> int:
        return int(np.sum(self.columns["failed"]))

    def to_pandas(self):
        """A ``pandas.DataFrame`` of the columns (pandas is optional)."""
        import pandas as pd

        return pd.DataFrame(self.columns)

    def to_csv(self, path: str) -> None:
        """Write the columns as CSV (floats round-trip exactly: 17 significant digits)."""
        _atomic_write(path, lambda fh: fh.write(_csv_text(self.columns)), mode="w")


def _csv_text(columns: Mapping[str, np.ndarray]) -> str:
    def fmt(a: np.ndarray) -> list[str]:
        if a.dtype.kind == "f":
            return [repr(float(v)) for v in a]
        if a.dtype.kind == "b":
            return ["True" if v else "False" for v in a]
        return [str(v) for v in a.tolist()]

    names = list(columns)
    cols = [fmt(np.asarray(columns[k])) for k in names]
    lines = [",".join(names)] + [",".join(row) for row in zip(*cols)]
    return "\n".join(lines) + "\n"


def load_results(out_dir: str) -> SweepResult:
    """Load a finished sweep written by :func:`run_sweep` (``results.npz`` + ``sweep.json``)."""
    with open(os.path.join(out_dir, _META)) as fh:
        meta = json.load(fh)
    with np.load(os.path.join(out_dir, _RESULTS_NPZ)) as z:
        columns = {k: z[k] for k in z.files}
    traj = None
    tpath = os.path.join(out_dir, _TRAJ_NPZ)
    if os.path.exists(tpath):
        with np.load(tpath) as z:
            traj = {k: z[k] for k in z.files}
    return SweepResult(columns, meta, traj)


def _assemble(chunks: Sequence[Mapping[str, np.ndarray]], meta: dict[str, Any], spec: Sweep,
              trajectories_every: int | None):
    keys = [k for k in chunks[0] if not k.startswith("traj_")]
    columns = {k: np.concatenate([c[k] for c in chunks]) for k in keys}
    if len(columns["sample"]) != spec.n_samples or not np.array_equal(columns["sample"], np.arange(spec.n_samples)):
        raise RuntimeError("internal error: assembled rows do not match the samples one to one")
    traj = None
    if trajectories_every and "traj_x" in chunks[0]:
        traj = {"t": np.arange(spec.n_steps // trajectories_every + 1) * (trajectories_every * spec.dt)}
        for k in ("x", "u", "mode"):
            traj[k] = np.concatenate([c[f"traj_{k}"] for c in chunks])
    return SweepResult(columns, meta, traj)



def finish(out_dir, spec, meta, chunks, trajectories_every) -> SweepResult:
    """Assemble the chunks into the result and write results.npz / .csv (and trajectories)."""
    result = _assemble(chunks, meta, spec, trajectories_every)
    if out_dir:
        _atomic_write(os.path.join(out_dir, _RESULTS_NPZ), lambda fh: np.savez(fh, **result.columns))
        result.to_csv(os.path.join(out_dir, _RESULTS_CSV))
        if result.trajectories is not None:
            _atomic_write(os.path.join(out_dir, _TRAJ_NPZ), lambda fh: np.savez(fh, **result.trajectories))
    return result


def sweep_status(out_dir: str) -> dict[str, Any]:
    """``{"n_chunks", "done", "missing": [chunk indices], "complete"}`` of a sweep directory."""
    with open(os.path.join(out_dir, _META)) as fh:
        meta = json.load(fh)
    missing = [j for j in range(meta["n_chunks"]) if not os.path.exists(_chunk_path(out_dir, j))]
    return {"n_chunks": meta["n_chunks"], "done": meta["n_chunks"] - len(missing), "missing": missing,
            "complete": not missing}


def merge_shards(spec: Sweep, out_dir: str, shard_dirs: Iterable[str] = (),
                 trajectories_every: int | None = None) -> SweepResult:
    """Merge the chunks of shard directories into ``out_dir`` and write the final results.

    Every shard directory must hold the same sweep (fingerprint) and chunk size. Chunks
    are copied (atomically) into ``out_dir/chunks``; then all chunks must be present.

    Returns:
        The :class:`SweepResult`, identical to a single uninterrupted run.
    """
    sample_table(spec)
    shard_dirs = list(shard_dirs)
    sizes = set()
    for d in shard_dirs:
        with open(os.path.join(d, _META)) as fh:
            m = json.load(fh)
        if m["fingerprint"] != spec.fingerprint():
            raise ValueError(f"{d} holds a different sweep ({m.get('name')!r})")
        sizes.add(m["chunk_size"])
    if len(sizes) > 1:
        raise ValueError(f"shard directories disagree on chunk_size: {sorted(sizes)}")
    if not sizes and not os.path.exists(os.path.join(out_dir, _META)):
        raise ValueError(f"{out_dir}: no sweep.json and no shard directories to merge")
    size = open_out_dir(out_dir, spec, sizes.pop() if sizes else None, lambda: 0)
    plan = chunk_plan(spec, size)
    for d in shard_dirs:
        if os.path.abspath(d) == os.path.abspath(out_dir):
            continue
        for j in range(len(plan)):
            if not os.path.exists(_chunk_path(out_dir, j)):
                got = read_chunk(d, j)
                if got is not None:
                    write_chunk(out_dir, j, got)
    chunks = [read_chunk(out_dir, j) for j in range(len(plan))]
    missing = [j for j, c in enumerate(chunks) if c is None]
    if missing:
        raise ValueError(f"cannot merge: {len(missing)} of {len(plan)} chunks missing (first: {missing[:5]})")
    return finish(out_dir, spec, metadata(spec, size), chunks, trajectories_every)


