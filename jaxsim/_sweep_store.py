"""Sweep storage: the directory layout, chunk files, metadata, locking, results and merging.

A sweep directory holds::

    sweep.json          metadata: the definition, its fingerprint and what it covers
                        (fingerprint_inputs), the chunk plan, units
    sweep.lock          the lock a running sweep holds (pid, host, start time inside)
    chunks/chunk_NNNNNN.npz   one file per chunk of samples (written atomically), with the
                        sweep's fingerprint and a SHA-256 checksum of its arrays
    results.npz, results.csv  every sample's row, once all chunks exist
    trajectories.npz    decimated trajectories, if they were asked for

Guarantees:

* A directory is jaxsim's only if it holds jaxsim's ``sweep.json`` (jaxsim created it);
  any other non-empty directory is refused untouched, so a user's files are never
  overwritten.
* One run at a time: a run holds an exclusive ``flock`` on ``sweep.lock`` from opening
  the directory to its last write (released when the run returns, raises or is
  interrupted, and by the kernel when the process dies). A second run on a held
  directory is refused at once, not queued. ``sweep.json`` is created under the lock, so
  two sweeps started together on one new directory cannot both be accepted.
* A resume needs the same :func:`~jaxsim._sweep_spec.fingerprint_inputs` (resolved
  parameters, gains, reference, options, ``trajectories_every``, jaxsim and JAX
  versions); a mismatch is refused with what changed (``base m: 0.09 -> 0.1``).
* Every file is written to a temporary name, fsynced and renamed (atomic on POSIX), so
  an interrupted sweep leaves only whole chunks. A chunk is used only if its checksum
  verifies and it carries this sweep's fingerprint and rows; one that does not is
  recomputed (or, in a merge, not merged) with a notice on stderr, never silently used
  or dropped. A rerun computes the missing chunks with the same chunk plan, which makes
  the result bit-identical to an uninterrupted run.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import socket
import sys
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ._summary import FAILURE_ERROR, METRICS, STEP_UNITS
from ._sweep_spec import FORMAT, Sweep, chunk_plan, fingerprint_inputs, sample_table, segment_starts

try:  # POSIX; elsewhere a run cannot lock its directory (said once, on stderr)
    import fcntl
except ImportError:  # pragma: no cover - not on Linux or macOS
    fcntl = None

_META = "sweep.json"
_LOCK = "sweep.lock"
_CHUNKS = "chunks"
_RESULTS_NPZ = "results.npz"
_RESULTS_CSV = "results.csv"
_TRAJ_NPZ = "trajectories.npz"
# Chunk-file entries that are not data columns.
_FP_KEY = "_fingerprint"
_SUM_KEY = "_sha256"


def _notice(message: str) -> None:
    """A line on stderr for something the run repaired on its own (it goes on)."""
    print(f"jaxsim sweep: notice: {message}", file=sys.stderr, flush=True)


def _digest(inputs: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()


def _atomic_write(path: str, write: Callable[[Any], None], mode: str = "wb") -> None:
    """Write through ``write(fileobj)`` to a temporary file, fsync, then ``os.replace``.

    An interruption (Ctrl-C included) removes the temporary file; the target is either
    the old file or the whole new one, never a part.
    """
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, mode) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:  # make the rename itself durable; not every file system lets a folder be fsynced
        fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


# --------------------------------------------------------------------------------------
# Chunk files
# --------------------------------------------------------------------------------------


def _chunk_path(out_dir: str, j: int) -> str:
    return os.path.join(out_dir, _CHUNKS, f"chunk_{j:06d}.npz")


def chunk_checksum(arrays: Mapping[str, np.ndarray], fingerprint: str) -> str:
    """SHA-256 over the fingerprint and every array's name, dtype, shape and bytes (sorted by name)."""
    h = hashlib.sha256(fingerprint.encode())
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"\0{k}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_chunk(out_dir: str, j: int, arrays: Mapping[str, np.ndarray], fingerprint: str) -> None:
    """Write chunk ``j`` atomically, with the sweep's fingerprint and the arrays' checksum."""
    os.makedirs(os.path.join(out_dir, _CHUNKS), exist_ok=True)
    data = {k: np.asarray(v) for k, v in arrays.items()}
    data[_FP_KEY] = np.asarray(fingerprint)
    data[_SUM_KEY] = np.asarray(chunk_checksum(arrays, fingerprint))
    _atomic_write(_chunk_path(out_dir, j), lambda fh: np.savez(fh, **data))


