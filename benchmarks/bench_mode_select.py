"""How the contact mode is selected: nested ``jnp.where``, ``lax.select_n``, ``jnp.select``.

``jaxsim._modes.select_mode`` is the one place where the simulator picks the value of the
active contact mode (mesh torque, the switched PID's drive and anti-drive commands, the
stored energy). This script times the whole default scenario (``simulate``, 20 s at
dt = 1 ms, final state only) with each of three implementations of that helper, swapped
in with ``unittest.mock.patch.object`` on the modules that call it:

* ``where``: ``jnp.where(p == 0, a, jnp.where(p == 2, c, b))`` (two elementwise selects);
* ``select_n``: ``lax.select_n(p, a, b, c)`` on the integer mode (one n-way select, after
  broadcasting the cases to one shape);
* ``select``: ``jnp.select([p == 0, p == 1, p == 2], [a, b, c])``.

The variants alternate within each repeat, so load on the machine affects them alike;
the ratios to ``where`` are the result. It also counts the kernels of one compiled RK4
step (HLO fusions), which is what the CPU backend pays per step.

    python benchmarks/bench_mode_select.py           # ~3 min
    python benchmarks/bench_mode_select.py --smoke   # seconds
"""

from __future__ import annotations

from unittest import mock

import _common as C  # noqa: I001  (first: enables float64)

import jax
import jax.numpy as jnp
from jax import lax

import jaxsim
from jaxsim import _control, _plant


def where_variant(p, a, b, c):
    return jnp.where(p == 0, a, jnp.where(p == 2, c, b))


def select_n_variant(p, a, b, c):
    shape = jnp.broadcast_shapes(jnp.shape(p), jnp.shape(a), jnp.shape(b), jnp.shape(c))
    dtype = jnp.result_type(a, b, c)
    cases = [jnp.broadcast_to(jnp.asarray(v, dtype), shape) for v in (a, b, c)]
    return lax.select_n(jnp.broadcast_to(p, shape).astype(jnp.int32), *cases)


def select_variant(p, a, b, c):
    return jnp.select([p == 0, p == 1, p == 2], [a, b, c])


VARIANTS = {"where": where_variant, "select_n": select_n_variant, "select": select_variant}
FULL = dict(batches=[1024, 4096], dtypes=["float64", "float32"], t_final=C.T_FINAL, repeats=5)
SMOKE = dict(batches=[16], dtypes=["float64"], t_final=0.02, repeats=1)


def compiled_for(variant, batch, dtype, t_final):
    """The compiled default scenario with ``variant`` as the mode selection."""
    params, gains = C.default_scenario(batch, dtype)
    n = round(t_final / C.DT)

    def run(params, gains):
        return jaxsim.simulate(params, gains, t_final=t_final, dt=C.DT, save_every=n,
                               _features=C.PRESET_FEATURES).x[..., -1, 0]

    with mock.patch.object(_plant, "select_mode", variant), mock.patch.object(_control, "select_mode", variant):
        jax.clear_caches()
        compiled = jax.jit(run).lower(params, gains).compile()
    fusions = compiled.as_text().count("fusion")
    return compiled, (params, gains), fusions


def main(argv=None) -> dict:
    args = C.base_parser(__doc__.splitlines()[0]).parse_args(argv)
    cfg = SMOKE if args.smoke else FULL
    repeats = args.repeats or cfg["repeats"]
    rows = []
    for dtype in cfg["dtypes"]:
        for batch in cfg["batches"]:
            built = {name: compiled_for(v, batch, dtype, cfg["t_final"]) for name, v in VARIANTS.items()}
            outs = {name: C.block(c(*a)) for name, (c, a, _) in built.items()}
            for name in VARIANTS:  # the same trajectories, bit for bit
                assert bool(jnp.all(outs[name] == outs["where"])), f"{name} changes the result"
            times = {name: [] for name in VARIANTS}
            for _ in range(repeats):
                for name, (c, a, _) in built.items():
                    times[name].append(C.time_call(lambda: c(*a), 1, warmup=0)["min_s"])
            steps = round(cfg["t_final"] / C.DT)
            best_where = min(times["where"])
            for name in VARIANTS:
                t = min(times[name])
                rows.append({"dtype": dtype, "batch": batch, "variant": name, "steps": steps, "run_s": t,
                             "steps_per_s": batch * steps / t, "vs_where": t / best_where,
                             "hlo_fusion_mentions": built[name][2]})
                C.say(f"{dtype} batch {batch:5d} {name:9s} {t:.3f} s  {t / best_where:.3f}x where")
    md = ("Default scenario, `simulate` final state only, dt = 1 ms, RK4; each variant compiled apart, "
          f"timed alternately, minimum of {repeats}. `vs_where` > 1: slower than nested where.\n\n"
          + C.md_table(rows))
    payload = {"smoke": bool(args.smoke), "config": cfg, "rows": rows}
    C.write_results("bench_mode_select", payload, args.out, md)
    print(md)
    return payload


if __name__ == "__main__":
    main()
