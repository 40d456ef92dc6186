"""The closed loop over ``lax.scan``: the jit boundary of the simulator.

``simulate`` validates its inputs (concrete values, before any tracing), then calls one
jitted function whose static arguments are only names and integers (step counts), so new
parameter, gain or reference values never retrace.

Batching is native: every leaf of ``Params`` (shape (*batch) or ()), ``Gains``
((*batch, 3), N (*batch) or ()) and ``x0`` ((*batch, 6)) may carry leading batch axes; they
broadcast together. Inside, the batch is flattened and put on the *minor* axis, the state
being (8, batch): the vector field is elementwise over the state components, so XLA
vectorises along the contiguous batch axis. ``jax.vmap(simulate)`` works as well.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._control import CONTROLLERS, controller_output
from ._integrate import INTEGRATORS
from ._modes import mesh_deflections, mode_from_deflection, mode_weights
from ._params import Gains, Params
from ._plant import CONTACT_LAWS, plant_rhs
from ._signals import Samples, paper_reference

DEFAULT_DT = 1e-3  # s; see docs/numerics.md for the accuracy this gives
DEFAULT_T_FINAL = 20.0  # s


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["t", "x", "mode", "u", "ref", "controller_state", "diverged"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A simulated closed-loop run, at the saved sample times.

    Attributes:
        t: (T,) sample times [s], 0 to t_final every ``save_every * dt``.
        x: (*batch, T, 6) plant state [theta1 rad, omega1 rad/s, theta_p rad,
            omega_p rad/s, i_d A, i_a A]; NaN from the first sample after divergence.
        mode: (*batch, T) contact mode p (0 positive, 1 gap, 2 negative contact).
        u: (*batch, T, 2) applied voltages [V_d, V_a] in V (after saturation), i.e. the
            values acting from each sample time on.
        ref: (T,) reference r(t) [rad] (right-continuous at jumps).
        controller_state: (*batch, T, 2) error integral q [rad s] and derivative-filter
            state xf [rad].
        diverged: (*batch,) True where the run left the bound ``divergence_threshold`` or
            became non-finite; its state is frozen there and reported as NaN.
    """

    t: jax.Array
    x: jax.Array
    mode: jax.Array
    u: jax.Array
    ref: jax.Array
    controller_state: jax.Array
    diverged: jax.Array

    @property
    def theta1(self) -> jax.Array:
        """(*batch, T) pendulum angle [rad]."""
        return self.x[..., 0]


def _leaf_batch_shape(params: Params, gains: Gains, x0) -> tuple[int, ...]:
    shapes = [np.shape(v) for v in jax.tree_util.tree_leaves(params)]
    shapes += [np.shape(gains.kp)[:-1], np.shape(gains.ki)[:-1], np.shape(gains.kd)[:-1], np.shape(gains.N)]
    shapes.append(np.shape(x0)[:-1])
    try:
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError as err:
        raise ValueError(f"batch shapes of params, gains and x0 do not broadcast: {err}") from None