def load_chunk(out_dir: str, j: int, fingerprint: str,
               rows: tuple[int, int] | None = None) -> tuple[dict[str, np.ndarray] | None, str | None]:
    """Chunk ``j`` of ``out_dir`` if it verifies.

    Args:
        out_dir: the sweep directory.
        j: chunk index.
        fingerprint: the sweep's fingerprint the chunk must carry.
        rows: ``(start, stop)``: the sample rows the chunk must hold (its plan entry).

    Returns:
        ``(arrays, None)`` for a chunk that verifies; ``(None, None)`` when there is no
        file; ``(None, why)`` for a file that must not be used: unreadable, without a
        checksum, of another sweep, changed since written, or holding other rows.
    """
    path = _chunk_path(out_dir, j)
    if not os.path.lexists(path):
        return None, None
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as err:  # any file np.load cannot read (truncated, not a zip, ...) is damaged
        return None, f"is unreadable ({type(err).__name__}: {' '.join(str(err).split())[:80]})"
    fp, checksum = data.pop(_FP_KEY, None), data.pop(_SUM_KEY, None)
    if fp is None or checksum is None:
        return None, "carries no fingerprint or checksum (not written by this jaxsim)"
    if str(fp) != fingerprint:
        return None, f"belongs to another sweep (fingerprint {str(fp)[:12]}..., this sweep {fingerprint[:12]}...)"
    if chunk_checksum(data, str(fp)) != str(checksum):
        return None, "does not verify (SHA-256 checksum mismatch: changed or damaged since it was written)"
    if rows is not None and not ("sample" in data and np.array_equal(data["sample"], np.arange(*rows))):
        return None, f"does not hold samples [{rows[0]}, {rows[1]}) of this chunk plan"
    return data, None


def read_chunk(out_dir: str, j: int, fingerprint: str, rows: tuple[int, int] | None = None, *,
               then: str = "recomputing it") -> dict[str, np.ndarray] | None:
    """Chunk ``j`` if it verifies, else None; a file that does not verify gets a notice.

    Args:
        then: what the caller does instead, for the notice ("recomputing it").
    """
    arrays, why = load_chunk(out_dir, j, fingerprint, rows)
    if why is not None:
        _notice(f"{_chunk_path(out_dir, j)} {why}: {then}")
    return arrays


# --------------------------------------------------------------------------------------
# Metadata and the directory
# --------------------------------------------------------------------------------------


def metadata(spec: Sweep, chunk_size: int, trajectories_every: int | None = None) -> dict[str, Any]:
    """The ``sweep.json`` of a sweep: definition, fingerprint and its inputs, chunk plan, units."""
    import jax

    import jaxsim

    inputs = fingerprint_inputs(spec, trajectories_every)
    return {
        "format": FORMAT,
        "name": spec.name,
        "fingerprint": _digest(inputs),
        "fingerprint_inputs": inputs,
        "chunk_size": int(chunk_size),
        "n_samples": spec.n_samples,
        "n_chunks": len(chunk_plan(spec, chunk_size)),
        "trajectories_every": trajectories_every,
        "segment_starts": list(segment_starts(spec)),
        "package_version": str(jaxsim.__version__),
        "jax_version": jax.__version__,
        "metrics": {k: {"unit": u, "definition": d} for k, (u, d) in METRICS.items()},
        "step_metric_units": STEP_UNITS,
        "failure_error_rad": FAILURE_ERROR,
        "spec": spec.to_dict(),
    }


def _show(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, str):
        return v
    if isinstance(v, float):
        return repr(v)
    return json.dumps(v, separators=(", ", ": "))


def describe_changes(old: Mapping[str, Any], new: Mapping[str, Any], limit: int = 6) -> list[str]:
    """What differs between two :func:`fingerprint_inputs`, one item per label.

    ``"base m: 0.09 -> 0.1"``; the versions read ``"package version 0.1.0 -> 0.2.0"``.
    """
    out = []
    for k in list(old) + [k for k in new if k not in old]:
        if k in old and k in new and old[k] == new[k]:
            continue
        a = _show(old[k]) if k in old else "(not recorded)"
        b = _show(new[k]) if k in new else "(not recorded)"
        out.append(f"{k} {a} -> {b}" if k.endswith("version") else f"{k}: {a} -> {b}")
    if len(out) > limit:
        out = out[:limit] + [f"and {len(out) - limit} more"]
    return out


