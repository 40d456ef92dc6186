"""``jaxsim sweep CONFIG.toml --out DIR``: run a sweep definition from the command line."""

from __future__ import annotations

import argparse
import os
import sys

from ._risk import risk_summary
from ._sweep_run import DEFAULT_MEMORY_BUDGET, auto_chunk_size, run_dask, run_sweep
from ._sweep_spec import FIELDS, chunk_plan, load_toml, sample_table
from ._sweep_store import SweepResult, merge_shards, sweep_status
from ._sweep_run import bytes_per_sample


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``jaxsim sweep``."""
    parser.add_argument("config", help="sweep definition (TOML; see studies/configs/*.toml)")
    parser.add_argument("--out", required=True, help="output directory (resumed if it holds this sweep)")
    parser.add_argument("--chunk-size", type=int, default=None, help="samples per chunk (multiple of 16)")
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
                        help="also store trajectories every K steps")
    parser.add_argument("--dry-run", action="store_true", help="validate and print the plan, compute nothing")
    parser.add_argument("--no-progress", action="store_true", help="no progress line")


def _print_summary(result: SweepResult, stream=None) -> None:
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


def run(args: argparse.Namespace) -> int:
    """Entry point of ``jaxsim sweep``."""
    import jax

    if args.cpu_devices:
        # Only possible before the CPU backend starts: before reading the definition (which
        # builds the preset's arrays); jaxsim creates none at import.
        jax.config.update("jax_num_cpu_devices", int(args.cpu_devices))
    spec = load_toml(args.config)
    if spec.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    budget = int(args.memory_budget_mb * 2**20)
    n_dev = len(jax.devices())
    if args.dry_run:
        size = args.chunk_size or auto_chunk_size(spec, budget, n_dev, args.trajectories_every)
        table = sample_table(spec)
        print(f"{spec.name}: {spec.n_samples} samples ({len(spec.controllers)} controllers x {spec.n_points} "
              f"grid points x {spec.n_draws} draws), swept fields: {', '.join(k for k in FIELDS if k in table)}")
        print(f"  {spec.n_steps} steps of {spec.dt} s, metrics every {spec.metrics_every}; chunk size {size} on "
              f"{n_dev} device(s): {len(chunk_plan(spec, size))} chunks, ~{bytes_per_sample(spec) * size / 2**20:.0f} "
              "MiB per chunk")
        return 0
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
