"""The limit: floating-point work of one RK4 step, the machine's peak, and the fraction reached.

Work per step, per trajectory, counted two ways:

* by hand (``HAND_COUNT`` below, from docs/model.md as the vectorised code evaluates it:
  every branch of the switch computed, then selected): the arithmetic that depends on the
  state, the parameter-only products (n, Kbar, I1, ...) being loop-invariant;
* by XLA (``compiled.cost_analysis()`` of one jitted RK4 step of the closed loop at batch
  B, divided by B): XLA counts every elementwise operation of the optimised program,
  compares, selects and min/max included, and counts an operation again wherever fusion
  duplicated it into several kernels.

Peak: cores x SIMD lanes x FMA units x 2 flop x clock (``_common.peak_flops``), for the
widest vectors of the CPU (AVX-512) and for the 256-bit vectors XLA's CPU backend emits
(``prefer-vector-width=256`` in its LLVM function attributes). Achieved: hand-counted
flops per step x measured steps/s of the default scenario at batch 4096.

The script also reads the structure of the compiled step loop: the number of separate
kernels (XLA fusions) in the body of the innermost ``while`` loop, each of which streams
its (8, batch) operands through memory once per step.

And the price of the gravity term's sine: ``jnp.sin`` (a scalar libm call per element on
a CPU) against ``jaxsim._trig.sin`` (range reduction and polynomial, vectorised), per
element in a loop over 2048 lanes and in the whole simulation, the plant built with one
and then the other, in this run.

    python benchmarks/bench_roofline.py            # full sizes (a minute)
    python benchmarks/bench_roofline.py --smoke
"""

from __future__ import annotations

import contextlib
import re
import types

import _common as C  # noqa: I001

import jax
import jax.numpy as jnp
import numpy as np

from jaxsim import controller_output
from jaxsim import INTEGRATORS

rk4_step = INTEGRATORS["rk4"]
from jaxsim import Gains
from jaxsim import plant_rhs

FULL = dict(batch=4096, t_final=C.T_FINAL, repeats=3, dtypes=["float64", "float32"], sin_steps=2000)
SMOKE = dict(batch=4, t_final=0.02, repeats=1, dtypes=["float64"], sin_steps=2)

# Flops of one closed-loop field evaluation that depend on the state, as the batched code
# computes them (all three PIDs and both contact torques, then selected).
HAND_COUNT = {
    "mesh deflections r3, r3dot, r4": 5,
    "error e and filtered derivative N (e - xf)": 3,
    "three PID laws kp e + ki q + kd D": 15,
    "anti-windup product e v_d": 1,
    "contact torques Kbar r3 + Cbar r3dot, Kbar r4 + Cbar r3dot": 5,
    "gravity m g l sin(theta1) (sin counted apart)": 1,
    "d omega1 = (gravity - tau2 + K2a i_a) / I1": 4,
    "d omega_p = (K2d i_d + tau2 / n) / J_p": 4,
    "d i_d = (V_d - R_d i_d - K1d omega_p) / L_d": 5,
    "d i_a = (V_a - R_a i_a - K1a omega1) / L_a": 5,
}
FIELD_FLOPS = sum(HAND_COUNT.values())  # 48, of which 4 divisions; plus 1 sin
RK4_COMBINE_FLOPS = 8 * (3 * 2 + 6)  # 8 components: three stage inputs y + h k, then y + dt/6 (k1 + 2 (k2 + k3) + k4)
STEP_FLOPS = 4 * FIELD_FLOPS + RK4_COMBINE_FLOPS  # 288 (+ 4 sin)
# The scalar loop (numba) evaluates only the active branch: one PID (two in the gap) and one torque.
SCALAR_FIELD_FLOPS_CONTACT = FIELD_FLOPS - 10 - 3
SCALAR_STEP_FLOPS = 4 * SCALAR_FIELD_FLOPS_CONTACT + RK4_COMBINE_FLOPS