def _validate(params, gains, reference, t_final, dt, controller, contact_law, method, save_every,
              controller_period, x0, divergence_threshold, mode_temperature=None):
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsim.Params, got {type(params).__name__}")
    if not isinstance(gains, Gains):
        raise ValueError(f"gains must be a jaxsim.Gains, got {type(gains).__name__}")
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    if contact_law not in CONTACT_LAWS:
        raise ValueError(f"contact_law must be one of {CONTACT_LAWS}, got {contact_law!r}")
    if method not in INTEGRATORS:
        raise ValueError(f"method must be one of {tuple(INTEGRATORS)}, got {method!r}")
    try:
        dt = float(dt)
        t_final = float(t_final)
    except (TypeError, jax.errors.ConcretizationTypeError):
        raise ValueError("dt and t_final must be concrete Python numbers [s] (they fix the step count)") from None
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0 [s], got {dt!r}")
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be a finite number > 0 [s], got {t_final!r}")
    n_steps = round(t_final / dt)
    if n_steps < 1 or abs(n_steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final = {t_final} s is not a whole number of steps dt = {dt} s ({t_final / dt} steps)")
    if not (isinstance(save_every, (int, np.integer)) and save_every >= 1):
        raise ValueError(f"save_every must be an int >= 1, got {save_every!r}")
    if n_steps % save_every:
        raise ValueError(f"save_every = {save_every} does not divide the {n_steps} steps")
    sample_every = None
    if controller_period is not None:
        ts = float(controller_period)
        sample_every = round(ts / dt)
        if sample_every < 1 or abs(sample_every * dt - ts) > 1e-9 * ts:
            raise ValueError(f"controller_period = {ts} s must be a whole number (>= 1) of steps dt = {dt} s")
    if isinstance(reference, Samples):
        if np.shape(reference.values)[-1] != n_steps:
            raise ValueError(
                f"reference samples: need one value per integration step ({n_steps}), got {np.shape(reference.values)[-1]}"
            )
        if not isinstance(reference.dt, jax.core.Tracer) and abs(float(reference.dt) - dt) > 1e-12 * dt:
            raise ValueError(f"reference samples were given on dt = {float(reference.dt)} s, simulate uses dt = {dt} s")
    if not callable(reference) or not hasattr(reference, "piecewise_constant"):
        raise ValueError("reference must be a jaxsim reference (paper_reference, step, steps, square_wave, sine, samples)")
    if mode_temperature is not None and not (isinstance(mode_temperature, jax.core.Tracer) or float(mode_temperature) > 0):
        raise ValueError(f"mode_temperature must be > 0 [rad] or None, got {mode_temperature!r}")
    if not (divergence_threshold > 0):
        raise ValueError(f"divergence_threshold must be > 0, got {divergence_threshold!r}")
    params.validate()
    gains.validate()
    if x0 is not None:
        if np.shape(x0)[-1:] != (6,):
            raise ValueError(f"x0 must have shape (..., 6) [theta1, omega1, theta_p, omega_p, i_d, i_a], got {np.shape(x0)}")
        if not isinstance(x0, jax.core.Tracer):
            a = np.asarray(x0, dtype=float)
            if not np.isfinite(a).all():
                raise ValueError("x0 contains NaN or inf")
            if controller == "drive_only" and np.any(a[..., 5] != 0):
                raise ValueError("x0: the drive-only anti-drive is open-circuit, so i_a (x0[..., 5]) must be 0")
    return dt, n_steps, sample_every


def simulate(
    params: Params,
    gains: Gains,
    reference: Any = None,
    *,
    t_final: float = DEFAULT_T_FINAL,
    dt: float = DEFAULT_DT,
    controller: str = "switched",
    x0: Any = None,
    controller_state0: Any = None,
    method: str = "rk4",
    save_every: int = 1,
    contact_law: str = "linear",
    controller_period: Optional[float] = None,
    checkpoint: bool = False,
    divergence_threshold: float = 1e6,
    mode_temperature: Optional[float] = None,
) -> Trajectory:
    """Simulate the closed loop: hybrid plant + switched (or drive-only) PID.

    Args:
        params: ``Params``; leaves () or (*batch).
        gains: ``Gains``; kp, ki, kd of shape (*batch, 3), N () or (*batch).
        reference: a jaxsim reference (default ``paper_reference()``: 1 rad, then 0 rad
            from t = 10 s).
        t_final: horizon [s]; a whole number of steps.
        dt: fixed integration step [s] (default 1e-3 s).
        controller: ``"switched"`` (drive / anti-drive, Algorithm 2) or ``"drive_only"``.
        x0: (*batch, 6) initial plant state (default zeros: upright, at rest, r3 = 0).
        controller_state0: (*batch, 2) initial error integral q [rad s] and filter state
            xf [rad] (default zeros).
        method: ``"rk4"`` (default), ``"heun"`` or ``"euler"``.
        save_every: keep every k-th step (k must divide the step count).
        contact_law: ``"linear"`` or ``"no_pull"`` (see ``mesh_torque``).
        controller_period: if given, a sampled controller with zero-order hold and this
            period Ts [s] (a whole number of steps); default continuous.
        checkpoint: rematerialise the scan in segments for reverse-mode gradients, storing
            O(sqrt(T)) carries instead of every step (same values; less memory, ~1 extra
            forward pass of compute).
        divergence_threshold: a run whose closed-loop state exceeds this in absolute
            value, or turns non-finite, is flagged ``diverged`` and frozen.
        mode_temperature: if given, replace the hard mode switch (elementwise select) by the
            smoothed blend ``mode_weights`` at this temperature T [rad of mesh deflection],
            in both the mesh torque and the controller (the recorded ``mode`` stays the
            hard one). Exact as T -> 0; for gradients across switches. Default: hard.

    Returns:
        ``Trajectory`` with T = n_steps / save_every + 1 samples.

    Raises:
        ValueError: on invalid values (naming the field), before any tracing.
    """
    reference = paper_reference(dtype=jnp.result_type(params.m)) if reference is None else reference
    dt, n_steps, sample_every = _validate(
        params, gains, reference, t_final, dt, controller, contact_law, method, save_every,
        controller_period, x0, divergence_threshold, mode_temperature,
    )
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(params))
    # One dtype, strongly typed: Python floats or weakly typed leaves would otherwise change
    # the trace signature and recompile.
    canon = lambda a: jnp.asarray(a, dtype)
    params = jax.tree_util.tree_map(canon, params)
    gains = jax.tree_util.tree_map(canon, gains)
    reference = jax.tree_util.tree_map(canon, reference)
    if x0 is None:
        x0 = jnp.zeros((6,), dtype=dtype)
    if controller_state0 is None:
        controller_state0 = jnp.zeros((2,), dtype=dtype)
    elif np.shape(controller_state0)[-1:] != (2,):
        raise ValueError(f"controller_state0 must have shape (..., 2) [q, xf], got {np.shape(controller_state0)}")
    x0 = jnp.asarray(x0, dtype)
    c0 = jnp.asarray(controller_state0, dtype)
    lead = np.broadcast_shapes(x0.shape[:-1], c0.shape[:-1])
    z0 = jnp.concatenate([jnp.broadcast_to(x0, lead + (6,)), jnp.broadcast_to(c0, lead + (2,))], axis=-1)
    batch_shape = _leaf_batch_shape(params, gains, z0)
    return _simulate_jit(
        params, gains, reference, z0, jnp.asarray(dt, dtype=dtype),
        jnp.asarray(divergence_threshold, dtype=dtype),
        None if mode_temperature is None else jnp.asarray(mode_temperature, dtype=dtype),
        n_steps=n_steps, save_every=int(save_every), controller=controller, contact_law=contact_law,
        method=method, sample_every=sample_every, checkpoint=bool(checkpoint), batch_shape=batch_shape,
    )