def _read_meta(out_dir: str) -> dict[str, Any] | None:
    """``sweep.json`` of ``out_dir`` if jaxsim wrote it; None if there is none."""
    path = os.path.join(out_dir, _META)
    if not os.path.lexists(path):
        return None
    try:
        with open(path) as fh:
            meta = json.load(fh)
    except ValueError as err:
        raise ValueError(f"{out_dir}: {_META} is not a readable jaxsim sweep file ({err}): refusing to use "
                         "this directory; use another one") from None
    if not (isinstance(meta, dict) and str(meta.get("format", "")).startswith("jaxsim-sweep/")):
        raise ValueError(f"{out_dir} holds a {_META} that jaxsim did not write: refusing to write into it; "
                         "use a new or empty directory")
    return meta


def _check_meta(out_dir: str, meta: Mapping[str, Any], inputs: Mapping[str, Any], chunk_size: int | None) -> None:
    """Refuse a directory of another sweep (saying what changed) or of another chunk plan."""
    if meta.get("format") != FORMAT:
        raise ValueError(f"{out_dir} holds a sweep written by an older jaxsim (format {meta.get('format')!r}, "
                         f"this one reads {FORMAT!r}: its chunks carry no checksum): use another directory, "
                         "or delete this one to start over")
    if meta.get("fingerprint") != _digest(inputs):
        changes = describe_changes(meta.get("fingerprint_inputs", {}), inputs)
        raise ValueError(f"{out_dir} holds a different sweep ({meta.get('name')!r}); what changed: "
                         f"{'; '.join(changes) or 'the fingerprint'}. Refusing to mix two sweeps in one result: "
                         "use another directory, or delete this one to start over")
    if chunk_size is not None and chunk_size != meta["chunk_size"]:
        raise ValueError(f"{out_dir} was started with chunk_size {meta['chunk_size']}, got {chunk_size}: "
                         "a resumed sweep must keep its chunk plan")


def _own_entry(name: str) -> bool:
    """Files jaxsim itself may leave in a directory before its sweep.json exists."""
    return name == _LOCK or name.startswith(f"{_META}.tmp-")


def _refuse_foreign(out_dir: str) -> None:
    """A non-empty directory without jaxsim's sweep.json is the user's: never write into it."""
    others = sorted(n for n in os.listdir(out_dir) if not _own_entry(n))
    if others:
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        raise ValueError(f"{out_dir} is not empty ({shown}) and is not a jaxsim sweep directory (it has no "
                         f"{_META}): refusing to write into it; use a new or empty directory")


def _os_error(out_dir: str, err: OSError) -> OSError:
    reason = err.strerror or str(err)
    return OSError(err.errno, f"cannot write to the sweep directory {out_dir!r}: {reason}")


def check_out_dir(out_dir: str, spec: Sweep, trajectories_every: int | None = None,
                  chunk_size: int | None = None) -> dict[str, Any] | None:
    """What ``out_dir`` holds for this sweep, touching nothing (a dry run; the checks before locking).

    Returns:
        The stored metadata of this sweep, or None for a new or empty directory.

    Raises:
        OSError: ``out_dir`` is a file.
        ValueError: a foreign directory, another sweep (with what changed), or another
            chunk size.
    """
    if not os.path.exists(out_dir):
        return None
    if not os.path.isdir(out_dir):
        raise OSError(errno.ENOTDIR, f"cannot use {out_dir!r} as the sweep directory: it is a file, not a folder")
    meta = _read_meta(out_dir)
    if meta is None:
        _refuse_foreign(out_dir)
        return None
    _check_meta(out_dir, meta, fingerprint_inputs(spec, trajectories_every), chunk_size)
    return meta


def _holder(out_dir: str) -> str:
    try:
        with open(os.path.join(out_dir, _LOCK)) as fh:
            text = " ".join(fh.read().split())
    except OSError:
        text = ""
    return text or "holder unknown"


