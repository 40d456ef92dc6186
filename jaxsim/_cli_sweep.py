"""``jaxsim sweep CONFIG.toml --out DIR``: run a sweep definition from the command line.

Follows ``jaxsim.cli``'s conventions: every option value is checked before any compute
(a bad one is a ``UsageError``, exit 2), a bad definition or a refused directory is a
``ValueError`` and an unreadable or unwritable file an ``OSError`` (exit 1, one line),
and Ctrl-C says what was kept (``interrupt_message``, exit 130) while the directory's
lock is released on the way out.
"""

from __future__ import annotations

import argparse
import os
import sys

from ._sweep_run import DEFAULT_MEMORY_BUDGET, LANES, _parse_shard
from .cli import UsageError, check_int, check_number


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``jaxsim sweep``."""
    parser.add_argument("config", help="sweep definition (TOML; see studies/configs/*.toml)")
    parser.add_argument("--out", required=True,
                        help="output directory: new, empty, or one jaxsim created for this sweep (resumed)")
    parser.add_argument("--chunk-size", type=int, default=None, help="samples per chunk (a positive multiple of 16)")
    parser.add_argument("--memory-budget-mb", type=float, default=DEFAULT_MEMORY_BUDGET / 2**20,
                        help="memory budget of one chunk [MiB] (default %(default).0f)")
    parser.add_argument("--cpu-devices", type=int, default=None,
                        help="split the host CPU into this many JAX devices (chunks shard over them)")
    parser.add_argument("--shard", default=None, metavar="I/N", help="compute only shard I of N (0-based)")
    parser.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                        help="merge the chunks of these shard directories into --out and finish")
    parser.add_argument("--dask", type=int, default=None, metavar="N",
                        help="run as N Dask tasks on a local cluster (or --scheduler)")
    parser.add_argument("--scheduler", default=None, help="address of a running Dask scheduler")
    parser.add_argument("--max-chunks", type=int, default=None, help="stop after this many chunks (resume later)")
    parser.add_argument("--trajectories-every", type=int, default=None, metavar="K",
                        help="also store trajectories every K steps (part of the sweep: a resume needs the same K)")
    parser.add_argument("--dry-run", action="store_true", help="validate and print the plan, compute nothing")
    parser.add_argument("--no-progress", action="store_true", help="no progress line")


def _check_options(args: argparse.Namespace) -> None:
    """Option values and combinations that need no definition (before JAX starts)."""
    if not args.out:
        raise UsageError("--out must name a folder")
    if args.chunk_size is not None and not (args.chunk_size >= LANES and args.chunk_size % LANES == 0):
        raise UsageError(f"--chunk-size must be a positive multiple of {LANES}, got {args.chunk_size}")
    check_number("--memory-budget-mb", args.memory_budget_mb, "MiB", positive=True)
    for option, value in (("--max-chunks", args.max_chunks), ("--cpu-devices", args.cpu_devices),
                          ("--dask", args.dask), ("--trajectories-every", args.trajectories_every)):
        if value is not None:
            check_int(option, value, 1)
    if args.shard is not None:
        try:
            _parse_shard(args.shard)
        except ValueError as err:
            raise UsageError(f"--shard: {err}") from None
    # Options a mode would ignore are refused: ignoring one silently is how a run does
    # less than it was asked to.
    dask = args.dask is not None or args.scheduler is not None
    modes = {"--merge": args.merge is not None, "--dask/--scheduler": dask, "--shard": args.shard is not None}
    chosen = [k for k, v in modes.items() if v]
    if len(chosen) > 1:
        raise UsageError(f"{' and '.join(chosen)} cannot be combined")
    if args.max_chunks is not None and (args.merge is not None or dask):
        raise UsageError(f"--max-chunks applies to a local run, not to {chosen[0]}")
    if args.merge is not None and args.chunk_size is not None:
        raise UsageError("--merge keeps the shards' chunk size: drop --chunk-size")
    if dask and args.cpu_devices is not None:
        raise UsageError("--cpu-devices applies to a local run: Dask workers use their own devices")


def _check_for_sweep(args: argparse.Namespace, spec) -> None:
    """Option values that depend on the definition."""
    k = args.trajectories_every
    if k is not None and (k % spec.metrics_every or spec.n_steps % k):
        raise UsageError(f"--trajectories-every must be a multiple of metrics_every ({spec.metrics_every}) "
                         f"dividing the {spec.n_steps} steps, got {k}")


def _print_summary(result, stream=None) -> None:
    from ._risk import risk_summary

    stream = sys.stdout if stream is None else stream
    stream.write(f"{len(result)} samples, {result.n_failed()} failed, {result.n_diverged()} diverged\n")
    for c in dict.fromkeys(result["controller"].tolist()):
        s = risk_summary(result, "rmse", result.where(controller=c))
        line = (f"  {c:>10}: n={s['n']}  P(failed)={s['p_failed']:.4f} [{s['p_failed_lo']:.4f}, "
                f"{s['p_failed_hi']:.4f}]")
        if "mean" in s:
            line += (f"  RMSE mean={s['mean']:.6f} median={s['median']:.6f} p95={s['p95']:.6f} "
                     f"CVaR95={s['cvar']:.6f} rad")
        stream.write(line + "\n")


def _dry_run(args, spec, budget: int, n_dev: int) -> int:
    from ._sweep_run import auto_chunk_size, bytes_per_sample
    from ._sweep_spec import FIELDS, chunk_plan, sample_table
    from ._sweep_store import check_out_dir

    # The directory is checked as the run would (foreign, another sweep, chunk size), untouched.
    meta = check_out_dir(args.out, spec, args.trajectories_every, args.chunk_size)
    size = meta["chunk_size"] if meta else (
        args.chunk_size or auto_chunk_size(spec, budget, n_dev, args.trajectories_every))
    table = sample_table(spec)
    print(f"{spec.name}: {spec.n_samples} samples ({len(spec.controllers)} controllers x {spec.n_points} "
          f"grid points x {spec.n_draws} draws), swept fields: {', '.join(k for k in FIELDS if k in table)}")
    print(f"  {spec.n_steps} steps of {spec.dt} s, metrics every {spec.metrics_every}; chunk size {size} on "
          f"{n_dev} device(s): {len(chunk_plan(spec, size))} chunks, ~{bytes_per_sample(spec) * size / 2**20:.0f} "
          "MiB per chunk")
    if meta:
        from ._sweep_store import sweep_status

        st = sweep_status(args.out)
        print(f"  {args.out}: resumes this sweep ({st['done']}/{st['n_chunks']} chunks done)")
    else:
        print(f"  {args.out}: a new sweep directory")
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry point of ``jaxsim sweep``."""
    _check_options(args)
    import jax

    if args.cpu_devices:
        # Only possible before the CPU backend starts: before reading the definition (which
        # builds the preset's arrays); jaxsim creates none at import.
        jax.config.update("jax_num_cpu_devices", int(args.cpu_devices))
    from ._sweep_run import run_dask, run_sweep
    from ._sweep_spec import load_toml
    from ._sweep_store import merge_shards, sweep_status

    spec = load_toml(args.config)
    _check_for_sweep(args, spec)
    if spec.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    budget = max(1, int(args.memory_budget_mb * 2**20))
    n_dev = len(jax.devices())
    if args.dry_run:
        return _dry_run(args, spec, budget, n_dev)
    progress = False if args.no_progress else None
    if args.merge:
        result = merge_shards(spec, args.out, args.merge, trajectories_every=args.trajectories_every)
    elif args.dask or args.scheduler:
        client = None
        if args.scheduler:
            from distributed import Client

            client = Client(args.scheduler)
        result = run_dask(spec, args.out, n_shards=args.dask or len(client.ncores()), client=client,
                          chunk_size=args.chunk_size, memory_budget=budget,
                          trajectories_every=args.trajectories_every, progress=progress)
    else:
        result = run_sweep(spec, args.out, chunk_size=args.chunk_size, memory_budget=budget, shard=args.shard,
                           max_chunks=args.max_chunks, trajectories_every=args.trajectories_every,
                           progress=progress)
    if result is None:
        st = sweep_status(args.out)
        print(f"{spec.name}: {st['done']}/{st['n_chunks']} chunks in {args.out}"
              + (" (this shard is done; merge the shards with --merge)" if args.shard else
                 " (run the same command again to resume)"))
        return 0
    print(f"{spec.name}: results in {os.path.join(args.out, 'results.csv')} and results.npz "
          f"(computed on {n_dev} device(s))")
    _print_summary(result)
    return 0


def interrupt_message(args: argparse.Namespace) -> str | None:
    """After Ctrl-C: ``"N/M chunks kept; rerun the same command to resume"`` (``jaxsim.cli``'s hook).

    Read from the directory the run left (its chunks are whole: atomic writes), and only
    if that directory holds this sweep; for a shard, N and M count the shard's chunks.
    """
    from ._sweep_spec import load_toml
    from ._sweep_store import sweep_status

    st = sweep_status(args.out)
    if st["fingerprint"] != load_toml(args.config).fingerprint(args.trajectories_every):
        return None  # interrupted before this run reached its directory: nothing of ours is there
    mine = list(range(st["n_chunks"]))
    if args.shard is not None:
        i, n = _parse_shard(args.shard)
        mine = [j for j in mine if j % n == i]
    missing = set(st["missing"])
    kept = sum(1 for j in mine if j not in missing)
    return f"{kept}/{len(mine)} chunks kept; rerun the same command to resume"

