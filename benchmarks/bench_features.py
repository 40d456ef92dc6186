"""What each scenario feature costs: disturbances, friction, sensing, controllers, anti-windup.

Times ``jaxsim.evaluate`` (RMSE only, streamed) on the default scenario (20 s at
dt = 1 ms, RK4, float64) with one feature switched on at a time, against the plain preset
in the same run. Features that are off cost nothing by construction (they are static
switches of the compiled loop, and the preset's trajectories are bit-identical to the
loop without them; tests/test_features.py checks the bits); this measures what they
cost when on:

* ``step_disturbance``: a 0.1 N m step at 5 s (a staircase: read once per step);
* ``sine_disturbance``: a 1 Hz sine (smooth: read at every integrator stage);
* ``random_disturbance``: 32 seeded sines per run, one seed per lane;
* ``friction``: viscous + smoothed Coulomb friction on both shafts (two tanh per stage);
* ``sensor_noise``: Gaussian noise on both angles, one ``jax.random`` draw per step and lane;
* ``encoder``: 4096-count quantisation of both angles;
* ``b_hat``: the switched controller with its own backlash estimate (mode detected twice);
* ``preload``, ``backlash_inverse``: the two other compensation schemes;
* ``back_calculation``: the back-calculation anti-windup.

The variants alternate within each repeat, so load affects them alike; the ratios to
``preset`` are the result. Compile time is reported apart from run time.

    python benchmarks/bench_features.py           # ~5 min
    python benchmarks/bench_features.py --smoke   # seconds
"""

from __future__ import annotations

import dataclasses
import time

import _common as C  # noqa: I001  (first: enables float64)

import jax
import jax.numpy as jnp
import numpy as np

import jaxsim

FULL = dict(batches=[1024], t_final=C.T_FINAL, repeats=3)
SMOKE = dict(batches=[16], t_final=0.05, repeats=1)


def variants(batch: int, dtype) -> dict[str, tuple]:
    """name -> (params, gains, options) of each feature on the default scenario."""
    params, gains = C.default_scenario(batch, "float64")
    seeds = np.arange(batch)
    friction = dataclasses.replace(params, b1=jnp.asarray(1e-3, dtype), bp=jnp.asarray(1e-5, dtype),
                                   Tc1=jnp.asarray(5e-3, dtype), Tcp=jnp.asarray(1e-4, dtype))
    return {
        "preset": (params, gains, {}),
        "step_disturbance": (params, gains, dict(disturbance=jaxsim.step(0.1, 5.0, dtype=dtype))),
        "sine_disturbance": (params, gains, dict(disturbance=jaxsim.sine(0.1, 1.0, dtype=dtype))),
        "random_disturbance": (params, gains, dict(disturbance=jaxsim.random_disturbance(0.1, 5.0, seeds,
                                                                                         dtype=dtype))),
        "friction": (friction, gains, {}),
        "sensor_noise": (params, gains, dict(sensor=jaxsim.Sensor(noise_theta1=1e-4, noise_theta_p=1e-3,
                                                                  seed=seeds))),
        "encoder": (params, gains, dict(sensor=jaxsim.Sensor(counts_theta1=4096.0, counts_theta_p=4096.0))),
        "b_hat": (params, dataclasses.replace(gains, B_hat=jnp.asarray(1.2e-4, dtype)), {}),
        "preload": (params, gains, dict(controller="preload")),
        "backlash_inverse": (params, gains, dict(controller="backlash_inverse")),
        "back_calculation": (params, gains, dict(anti_windup="back_calculation")),
    }


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.splitlines()[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    dtype = jnp.float64
    rows = []
    for batch in cfg["batches"]:
        built = {}
        for name, (p, g, opts) in variants(batch, dtype).items():
            def run(p=p, g=g, opts=opts):
                return jaxsim.evaluate(p, g, t_final=cfg["t_final"], metrics=["rmse"], **opts)["rmse"]

            t0 = time.perf_counter()
            C.block(run())  # first call: trace + compile + one run
            first = time.perf_counter() - t0
            built[name] = (run, first)
            C.say(f"batch {batch}: {name} compiled ({first:.1f} s first call)")
        times = {name: [] for name in built}
        for _ in range(repeats):
            for name, (run, _) in built.items():
                times[name].append(C.time_call(run, 1, warmup=0)["min_s"])
        steps = round(cfg["t_final"] / C.DT)
        base = min(times["preset"])
        for name, (_, first) in built.items():
            t = min(times[name])
            rows.append({"dtype": "float64", "batch": batch, "feature": name, "steps": steps, "run_s": t,
                         "first_call_s": first, "compile_s_approx": max(first - t, 0.0),
                         "steps_per_s": batch * steps / t, "vs_preset": t / base})
            C.say(f"batch {batch:5d} {name:19s} {t:.3f} s  {t / base:.2f}x preset")
    md = ("`jaxsim.evaluate` (RMSE only), default scenario, dt = 1 ms, RK4, float64; each feature on its own, "
          f"timed alternately, minimum of {repeats}; `compile_s_approx` = first call - warm run. "
          "`vs_preset` > 1: slower than the preset.\n\n" + C.md_table(rows))
    payload = {"smoke": bool(args.smoke), "config": cfg, "rows": rows, "devices": len(jax.devices())}
    C.write_results("bench_features", payload, args.out, md)
    print(md)
    return payload


if __name__ == "__main__":
    main()