def _lock(out_dir: str) -> int | None:
    """Take the exclusive lock of ``out_dir`` at once, or refuse; returns its descriptor."""
    if fcntl is None:  # pragma: no cover
        _notice(f"this platform has no fcntl: {out_dir} is not locked against a second run")
        return None
    path = os.path.join(out_dir, _LOCK)
    for _ in range(5):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise _os_error(out_dir, err) from None
        try:
            # Non-blocking: a second run is told at once, it does not wait behind the first.
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise ValueError(f"{out_dir} is in use by another jaxsim sweep ({_holder(out_dir)}): refused "
                                 "rather than waited for; let that run finish, or use another directory") from None
            raise OSError(err.errno, f"cannot lock the sweep directory {out_dir!r}: {err.strerror}") from None
        # The lock file is never removed by jaxsim; should someone replace it between our
        # open and flock, our lock would guard a file nobody else opens: take the new one.
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since "
                         f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode())
            return fd
        os.close(fd)
    raise OSError(errno.EAGAIN, f"cannot lock the sweep directory {out_dir!r}: its lock file keeps changing")


def _in_use(out_dir: str) -> str | None:
    """Who holds ``out_dir``'s lock now (a running sweep), or None."""
    if fcntl is None:  # pragma: no cover
        return None
    try:
        fd = os.open(os.path.join(out_dir, _LOCK), os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return None
    except OSError:
        return _holder(out_dir)
    finally:
        os.close(fd)  # also drops the shared lock


class SweepDir:
    """A sweep directory held by one run: locked, checked, with this sweep's metadata.

    Use as a context manager; the lock is released on leaving it (return, error or
    Ctrl-C) or by :meth:`close`.

    Attributes:
        path: the directory.
        meta: its ``sweep.json`` contents.
    """

    def __init__(self, path: str, fd: int | None, meta: dict[str, Any]):
        self.path = path
        self.meta = meta
        self._fd = fd

    @property
    def chunk_size(self) -> int:
        return int(self.meta["chunk_size"])

    @property
    def fingerprint(self) -> str:
        return str(self.meta["fingerprint"])

    def read(self, j: int, rows: tuple[int, int], then: str = "recomputing it") -> dict[str, np.ndarray] | None:
        """Chunk ``j`` if it verifies (with a notice, then None, if it does not)."""
        return read_chunk(self.path, j, self.fingerprint, rows, then=then)

    def write(self, j: int, arrays: Mapping[str, np.ndarray]) -> None:
        write_chunk(self.path, j, arrays, self.fingerprint)

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                os.ftruncate(fd, 0)  # no stale holder text for the next run's messages
            except OSError:
                pass
            os.close(fd)  # releases the flock

    def __enter__(self) -> "SweepDir":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_out_dir(out_dir: str, spec: Sweep, *, trajectories_every: int | None = None, chunk_size: int | None = None,
                 default_size: Callable[[], int] | None = None) -> SweepDir:
    """Create or resume ``out_dir`` for ``spec``, locked for this run.

    Args:
        out_dir: the directory: new, empty, or one jaxsim created for this sweep.
        spec: the sweep.
        trajectories_every: part of the fingerprint (the stored arrays' shapes).
        chunk_size: samples per chunk; None keeps the stored one (or ``default_size()``
            for a new directory).
        default_size: the chunk size of a new directory when ``chunk_size`` is None.

    Returns:
        The locked :class:`SweepDir` (use it as a context manager).

    Raises:
        ValueError: a foreign directory, one in use by another run, another sweep, or
            another chunk size.
        OSError: the directory cannot be created or written.
    """
    inputs = fingerprint_inputs(spec, trajectories_every)
    check_out_dir(out_dir, spec, trajectories_every, chunk_size)  # refuse a foreign folder before touching it
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as err:
        raise _os_error(out_dir, err) from None
    fd = _lock(out_dir)
    try:
        # Everything below runs under the lock: what the check above saw may have changed.
        meta = _read_meta(out_dir)
        if meta is None:
            _refuse_foreign(out_dir)
            if chunk_size is None and default_size is None:
                raise ValueError(f"{out_dir}: a new sweep directory needs a chunk size")
            size = int(default_size() if chunk_size is None else chunk_size)
            meta = metadata(spec, size, trajectories_every)
            try:
                _atomic_write(os.path.join(out_dir, _META), lambda fh: json.dump(meta, fh, indent=1), mode="w")
            except OSError as err:
                raise _os_error(out_dir, err) from None
        else:
            _check_meta(out_dir, meta, inputs, chunk_size)
        return SweepDir(out_dir, fd, meta)
    except BaseException:
        SweepDir(out_dir, fd, {}).close()
        raise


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
        """Boolean row mask where every given column equals the given value.

        Raises:
            KeyError: for a column the result does not have.
            ValueError: for a text value (a controller's name, say) that no row holds: a
                misspelt name would otherwise select nothing, silently.
        """
        mask = np.ones(len(self), bool)
        for k, v in equals.items():
            if k not in self.columns:
                raise KeyError(f"no column {k!r}; columns: {', '.join(self.columns)}")
            col = self.columns[k]
            if isinstance(v, str) and col.dtype.kind in "US" and not np.any(col == v):
                raise ValueError(f"no row has {k} = {v!r}; its values: {', '.join(map(repr, np.unique(col).tolist()))}")
            mask &= col == v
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
            return list(map(repr, a.tolist()))  # Python floats: the shortest repr that round-trips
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
    if trajectories_every:
        if not all("traj_x" in c for c in chunks):
            raise RuntimeError("internal error: a chunk of a sweep with trajectories has none")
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
    """``{"n_chunks", "done", "missing": [chunk indices], "complete", "fingerprint"}`` of a sweep directory.

    Counts the chunk files present (not verified: a rerun verifies them).
    """
    meta = _read_meta(out_dir)
    if meta is None:
        raise ValueError(f"{out_dir} is not a sweep directory (no {_META})")
    missing = [j for j in range(meta["n_chunks"]) if not os.path.exists(_chunk_path(out_dir, j))]
    return {"n_chunks": meta["n_chunks"], "done": meta["n_chunks"] - len(missing), "missing": missing,
            "complete": not missing, "fingerprint": meta.get("fingerprint")}


def merge_into(sd: SweepDir, spec: Sweep, shard_dirs: Sequence[str] = (),
               trajectories_every: int | None = None) -> SweepResult:
    """Fill the locked ``sd`` with the shards' verified chunks and write the results.

    A chunk of ``sd`` that does not verify is replaced from a shard; a shard's chunk that
    does not verify is not merged (notice on stderr). Then every chunk must be there.
    """
    plan = chunk_plan(spec, sd.chunk_size)
    chunks = []
    for j, rows in enumerate(plan):
        got = sd.read(j, rows, then="taking it from the shards" if shard_dirs else "it counts as missing")
        for d in shard_dirs:
            if got is not None:
                break
            got = read_chunk(d, j, sd.fingerprint, rows, then="not merged")
            if got is not None:
                sd.write(j, got)
        chunks.append(got)
    missing = [j for j, c in enumerate(chunks) if c is None]
    if missing:
        raise ValueError(f"cannot merge: {len(missing)} of {len(plan)} chunks missing (first: {missing[:5]}); "
                         "run the shards that hold them (the same command resumes a shard)")
    return finish(sd.path, spec, sd.meta, chunks, trajectories_every)


def merge_shards(spec: Sweep, out_dir: str, shard_dirs: Iterable[str] = (),
                 trajectories_every: int | None = None) -> SweepResult:
    """Merge the chunks of shard directories into ``out_dir`` and write the final results.

    Every shard directory must hold the same sweep (fingerprint, ``trajectories_every``
    included) and chunk size, and no shard may still be running. Verified chunks are
    copied (atomically) into ``out_dir/chunks`` under ``out_dir``'s lock; then all chunks
    must be present.

    Returns:
        The :class:`SweepResult`, identical to a single uninterrupted run.
    """
    sample_table(spec)
    inputs = fingerprint_inputs(spec, trajectories_every)
    here = os.path.abspath(out_dir)
    shard_dirs = [d for d in shard_dirs if os.path.abspath(d) != here]
    sizes = set()
    for d in shard_dirs:
        if not os.path.isdir(d):
            raise OSError(errno.ENOENT, f"shard directory {d!r}: No such directory")
        meta = _read_meta(d)
        if meta is None:
            raise ValueError(f"{d} is not a sweep directory (no {_META}): nothing to merge from it")
        _check_meta(d, meta, inputs, None)
        holder = _in_use(d)
        if holder is not None:
            raise ValueError(f"{d} is still being written by a running sweep ({holder}): merge once every shard "
                             "has finished")
        sizes.add(meta["chunk_size"])
    if len(sizes) > 1:
        raise ValueError(f"shard directories disagree on chunk_size: {sorted(sizes)}")
    if not sizes and check_out_dir(out_dir, spec, trajectories_every) is None:
        raise ValueError(f"{out_dir}: no sweep.json and no shard directories to merge")
    with open_out_dir(out_dir, spec, trajectories_every=trajectories_every,
                      chunk_size=sizes.pop() if sizes else None) as sd:
        return merge_into(sd, spec, shard_dirs, trajectories_every)
