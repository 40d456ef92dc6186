"""Using the whole machine: one JAX device per CPU core, and cache-sized lane blocks.

At ``import jaxsim`` (``configure_cpu_devices``), when nothing decided otherwise, JAX's
host platform is split into one device per physical core (``jax_num_cpu_devices``),
because XLA's CPU backend runs one computation on one core at a time far better than
on several: measured on the 2-core machine (float64, 4096 runs, 20 s), one device with
XLA's own threads ran 1.37e7 steps/s, the same process pinned to one core 2.37e7, two
devices 4.19e7. Nothing is changed when:

* the environment says so: ``JAXSIM_CPU_DEVICES=0`` (leave JAX alone) or
  ``JAXSIM_CPU_DEVICES=N`` (N devices);
* the user already chose: ``jax_num_cpu_devices`` set, ``JAX_NUM_CPU_DEVICES`` or
  ``--xla_force_host_platform_device_count`` in the environment;
* JAX's backends already started (arrays were created before jaxsim was imported):
  the device count can no longer change; jaxsim then uses the devices there are.

The batched entry points (``simulate``, ``evaluate``, and through them sweeps, tuning
losses and identification) shard the batch over all local devices of the default
backend and, on a CPU, run each device's share in blocks of ``default_lane_block``
lanes, so that the working set stays in cache as the batch grows. Each lane's
arithmetic is the same whatever the sharding and blocking: shards and blocks are whole
multiples of ``LANES`` lanes (see below), padded with copies of the last lane.
"""

from __future__ import annotations

import os
from typing import Sequence

import jax

LANES = 16
"""Shards and blocks are multiples of this many lanes. XLA's CPU backend runs elementwise
loops in SIMD lanes with a scalar remainder loop whose rounding can differ in the last
ulp; with every shard and block a multiple of 16 (8 float64 or 16 float32 per AVX-512
vector) each lane takes the same vector path, so results are bit-identical whatever
the device count and the block size."""

# Lanes per block on a CPU device, by itemsize: the 12 fused kernels of one RK4 step
# stream (8 state rows + stages) x lanes, which for 1024 float64 lanes is ~0.5 MB, the
# order of a core's L2; measured in benchmarks/bench_parallel.py.
_CPU_LANE_BLOCK = {8: 1024, 4: 2048}

_ENV = "JAXSIM_CPU_DEVICES"


def physical_cores() -> int:
    """Physical cores this process may run on (hyperthread siblings counted once)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)
    cores = set()
    for cpu in cpus:
        base = f"/sys/devices/system/cpu/cpu{cpu}/topology"
        try:
            with open(f"{base}/physical_package_id") as fh:
                package = fh.read().strip()
            with open(f"{base}/core_id") as fh:
                core = fh.read().strip()
        except OSError:
            return len(cpus)
        cores.add((package, core))
    return max(1, len(cores))


def _user_chose() -> bool:
    if jax.config.jax_num_cpu_devices != -1 or "JAX_NUM_CPU_DEVICES" in os.environ:
        return True
    return "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")


def configure_cpu_devices() -> int | None:
    """Split the host CPU into one JAX device per physical core, if nobody decided yet.

    Returns:
        The device count set, or None when nothing was changed (see the module docstring).
    """
    from jax._src import xla_bridge

    env = os.environ.get(_ENV, "").strip().lower()
    if env in ("0", "off", "no", "false") or _user_chose() or xla_bridge.backends_are_initialized():
        return None
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"{_ENV} must be 0 (leave JAX's devices alone) or a device count, got {env!r}") from None
    else:
        n = physical_cores()
    if n < 1:
        return None
    jax.config.update("jax_num_cpu_devices", n)
    return n


def local_devices(devices: Sequence | None = None) -> tuple:
    """The devices a batched call shards over: ``devices``, or all local devices of the default backend."""
    if devices is None:
        return tuple(jax.local_devices())
    devices = tuple(devices)
    if not devices:
        raise ValueError("devices must name at least one JAX device")
    return devices


def default_lane_block(devices: tuple, itemsize: int) -> int | None:
    """Lanes per block on these devices: cache-sized on a CPU, unblocked (None) elsewhere."""
    if all(d.platform == "cpu" for d in devices):
        return _CPU_LANE_BLOCK.get(itemsize, 1024)
    return None


def layout(size: int, n_devices: int, lane_block: int | None) -> tuple[int, int, int]:
    """How ``size`` lanes run: ``(shards, blocks per shard, lanes per block)``, all padded.

    One shard when the batch is too small to give every device a vector of lanes; blocks
    of at most ``lane_block`` lanes (a multiple of ``LANES``), as even as the padding
    allows.
    """
    per = -(-size // LANES)  # lane groups of 16
    shards = max(1, min(n_devices, per))
    groups = -(-per // shards)  # per shard
    if lane_block is None or lane_block <= 0:
        return shards, 1, groups * LANES
    per_block = max(1, lane_block // LANES)
    blocks = -(-groups // per_block)
    return shards, blocks, -(-groups // blocks) * LANES


__all__ = ["LANES", "physical_cores", "configure_cpu_devices", "local_devices", "default_lane_block", "layout"]