def _segment_length(n: int) -> int:
    """Largest divisor of n not above sqrt(n): the outer segment length for checkpointing."""
    best = 1
    for s in range(1, int(math.isqrt(n)) + 1):
        if n % s == 0:
            best = s
    return best


@functools.partial(
    jax.jit,
    static_argnames=("n_steps", "save_every", "controller", "contact_law", "method", "sample_every",
                     "checkpoint", "batch_shape"),
)
def _simulate_jit(params, gains, reference, z0, dt, threshold, temperature, *, n_steps, save_every, controller,
                  contact_law, method, sample_every, checkpoint, batch_shape):
    size = math.prod(batch_shape)

    def to_minor(a, trailing=0):
        # (*batch, *trailing) -> (*trailing, size) ; unbatched leaves stay as they are.
        a = jnp.asarray(a)
        if a.ndim == trailing:
            return a
        a = jnp.broadcast_to(a, batch_shape + a.shape[a.ndim - trailing:]).reshape((size,) + a.shape[a.ndim - trailing:])
        return jnp.moveaxis(a, 0, -1)

    p_in = jax.tree_util.tree_map(to_minor, params)
    g_in = Gains(kp=to_minor(gains.kp, 1), ki=to_minor(gains.ki, 1), kd=to_minor(gains.kd, 1), N=to_minor(gains.N))
    z0 = to_minor(z0, 1)
    if batch_shape:
        z0 = jnp.broadcast_to(z0 if z0.ndim == 2 else z0[:, None], (8, size))
    step = INTEGRATORS[method]
    anti_drive = controller == "switched"
    piecewise = bool(reference.piecewise_constant)

    def ref_from(t_k):
        # The reference value acting from t_k on. Piecewise-constant references are held
        # over each step at the step's midpoint value, so a jump on the step grid starts
        # exactly at a step (docs/model.md, "References"); smooth ones are read at t_k.
        return reference(t_k + 0.5 * dt) if piecewise else reference(t_k)

    def control(z, r):
        return controller_output(z, r, p_in, g_in, controller=controller, temperature=temperature)

    def closed_loop(t, z, r_step):
        p, u, dq, dxf, w = control(z, r_step if piecewise else reference(t))
        dx = plant_rhs(z[:6], u, p, p_in, contact_law=contact_law, anti_drive_connected=anti_drive, weights=w)
        return jnp.concatenate([dx, dq[None], dxf[None]])

    def plant_only(t, z, u):
        r3, _, r4 = mesh_deflections(z[0], z[1], z[2], z[3], p_in)
        p = mode_from_deflection(r3, r4)
        w = None if temperature is None else mode_weights(r3, r4, temperature)
        dx = plant_rhs(z[:6], u, p, p_in, contact_law=contact_law, anti_drive_connected=anti_drive, weights=w)
        return jnp.concatenate([dx, jnp.zeros_like(z[6:])])

    def applied_u(carry, k):
        # The voltages acting from step k on (recorded with each saved sample).
        z, u_held, _, _ = carry
        u = control(z, ref_from(k * dt))[1]
        return u if sample_every is None else jnp.where(k % sample_every == 0, u, u_held)

    def one_step(carry, k):
        # r_step = ref_from(t_k) travels in the carry (computed at the end of the previous
        # step): computed here, XLA fuses it into every stage kernel and LLVM no longer
        # vectorises the rows that read the error (benchmarks/_proposed_core.py).
        z, u_held, bad, r_step = carry
        t_k = k * dt
        if sample_every is None:
            z_new = step(lambda t, y: closed_loop(t, y, r_step), t_k, z, dt)
        else:
            is_sample = k % sample_every == 0
            _, u_new, dq, dxf, _ = control(z, r_step)
            u_held = jnp.where(is_sample, u_new, u_held)
            ts = sample_every * dt
            ctrl = jnp.where(is_sample, z[6:] + ts * jnp.stack([dq, dxf]), z[6:])
            z_new = step(lambda t, y: plant_only(t, y, u_held), t_k, z, dt)
            z_new = jnp.concatenate([z_new[:6], ctrl])
        bad_new = bad | jnp.any(~(jnp.abs(z_new) < threshold), axis=0)
        z_new = jnp.where(bad_new, z, z_new)
        return (z_new, u_held, bad_new, ref_from((k + 1) * dt)), None

    step_fn = jax.checkpoint(one_step) if checkpoint else one_step

    def record(carry, k):
        z, _, bad, _ = carry
        r3, _, r4 = mesh_deflections(z[0], z[1], z[2], z[3], p_in)
        mode = mode_from_deflection(r3, r4)
        u = applied_u(carry, k)
        nan = jnp.asarray(jnp.nan, z.dtype)
        return jnp.where(bad, nan, z), mode, jnp.where(bad, nan, u)

    def chunk(carry, j):
        k0 = j * save_every
        out = record(carry, k0)
        carry, _ = jax.lax.scan(step_fn, carry, k0 + jnp.arange(save_every))
        return carry, out

    n_saved = n_steps // save_every
    u0 = jnp.zeros((2,) + z0.shape[1:], z0.dtype)
    carry0 = (z0, u0, jnp.zeros(z0.shape[1:], bool), ref_from(jnp.zeros((), dt.dtype)))
    if checkpoint:
        seg = _segment_length(n_saved)

        @jax.checkpoint
        def segment(carry, js):
            return jax.lax.scan(chunk, carry, js)

        carry, outs = jax.lax.scan(segment, carry0, jnp.arange(n_saved).reshape(n_saved // seg, seg))
        outs = jax.tree_util.tree_map(lambda a: a.reshape((n_saved,) + a.shape[2:]), outs)
    else:
        carry, outs = jax.lax.scan(chunk, carry0, jnp.arange(n_saved))
    last = record(carry, n_steps)
    zs, modes, us = (jnp.concatenate([a, b[None]]) for a, b in zip(outs, last))
    t = jnp.arange(n_saved + 1, dtype=dt.dtype) * (save_every * dt)
    ref = jax.vmap(ref_from)(t)

    def to_major(a):
        # (T, C, size) -> (*batch, T, C); (T, size) -> (*batch, T).
        if not batch_shape:
            return a
        a = jnp.moveaxis(a, -1, 0)
        return a.reshape(batch_shape + a.shape[1:])

    zs, modes, us = to_major(zs), to_major(modes), to_major(us)
    diverged = carry[2].reshape(batch_shape) if batch_shape else carry[2]
    return Trajectory(t=t, x=zs[..., :6], mode=modes, u=us, ref=ref, controller_state=zs[..., 6:], diverged=diverged)