def one_step(z, params, gains, r, dt):
    """One RK4 step of the continuous closed loop (as ``simulate`` takes it), z (8, batch)."""

    def f(t, y):
        p, u, dq, dxf, _ = controller_output(y, r, params, gains, controller="switched")
        return jnp.concatenate([plant_rhs(y[:6], u, p, params), dq[None], dxf[None]])

    return rk4_step(f, 0.0, z, dt)


def xla_cost(batch: int, dtype: str) -> dict:
    params, gains = C.default_scenario(batch, dtype)
    gm = Gains(kp=jnp.moveaxis(gains.kp, -1, 0), ki=jnp.moveaxis(gains.ki, -1, 0), kd=jnp.moveaxis(gains.kd, -1, 0),
               N=gains.N)
    dt = C.DTYPES[dtype]
    z = jnp.zeros((8, batch) if batch > 1 else (8,), dt)
    compiled = jax.jit(one_step).lower(z, params, gm, jnp.asarray(1.0, dt), jnp.asarray(C.DT, dt)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {k: float(cost.get(k, float("nan"))) / batch for k in ("flops", "transcendentals", "bytes accessed")}


def loop_kernels(compiled_text: str) -> int:
    """Kernels (fusions) in the largest while-loop body of an optimised HLO module."""
    bodies = set(re.findall(r"body=%([\w.\-]+)", compiled_text))
    best = 0
    for name in bodies:
        m = re.search(r"^%" + re.escape(name) + r" .*?\n}\n", compiled_text, flags=re.S | re.M)
        if m:
            best = max(best, m.group(0).count(" fusion("))
    return best


def sin_cost(dtype: str, lanes: int = 2048, steps: int = 2000, repeats: int = 5) -> list[dict]:
    """ns per element of each sine inside a loop (x += 1e-9 f(x), so nothing is hoisted)."""
    from jaxsim import _trig

    x0 = jnp.asarray(np.random.default_rng(0).uniform(-0.5, 0.5, lanes), C.DTYPES[dtype])
    rows = []
    for name, fn in (("add only", lambda c: c), ("jnp.sin", jnp.sin), ("jaxsim._trig.sin", _trig.sin)):
        run = jax.jit(lambda x, fn=fn: jax.lax.scan(lambda c, _: (c + 1e-9 * fn(c), None), x, None, length=steps)[0])
        t = C.time_call(lambda: run(x0), repeats)
        rows.append({"dtype": dtype, "function": name, "ns_per_element": 1e9 * t["min_s"] / (lanes * steps)})
    return rows


@contextlib.contextmanager
def libm_sine():
    """The plant with jnp.sin / jnp.cos instead of jaxsim._trig's (for the comparison only)."""
    from jaxsim import _plant

    saved = _plant._trig
    _plant._trig = types.SimpleNamespace(sin=jnp.sin, cos=jnp.cos)
    jax.clear_caches()  # the jitted simulator must be traced again with the other sine
    try:
        yield
    finally:
        _plant._trig = saved
        jax.clear_caches()


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    load_start = C.load_average()
    batch = cfg["batch"]
    n_steps = round(cfg["t_final"] / C.DT)
    rows = []
    for dtype in cfg["dtypes"]:
        cost = xla_cost(batch, dtype)
        params, gains = C.default_scenario(batch, dtype)
        r = C.compile_and_time(C.forward_fn(t_final=cfg["t_final"]), params, gains, repeats=repeats)
        kernels = loop_kernels(r["compiled"].as_text())
        sps = batch * n_steps / r["min_s"]
        peak = C.peak_flops(dtype)
        peak256 = C.peak_flops(dtype, simd_bits=256)
        achieved = STEP_FLOPS * sps / 1e9
        rows.append({
            "dtype": dtype, "batch": batch, "steps_per_s": sps, "hand_flops_per_step": STEP_FLOPS,
            "xla_flops_per_step": cost["flops"], "xla_transcendentals_per_step": cost["transcendentals"],
            "xla_bytes_per_step": cost["bytes accessed"], "kernels_per_step": kernels,
            "achieved_gflops": achieved, "peak_gflops": peak["gflops"], "fraction_of_peak": achieved / peak["gflops"],
            "peak_gflops_256bit": peak256["gflops"], "fraction_of_256bit_peak": achieved / peak256["gflops"],
            "cpu_over_wall": r["cpu_s"] / r["min_s"], "peak_formula": peak["formula"],
        })
        C.say(f"{dtype}: {sps / 1e6:.2f} M steps/s x {STEP_FLOPS} flop = {achieved:.2f} GFLOP/s, "
              f"{100 * achieved / peak['gflops']:.2f}% of {peak['gflops']:.1f} GFLOP/s ({peak['formula']}); "
              f"XLA counts {cost['flops']:.0f} ops/step; {kernels} kernels per step")
    sines = [row for dtype in cfg["dtypes"] for row in sin_cost(dtype, steps=cfg["sin_steps"], repeats=repeats)]
    params, gains = C.default_scenario(batch, "float64")
    with libm_sine():
        libm = C.compile_and_time(C.forward_fn(t_final=cfg["t_final"]), params, gains, repeats=repeats)
    vectorised = C.compile_and_time(C.forward_fn(t_final=cfg["t_final"]), params, gains, repeats=repeats)
    simulation = [{"sine": "jnp.sin (libm)", "run_s": libm["min_s"], "steps_per_s": batch * n_steps / libm["min_s"]},
                  {"sine": "jaxsim._trig.sin", "run_s": vectorised["min_s"],
                   "steps_per_s": batch * n_steps / vectorised["min_s"]}]
    speedup = libm["min_s"] / vectorised["min_s"]
    for r in sines:
        C.say(f"{r['dtype']} {r['function']}: {r['ns_per_element']:.2f} ns per element")
    C.say(f"whole simulation, batch {batch}, float64: libm sine {libm['min_s']:.3f} s, vectorised "
          f"{vectorised['min_s']:.3f} s ({speedup:.2f}x)")
    peak_scalar = C.peak_flops("float64", simd_bits=64)
    one_core_scalar = peak_scalar["gflops"] / peak_scalar["cores"]
    md = ("Hand count per closed-loop field evaluation (state-dependent flops, all branches):\n\n"
          + C.md_table([{"term": k, "flops": v} for k, v in HAND_COUNT.items()])
          + f"\nPer RK4 step: 4 x {FIELD_FLOPS} + {RK4_COMBINE_FLOPS} (stage combinations) = {STEP_FLOPS} flops and "
            f"4 sin; the scalar loop (active branch only, in contact) needs {SCALAR_STEP_FLOPS}.\n\n"
          + C.md_table(rows, ["dtype", "batch", "steps_per_s", "hand_flops_per_step", "xla_flops_per_step",
                              "kernels_per_step", "achieved_gflops", "peak_gflops", "fraction_of_peak",
                              "peak_gflops_256bit", "fraction_of_256bit_peak"])
          + f"\nPeak: {rows[0]['peak_formula']} (float64); FMA units per core assumed "
            f"{C.FMA_UNITS} (not visible inside the KVM guest). One scalar core: {one_core_scalar:.1f} GFLOP/s.\n"
          + "\nThe gravity term's sine, per element in a loop over 2048 lanes:\n\n" + C.md_table(sines)
          + f"\nThe whole simulation (batch {batch}, float64, this run), the plant built with each sine "
            f"({speedup:.2f}x):\n\n" + C.md_table(simulation))
    payload = {"config": cfg, "smoke": args.smoke, "load_average_start": load_start, "hand_count": HAND_COUNT,
               "field_flops": FIELD_FLOPS, "step_flops": STEP_FLOPS, "scalar_step_flops": SCALAR_STEP_FLOPS,
               "rows": rows, "peak_float64": C.peak_flops("float64"), "peak_float32": C.peak_flops("float32"),
               "scalar_core_gflops": one_core_scalar, "sine_per_element": sines, "sine_in_simulation": simulation,
               "vectorised_sine_speedup": speedup}
    C.write_results("bench_roofline", payload, args.out, md)
    return payload


if __name__ == "__main__":
    main()
