"""Shared pieces of the benchmarks: machine description, timing, the default scenario, output.

Every benchmark script imports this module first (the package must be installed:
``pip install -e ".[bench]"``). It turns on float64 in JAX (float32 runs pass float32
leaves explicitly) and provides:

* ``machine_info()``: CPU model, cores, SIMD flags, clock, memory, library versions,
  the load average, the environment variables that change the numbers;
* ``peak_flops(dtype)``: the machine's floating-point peak, cores x SIMD lanes x FMA
  units x 2 x clock, with every factor spelled out;
* ``time_call(fn, repeats)``: wall time of a call that returns JAX arrays, blocking on
  the result, minimum (and median) over repeats after one warm-up;
* ``lower_and_compile(fn, *args)``, ``compile_and_time(fn, *args)``: lowering, compile
  (and run) time of a jitted function, measured separately through JAX's ahead-of-time API;
* ``time_interleaved(calls, rounds)``: ``time_call`` for several calls whose ratios are
  quoted, timed in alternation (round after round), so a slow spell of the shared machine
  lands on all of them rather than on one;
* ``default_scenario(batch, dtype)``: the benchmarks' workload (see its docstring);
* ``write_results(name, payload, out_dir)``: JSON (everything) + Markdown (tables).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, Sequence

ROOT = Path(__file__).resolve().parents[1]

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxsim import Gains, Params  # noqa: E402

RESULTS_DIR = ROOT / "benchmarks" / "results"
T_FINAL = 20.0  # s, the default scenario's horizon (paper reference: reversal at 10 s)
DT = 1e-3  # s, the simulator's default step
SAVE_EVERY = 10  # the benchmarks keep the state every 10 ms (enough for RMSE / stepinfo)
DTYPES = {"float32": jnp.float32, "float64": jnp.float64}


# --------------------------------------------------------------------------------------
# Machine
# --------------------------------------------------------------------------------------


def _cpuinfo() -> dict[str, str]:
    info: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if ":" in line:
                    k, v = line.split(":", 1)
                    info.setdefault(k.strip(), v.strip())
    except OSError:
        pass
    return info


def _meminfo_gib() -> float | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        return None
    return None


def _version(module: str) -> str | None:
    try:
        mod = __import__(module)
    except Exception:  # noqa: BLE001 - an optional dependency may be absent
        return None
    return getattr(mod, "__version__", "?")


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _core_changes() -> list[str]:
    """Files of jaxsim/ that differ from the commit (the numbers then belong to the working tree)."""
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--", "jaxsim"], cwd=ROOT, capture_output=True,
                             text=True, timeout=5)
        return [line[3:] for line in out.stdout.splitlines() if line.strip()]
    except (OSError, subprocess.SubprocessError):
        return []


def cpu_flags() -> set[str]:
    """The CPU feature flags of /proc/cpuinfo (empty where unavailable)."""
    return set(_cpuinfo().get("flags", "").split())


def simd_lanes(dtype_bits: int, flags: set[str] | None = None) -> tuple[int, str]:
    """Widest SIMD register in lanes of ``dtype_bits``-bit floats, and its name."""
    flags = cpu_flags() if flags is None else flags
    if "avx512f" in flags:
        return 512 // dtype_bits, "AVX-512 (512-bit)"
    if "avx" in flags or "avx2" in flags:
        return 256 // dtype_bits, "AVX/AVX2 (256-bit)"
    if "sse2" in flags:
        return 128 // dtype_bits, "SSE2 (128-bit)"
    return 1, "scalar"


def cores() -> int:
    """Cores this process may run on (the affinity mask, else os.cpu_count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def clock_ghz() -> float:
    """Nominal clock [GHz] from /proc/cpuinfo ("cpu MHz"; under KVM the TSC rate)."""
    mhz = _cpuinfo().get("cpu MHz")
    return float(mhz) / 1000.0 if mhz else float("nan")


# Two FMA units per core: every Intel Xeon Scalable server core with AVX-512 since
# Skylake-SP (Gold 6xxx / Platinum), and Sapphire Rapids and later (the amx / avx512_fp16
# flags of this machine's CPU) all have two 512-bit FMA pipes. The KVM guest does not
# expose the SKU, so this is an assumption, stated in every result.
FMA_UNITS = 2


def peak_flops(dtype: str = "float64", *, simd_bits: int | None = None) -> dict[str, Any]:
    """The machine's floating-point peak and its factors.

    peak = cores x SIMD lanes x FMA units x 2 flop per FMA x clock.

    Args:
        dtype: "float64" or "float32".
        simd_bits: vector width to assume [bits]; default the widest the CPU has.

    Returns:
        dict with ``gflops`` and each factor.
    """
    bits = 64 if dtype == "float64" else 32
    flags = cpu_flags()
    if simd_bits is None:
        lanes, simd = simd_lanes(bits, flags)
    else:
        lanes, simd = simd_bits // bits, f"{simd_bits}-bit"
    n_cores = cores()
    ghz = clock_ghz()
    fma = FMA_UNITS if ("fma" in flags or "avx512f" in flags) else 1
    flop_per_op = 2 if fma else 1
    gflops = n_cores * lanes * fma * flop_per_op * ghz
    return {
        "dtype": dtype, "cores": n_cores, "simd": simd, "lanes": lanes, "fma_units": fma,
        "flop_per_fma": flop_per_op, "clock_ghz": ghz, "gflops": gflops,
        "formula": f"{n_cores} cores x {lanes} lanes x {fma} FMA units x {flop_per_op} flop x {ghz:.2f} GHz",
    }


def load_average() -> list[float]:
    """1, 5 and 15 minute load averages (other processes on the machine slow everything)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def machine_info() -> dict[str, Any]:
    """Everything that the numbers depend on, for the results files."""
    ci = _cpuinfo()
    flags = cpu_flags()
    return {
        "timestamp": datetime.datetime.now().isoformat(timespec="seconds"),
        "cpu_model": ci.get("model name", platform.processor()),
        "cpu_family_model_stepping": f"{ci.get('cpu family')}/{ci.get('model')}/{ci.get('stepping')}",
        "cores": cores(),
        "clock_ghz": clock_ghz(),
        "cache": ci.get("cache size"),
        "simd_flags": sorted(f for f in flags if f in ("sse2", "avx", "avx2", "fma", "avx512f", "avx512dq",
                                                        "avx512vl", "avx512_fp16", "amx_tile")),
        "hypervisor": "hypervisor" in flags,
        "memory_gib": _meminfo_gib(),
        "load_average_1_5_15": load_average(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "numba": _version("numba"),
        "diffrax": _version("diffrax"),
        "jax_backend": jax.default_backend(),
        "env": {k: os.environ.get(k) for k in ("XLA_FLAGS", "OPENBLAS_CORETYPE", "OMP_NUM_THREADS",
                                               "NUMBA_NUM_THREADS") if os.environ.get(k)},
        "git_commit": _git_commit(),
        "jaxsim_uncommitted_changes": _core_changes(),
    }


# --------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------


def block(tree: Any) -> Any:
    """Wait for every JAX array in ``tree`` (asynchronous dispatch would hide the work)."""
    return jax.block_until_ready(tree)


def time_call(fn: Callable[[], Any], repeats: int = 5, *, warmup: int = 1) -> dict[str, Any]:
    """Wall time of ``fn()`` [s]: ``warmup`` untimed calls, then ``repeats`` timed ones.

    Each call is followed by ``block_until_ready`` on its result. The minimum is the
    number to quote (the least disturbed by other processes); the median is kept too, and
    the process CPU time of the fastest repeat (``cpu_s``, all threads).
    """
    return time_interleaved({"call": fn}, repeats, warmup=warmup)["call"]


def time_interleaved(calls: dict[str, Callable[[], Any]], rounds: int = 5, *, warmup: int = 1,
                     budget_s: float = 0.0, max_rounds: int = 40) -> dict[str, dict]:
    """``time_call`` for each of ``calls``, timed in alternation: round r times every call once.

    Ratios between calls timed one block after another move with the machine's load (a
    slow minute lands on one of them); in alternation each call's minimum comes from the
    same spells. ``budget_s``: more rounds (up to ``max_rounds``) where a round is short,
    so that the rounds take about that long in all: a handful of rounds of a few
    milliseconds each gives minima that still move with the load. Returns
    ``{name: time_call's dict}``.
    """
    t0 = time.perf_counter()
    for fn in calls.values():
        for _ in range(warmup):
            block(fn())
    one_round = (time.perf_counter() - t0) / max(1, warmup)
    if budget_s > 0 and warmup > 0:
        rounds = max(rounds, min(max_rounds, math.ceil(budget_s / max(one_round, 1e-9))))
    times: dict[str, list] = {k: [] for k in calls}
    cpu: dict[str, list] = {k: [] for k in calls}
    for _ in range(max(1, rounds)):
        for k, fn in calls.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            block(fn())
            times[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    out = {}
    for k, ts in times.items():
        best = int(np.argmin(ts))
        # cpu_s / min_s ~ the number of cores kept busy (XLA splits large kernels over threads);
        # well below that count means the run waited for cores other processes held.
        out[k] = {"min_s": ts[best], "median_s": statistics.median(ts), "cpu_s": cpu[k][best], "repeats": len(ts),
                  "times_s": [round(t, 6) for t in ts]}
    return out


def lower_and_compile(fn: Callable, *args: Any) -> tuple[Any, float, float]:
    """``(compiled, lower_s, compile_s)`` of ``fn`` (jitted here unless it is already) for ``args``.

    Through the ahead-of-time API (``jit(fn).lower(*args).compile()``): ``lower_s`` is the
    tracing and lowering, ``compile_s`` XLA's compile alone.
    """
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, t1 - t0, time.perf_counter() - t1


def compile_and_time(fn: Callable, *args: Any, repeats: int = 5, warmup: int = 1) -> dict[str, Any]:
    """Trace + lower, compile and run times of ``jax.jit(fn)(*args)``, measured apart.

    Uses the ahead-of-time API (``lower_and_compile``), so the compile time excludes the
    run and the run time excludes tracing and dispatch of a new shape.
    """
    compiled, lower_s, compile_s = lower_and_compile(fn, *args)
    run = time_call(lambda: compiled(*args), repeats, warmup=warmup)
    return {"lower_s": lower_s, "compile_s": compile_s, **run, "compiled": compiled}


# --------------------------------------------------------------------------------------
# The default scenario
# --------------------------------------------------------------------------------------


PRESET_FEATURES = (False, False)
"""The workload's static switches (``jaxsim._simulate.static_features``: no friction, no
controller backlash estimate), passed as ``simulate(_features=...)`` by the functions
below: they take params and gains as jit arguments, and traced values would otherwise
keep friction (torques of zero) and a second mode estimate in the program, which an
eager ``simulate`` of the preset leaves out (the forward run 1.3-1.6x slower). Results
files whose recorded commit predates this constant measured that traced program."""


def default_scenario(batch: int, dtype: str = "float64") -> tuple[Params, Gains]:
    """The benchmarks' workload: the default preset under a gain sweep of size ``batch``.

    ``Params.default()`` and ``Gains.default()`` (docs/model.md), the paper reference
    (1 rad, then 0 rad from 10 s), 20 s at dt = 1 ms with the switched controller. For
    ``batch`` > 1 every run gets its own gains: all nine gains of run j are the defaults
    times s_j, with s_j evenly spaced in [0.8, 1.2] (a gain-tuning population), so the
    gains carry a (batch, 3) leading axis and every trajectory is different.

    Returns:
        ``(params, gains)`` with leaves of ``dtype``.
    """
    dt = DTYPES[dtype]
    params = Params.default(dtype=dt)
    gains = Gains.default(dtype=dt)
    if batch > 1:
        s = jnp.linspace(0.8, 1.2, batch, dtype=dt)[:, None]
        gains = Gains(kp=gains.kp * s, ki=gains.ki * s, kd=gains.kd * s, N=gains.N)
    return params, gains


def forward_fn(simulate_fn: Callable | None = None, *, t_final: float = T_FINAL, dt: float = DT,
               save_every: int = SAVE_EVERY, checkpoint: bool = False) -> Callable:
    """``f(params, gains) -> (batch,) RMSE [rad]``: one simulation per run, then its RMSE.

    The unit of work of every jaxsim benchmark: ``simulate`` (default ``jaxsim.simulate``),
    keeping the state every ``save_every`` steps, and the RMSE of theta1 against the
    reference over those samples (``rmse_arrays``). Jit it at the outermost call.
    """
    from jaxsim import rmse_arrays, simulate

    sim = simulate if simulate_fn is None else simulate_fn
    extra = {"_features": PRESET_FEATURES} if simulate_fn is None else {}

    def f(params, gains):
        traj = sim(params, gains, t_final=t_final, dt=dt, save_every=save_every, checkpoint=checkpoint, **extra)
        return rmse_arrays(traj.x[..., 0], traj.ref)

    return f


def value_and_grad_fn(simulate_fn: Callable | None = None, **kwargs: Any) -> Callable:
    """``g(params, gains) -> (mean RMSE, d mean RMSE / d gains)``: reverse mode through the run.

    The gradient is taken with respect to every gain leaf (kp, ki, kd: (batch, 3); N).
    ``kwargs`` as ``forward_fn`` (``checkpoint=True`` for long horizons).
    """
    f = forward_fn(simulate_fn, **kwargs)
    return lambda params, gains: jax.value_and_grad(lambda g: jnp.mean(f(params, g)))(gains)


def adjoint_value_and_grad_fn(*, t_final: float = T_FINAL, dt: float = DT, save_every: int = SAVE_EVERY) -> Callable:
    """``g(params, gains) -> (mean RMSE, d mean RMSE / d gains)`` by the hand-written adjoint.

    The same loss as ``value_and_grad_fn`` (the mean over the batch of the RMSE of theta1
    [rad] on every ``save_every``-th sample), streamed through the run by
    ``evaluate(metrics=["rmse"], gradient="adjoint")`` (``jaxsim._adjoint``: checkpoints
    or a record of the states, each step's transpose written out), the tuners' default.
    """
    from jaxsim import evaluate

    def f(params, gains):
        rmse = evaluate(params, gains, metrics=["rmse"], gradient="adjoint", t_final=t_final, dt=dt,
                        save_every=save_every, _features=PRESET_FEATURES)["rmse"]
        return jnp.mean(rmse)

    return lambda params, gains: jax.value_and_grad(f, argnums=1)(params, gains)


def gains_row(gains: Gains, j: int = 0) -> Gains:
    """Run ``j`` of a batched ``Gains`` (or the gains themselves when unbatched)."""
    if np.ndim(gains.kp) == 1:
        return gains
    return Gains(kp=gains.kp[j], ki=gains.ki[j], kd=gains.kd[j], N=gains.N)


# The numba loop implements the frictionless plant with these 21 parameters, in this order.
NUMBA_PARAM_FIELDS = ("g", "m", "l", "J_B", "J_s", "J_p", "r1", "r2", "K", "C", "B", "R_d", "L_d", "K1d", "K2d",
                      "R_a", "L_a", "K1a", "K2a", "V_max_d", "V_max_a")


def param_vector(params: Params) -> np.ndarray:
    """(21,) float64 parameter values in ``NUMBA_PARAM_FIELDS`` order (for the numba loop).

    Raises ``ValueError`` for parameters the numba loop does not model (friction).
    """
    for k in ("b1", "bp", "Tc1", "Tcp"):
        if np.any(np.asarray(getattr(params, k)) != 0):
            raise ValueError(f"the numba loop is frictionless; got {k} = {getattr(params, k)}")
    return np.array([float(getattr(params, k)) for k in NUMBA_PARAM_FIELDS], dtype=np.float64)


def gain_vector(gains: Gains) -> np.ndarray:
    """(10,) float64 [kp (3), ki (3), kd (3), N] of unbatched ``gains``."""
    return np.concatenate([np.asarray(gains.kp, float), np.asarray(gains.ki, float), np.asarray(gains.kd, float),
                           [float(gains.N)]])


def paper_reference_steps(n_steps: int, dt: float, t_reverse: float = 10.0) -> np.ndarray:
    """(n_steps,) the paper reference held over each step at its midpoint (docs/model.md)."""
    t_mid = (np.arange(n_steps) + 0.5) * dt
    return np.where(t_mid < t_reverse, 1.0, 0.0)


TIGHT = {"method": "LSODA", "rtol": 1e-10, "atol": 1e-12}
"""The tight reference: jaxsim.scipy_sim (scipy, every switch event-located) at these settings."""


def tight_reference(params: Params, gains: Gains, t_final: float = T_FINAL, save_dt: float = DT * SAVE_EVERY,
                    **overrides: Any) -> np.ndarray:
    """(T,) theta1 [rad] of the tight reference on the grid 0, save_dt, ..., t_final."""
    from jaxsim import paper_reference
    from jaxsim.scipy_sim import simulate_scipy

    t_eval = np.arange(round(t_final / save_dt) + 1) * save_dt
    kw = {**TIGHT, **overrides}
    res = simulate_scipy(params, gains, paper_reference(), t_final=t_final, t_eval=t_eval, **kw)
    return res.x[:, 0]


def max_error(theta1: Any, reference: np.ndarray) -> float:
    """Largest |theta1 - reference| [rad] over the saved grid (NaN, i.e. diverged, gives inf)."""
    e = np.abs(np.asarray(theta1, dtype=np.float64) - reference)
    return float(np.max(e)) if np.all(np.isfinite(e)) else float("inf")


# --------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items() if k != "compiled"}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def md_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """A Markdown table of ``rows`` (dicts), numbers in 4 significant digits."""
    if not rows:
        return "(no rows)\n"
    columns = list(columns or rows[0].keys())

    def fmt(v: Any) -> str:
        if v is None:
            return ""
        if isinstance(v, bool):
            return str(v)
        if isinstance(v, (int, np.integer)):
            return str(v)
        if isinstance(v, (float, np.floating)):
            if not math.isfinite(v):
                return str(v)
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_results(name: str, payload: dict[str, Any], out_dir: Path | str | None = None,
                  markdown: str | None = None) -> Path:
    """Write ``<out_dir>/<name>.json`` (and ``<name>.md`` if ``markdown`` is given).

    The machine description and the load average at the end are added to the JSON.
    """
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": name, "machine": machine_info(), **payload}
    path = out / f"{name}.json"
    path.write_text(json.dumps(_jsonable(payload), indent=1) + "\n")
    if markdown is not None:
        m = payload["machine"]
        header = (f"<!-- generated by benchmarks/{name}.py -->\n\n"
                  f"Machine: {m['cpu_model']}, {m['cores']} cores, {m['clock_ghz']:.2f} GHz, "
                  f"JAX {m['jax']}, load average (1/5/15 min) {m['load_average_1_5_15']} at the end; "
                  f"{m['timestamp']}.\n\n")
        (out / f"{name}.md").write_text(header + markdown)
    return path


def base_parser(description: str) -> argparse.ArgumentParser:
    """Arguments common to every benchmark: ``--smoke`` (tiny sizes) and ``--out``."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--smoke", action="store_true", help="tiny sizes: checks the script runs (seconds)")
    p.add_argument("--out", type=Path, default=None, help=f"results folder (default {RESULTS_DIR})")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement (min is reported)")
    return p


def run_child(script: str | Path, *argv: str, env: dict | None = None) -> dict:
    """Run ``python script --child *argv`` in a fresh process; return the JSON it prints after ``@@``.

    For measurements that need their own process: a device setup made before JAX
    starts, a CPU affinity, or a peak RSS of their own.
    """
    import sys

    cmd = [sys.executable, str(Path(script).resolve()), "--child", *argv]
    proc = subprocess.run(cmd, env=os.environ.copy() if env is None else env, capture_output=True, text=True,
                          check=False)
    if proc.returncode:
        raise RuntimeError(f"{Path(script).name} {' '.join(argv)}: {proc.stderr[-3000:]}")
    line = next(l for l in proc.stdout.splitlines() if l.startswith("@@"))
    return json.loads(line[2:])


def say(*args: Any) -> None:
    """Print and flush (progress of long runs)."""
    print(*args, flush=True)
