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
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _devices
from ._control import ANTI_DRIVE_CONTROLLERS, ANTI_WINDUP, CONTROLLERS, controller_output
from ._integrate import INTEGRATORS
from ._modes import mesh_deflections, mode_from_deflection, mode_weights
from ._params import Gains, Params
from ._plant import CONTACT_LAWS, plant_rhs
from ._sensor import Sensor, measure, step_noise
from ._signals import Samples, is_signal, paper_reference, signal_batch_shape, signal_ranks

DEFAULT_DT = 1e-3  # s; see docs/numerics.md for the accuracy this gives
DEFAULT_T_FINAL = 20.0  # s


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["t", "x", "mode", "u", "ref", "controller_state", "diverged"],
    meta_fields=["segment_starts"],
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
        segment_starts: start times [s] of the reference's constant pieces before t_final
            (``reference_segments``; () for a smooth reference), which ``summarize`` takes
            for its step metrics, as ``evaluate`` does; None where they are not known (a
            reference traced inside jit): ``summarize`` then finds them in ``ref``.
            Static (pytree metadata).
    """

    t: jax.Array
    x: jax.Array
    mode: jax.Array
    u: jax.Array
    ref: jax.Array
    controller_state: jax.Array
    diverged: jax.Array
    segment_starts: Optional[tuple[float, ...]] = None

    @property
    def theta1(self) -> jax.Array:
        """(*batch, T) pendulum angle [rad]."""
        return self.x[..., 0]


# The rank of each Gains leaf's own axes (kp, ki, kd: one per mode).
_GAIN_RANKS = Gains(kp=1, ki=1, kd=1, N=0, Tt=0, B_hat=0, preload=0, k_bi=0)


def _leaf_batch_shape(params: Params, gains: Gains, x0, disturbance=None, sensor=None) -> tuple[int, ...]:
    shapes = [np.shape(v) for v in jax.tree_util.tree_leaves(params)]
    shapes += [np.shape(v)[: np.ndim(v) - r] for v, r in zip(jax.tree_util.tree_leaves(gains),
                                                            jax.tree_util.tree_leaves(_GAIN_RANKS))]
    shapes.append(np.shape(x0)[:-1])
    if disturbance is not None:
        shapes.append(signal_batch_shape(disturbance))
    if sensor is not None:
        shapes.append(sensor.batch_shape())
    try:
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError as err:
        raise ValueError(f"batch shapes of params, gains, x0, disturbance and sensor do not broadcast: {err}") from None


def _lists_as_arrays(params, gains):
    """``params`` and ``gains`` with fields given as Python lists or tuples made arrays (a
    list would be a pytree node, not a leaf), in the dtype of the other parameters."""
    def lists(obj):  # obj is a Params or a Gains (prepare checked, _check_types)
        return tuple(f.name for f in dataclasses.fields(obj) if isinstance(getattr(obj, f.name), (list, tuple)))

    lp, lg = lists(params), lists(gains)
    if not (lp or lg):
        return params, gains
    rest = [getattr(params, f.name) for f in dataclasses.fields(params) if f.name not in lp]
    dtype = jnp.result_type(*rest) if rest else jnp.result_type(float)
    as_arrays = lambda obj, names: dataclasses.replace(obj, **{k: np.asarray(getattr(obj, k), dtype) for k in names})
    return (as_arrays(params, lp) if lp else params), (as_arrays(gains, lg) if lg else gains)


def _any_set(*values, ignore_nan=False, traced=True) -> bool:
    """Whether any of the (possibly batched) values is nonzero (NaN-free when asked), or
    traced (``traced``: what a traced value counts as)."""
    for v in values:
        if isinstance(v, jax.core.Tracer):
            if traced:
                return True
            continue
        a = np.asarray(v, dtype=float)
        if ignore_nan:
            if (~np.isnan(a)).any():
                return True
        elif (a != 0).any():
            return True
    return False


FRICTION_FIELDS = ("b1", "bp", "Tc1", "Tcp")
"""The ``Params`` fields whose nonzero values switch friction on in the loop."""


def static_features(params, gains, traced=True) -> tuple[bool, bool]:
    """``(friction, b_hat)``: whether the loop needs friction and the controller's own
    backlash estimate for these params and gains (``traced``: what traced values count as;
    by default True: they may).

    A caller that traces values it has seen concretely (a sweep's chunk function, a tuning
    loss) computes these on the concrete values and passes them as ``_features``: otherwise
    the traced program computes friction torques of zero and a second mode estimate, which
    cost the forward run 1.3-1.6x (measured, 2-core AMD EPYC, float64, 2 s: 102 against
    161 ms at 4096 runs, 8.7 against 11.3 ms at 256; the same bits).
    """
    return _friction_set(params, traced), _any_set(gains.B_hat, ignore_nan=True, traced=traced)


def _friction_set(params, traced=True) -> bool:
    return _any_set(*(getattr(params, f) for f in FRICTION_FIELDS), traced=traced)


def _known_features(features, params, gains) -> tuple[bool, bool]:
    """``static_features`` where the values are traced, the switches ``features`` (those of
    the concrete values behind them) turn off: an off switch that concrete values here need
    is a caller's error."""
    known = tuple(bool(f) for f in features)
    names = ("friction (b1, bp, Tc1, Tcp)", "the controller's backlash estimate (B_hat)")
    for name, on, needed in zip(names, known, static_features(params, gains, traced=False)):
        if needed and not on:
            raise ValueError(f"{name} was left out of this run, decided on other values (the plants a tuning loss "
                             "was built with, a sweep's table), but these params and gains set it: build the loss "
                             "on plants that have it")
    return tuple(may and on for may, on in zip(static_features(params, gains), known))


def _check_samples(name, signal, n_steps, dt):
    if isinstance(signal, Samples):
        if np.shape(signal.values)[-1] != n_steps:
            raise ValueError(
                f"{name} samples: need one value per integration step ({n_steps}), got {np.shape(signal.values)[-1]}"
            )
        if not isinstance(signal.dt, jax.core.Tracer) and np.any(np.abs(np.asarray(signal.dt, float) - dt) > 1e-12 * dt):
            raise ValueError(f"{name} samples were given on dt = {signal.dt} s, simulate uses dt = {dt} s")


def _check_types(params, gains) -> None:
    """Params and Gains, or a ValueError that says how to build them (a dict is common);
    prepare calls it first, so everything after it may read their fields."""
    for name, value, cls in (("params", params, Params), ("gains", gains, Gains)):
        if not isinstance(value, cls):
            hint = f" (jaxsim.{cls.__name__}.from_dict builds one from a dict)" if isinstance(value, dict) \
                and cls is Params else ""
            raise ValueError(f"{name} must be a jaxsim.{cls.__name__}, got {type(value).__name__}{hint}")


def _validate(params, gains, reference, t_final, dt, controller, contact_law, method, save_every,
              controller_period, x0, divergence_threshold, mode_temperature=None, anti_windup="clamp",
              disturbance=None, sensor=None):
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
        try:
            ts = float(controller_period)
        except (TypeError, ValueError, jax.errors.ConcretizationTypeError):
            ts = math.nan
        if not (math.isfinite(ts) and ts > 0):
            raise ValueError(f"controller_period must be a finite number > 0 [s] or None, got {controller_period!r}")
        sample_every = round(ts / dt)
        if sample_every < 1 or abs(sample_every * dt - ts) > 1e-9 * ts:
            raise ValueError(f"controller_period = {ts} s must be a whole number (>= 1) of steps dt = {dt} s")
    if not is_signal(reference):
        raise ValueError("reference must be a jaxsim reference (paper_reference, step, steps, square_wave, sine, samples)")
    _check_samples("reference", reference, n_steps, dt)
    shared = signal_batch_shape(reference)
    if shared:
        raise ValueError(f"reference: one reference drives every run of a call, so its values take no batch axis "
                         f"(got batch shape {shared}); run each reference in a call of its own")
    if disturbance is not None:
        if not is_signal(disturbance):
            raise ValueError("disturbance must be a jaxsim signal [N m] (step, steps, square_wave, sine, samples, "
                             f"random_disturbance) or None, got {type(disturbance).__name__}")
        _check_samples("disturbance", disturbance, n_steps, dt)
        for leaf in jax.tree_util.tree_leaves(disturbance):
            if not isinstance(leaf, jax.core.Tracer) and not np.isfinite(np.asarray(leaf, float)).all():
                raise ValueError("disturbance contains NaN or inf")
    if sensor is not None:
        if not isinstance(sensor, Sensor):
            raise ValueError(f"sensor must be a jaxsim.Sensor or None, got {type(sensor).__name__}")
        sensor.validate()
    if anti_windup not in ANTI_WINDUP:
        raise ValueError(f"anti_windup must be one of {ANTI_WINDUP}, got {anti_windup!r}")
    if mode_temperature is not None and not (isinstance(mode_temperature, jax.core.Tracer) or float(mode_temperature) > 0):
        raise ValueError(f"mode_temperature must be > 0 [rad] or None, got {mode_temperature!r}")
    if not isinstance(divergence_threshold, jax.core.Tracer):
        try:
            threshold = float(divergence_threshold)
        except (TypeError, ValueError):
            threshold = math.nan
        if not threshold > 0:
            raise ValueError(f"divergence_threshold must be a number > 0 (inf: never), got {divergence_threshold!r}")
    params.validate()
    gains.validate()
    if x0 is not None:
        if np.shape(x0)[-1:] != (6,):
            raise ValueError(f"x0 must have shape (..., 6) [theta1, omega1, theta_p, omega_p, i_d, i_a], got {np.shape(x0)}")
        if not isinstance(x0, jax.core.Tracer):
            a = np.asarray(x0, dtype=float)
            if not np.isfinite(a).all():
                raise ValueError("x0 contains NaN or inf")
            if controller not in ANTI_DRIVE_CONTROLLERS and np.any(a[..., 5] != 0):
                raise ValueError(f"x0: the {controller} controller leaves the anti-drive open-circuit, so i_a "
                                 "(x0[..., 5]) must be 0")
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
    devices: Optional[Any] = None,
    lane_block: Optional[int] = None,
    disturbance: Any = None,
    sensor: Optional[Sensor] = None,
    anti_windup: str = "clamp",
    _drive_only: Any = None,
    _features: Optional[tuple] = None,
) -> Trajectory:
    """Simulate the closed loop: hybrid plant + switched (or drive-only) PID.

    Args:
        params: ``Params``; leaves () or (*batch).
        gains: ``Gains``; kp, ki, kd of shape (*batch, 3), N () or (*batch).
        reference: a jaxsim reference (default ``paper_reference()``: 1 rad, then 0 rad
            from t = 10 s).
        t_final: horizon [s]; a whole number of steps.
        dt: fixed integration step [s] (default 1e-3 s).
        controller: ``"switched"`` (drive / anti-drive, Algorithm 2), ``"drive_only"``,
            ``"preload"`` (the anti-drive holds ``gains.preload`` against the drive) or
            ``"backlash_inverse"`` (the drive jumps the estimated gap); see ``jaxsim._control``.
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
        devices: the JAX devices a batch is sharded over (default: all local devices of
            the default backend; on a CPU jaxsim makes one per core at import, see
            ``jaxsim._devices``). ``jax.devices()[:1]`` keeps a run on one device.
        lane_block: lanes per block within a device: each device runs its share of the
            batch in blocks of this many lanes, one after the other, so that the working
            set stays in cache (default: 1024 for float64, 2048 for float32 on a CPU;
            unblocked on an accelerator); 0 for no blocks. A multiple of 16. Sharding and
            blocking leave every run's numbers bit-identical.
        disturbance: load torque on the pendulum shaft [N m], any jaxsim signal (``step``,
            ``steps``, ``square_wave``, ``sine``, ``samples``, ``random_disturbance``),
            whose leaves may carry batch axes; default none. Positive torque pushes
            theta1 up (the sense of gravity's torque for theta1 > 0).
        sensor: ``jaxsim.Sensor`` (noise and encoder quantisation of the angles the
            controller sees; leaves batchable); default: the controller sees the state.
        anti_windup: ``"clamp"`` (default: the integral stops while the drive saturates
            outward) or ``"back_calculation"`` (the integral is driven back by the
            saturation excess over ``gains.Tt``; continuous, so gradients through the
            limit are right); see ``jaxsim._control.integrator_rate``.
        _drive_only: internal (sweeps): a boolean scalar, possibly traced, with
            ``controller="switched"``; True runs the drive-only controller in the switched
            controller's compiled program, so that one compile serves both (the same
            operations; equal to rounding, since XLA may contract a multiply-add
            differently in another program).
        _features: internal (sweeps, tuning losses): ``static_features`` of the concrete
            values behind traced params and gains, so that a traced call skips what they
            leave off.

    Friction is included when any of the ``Params`` friction fields is nonzero (or
    traced); with all of them 0 (the preset) the loop skips it.

    Returns:
        ``Trajectory`` with T = n_steps / save_every + 1 samples.

    Raises:
        ValueError: on invalid values (naming the field), before any tracing.

    To reduce each run to its metrics without storing the trajectory, use
    ``jaxsim.evaluate`` with the same options.
    """
    setup = prepare(params, gains, reference, t_final=t_final, dt=dt, controller=controller, x0=x0,
                    controller_state0=controller_state0, method=method, save_every=save_every,
                    contact_law=contact_law, controller_period=controller_period, checkpoint=checkpoint,
                    divergence_threshold=divergence_threshold, mode_temperature=mode_temperature,
                    devices=devices, lane_block=lane_block, disturbance=disturbance, sensor=sensor,
                    anti_windup=anti_windup, _drive_only=_drive_only, _features=_features)
    traj = run(setup, TrajectoryObserver(buffered=not checkpoint))
    return dataclasses.replace(traj, segment_starts=_known_segments(reference, setup.t_final))


def _known_segments(reference, t_final: float) -> Optional[tuple[float, ...]]:
    """``reference_segments`` of a concrete reference (None: the paper's); None for a traced one."""
    from ._summary import reference_segments

    try:
        if reference is None:
            with jax.ensure_compile_time_eval():  # concrete even where simulate is traced
                reference = paper_reference()
        return reference_segments(reference, t_final)
    except (ValueError, jax.errors.ConcretizationTypeError):
        return None


@dataclasses.dataclass(frozen=True)
class Setup:
    """Validated, canonical inputs of one closed-loop computation (``prepare``'s result).

    Attributes:
        arrays: ``(params, gains, reference, z0, dt, threshold, temperature, disturbance,
            sensor, drive_only)``, one dtype (the sensor's seed uint32, drive_only bool;
            absent options None).
        static: hashable options that fix the compiled program (step counts, names).
        batch_shape: the broadcast batch shape of the leaves.
        t_final: horizon [s] (a Python float).
        dt: step [s] (a Python float).
        dtype: the floating dtype of the computation.
    """

    arrays: tuple
    static: tuple
    batch_shape: tuple
    t_final: float
    dt: float
    dtype: Any

    @property
    def options(self) -> dict:
        return dict(self.static)


def prepare(params, gains, reference=None, *, t_final=DEFAULT_T_FINAL, dt=DEFAULT_DT, controller="switched",
            x0=None, controller_state0=None, method="rk4", save_every=1, contact_law="linear",
            controller_period=None, checkpoint=False, divergence_threshold=1e6, mode_temperature=None,
            devices=None, lane_block=None, disturbance=None, sensor=None, anti_windup="clamp",
            _drive_only=None, _features=None) -> Setup:
    """Validate ``simulate``'s arguments (before any tracing) and canonicalise them."""
    if _drive_only is not None:
        if controller != "switched" or mode_temperature is not None:
            raise ValueError("_drive_only runs the drive-only controller inside the switched one: it needs "
                             "controller='switched' and the hard mode switch (mode_temperature=None)")
        if np.shape(_drive_only) != ():
            raise ValueError(f"_drive_only must be a boolean scalar, got shape {np.shape(_drive_only)}")
    _check_types(params, gains)
    params, gains = _lists_as_arrays(params, gains)
    kind = np.dtype(jnp.result_type(*jax.tree_util.tree_leaves(params)))
    if not jnp.issubdtype(kind, jnp.floating):
        raise ValueError(f"params must hold floating-point values (float32 or float64), got {kind}: "
                         "e.g. Params.default(dtype='float32')")
    reference = paper_reference(dtype=jnp.result_type(params.m)) if reference is None else reference
    dt, n_steps, sample_every = _validate(
        params, gains, reference, t_final, dt, controller, contact_law, method, save_every,
        controller_period, x0, divergence_threshold, mode_temperature, anti_windup, disturbance, sensor,
    )
    # Static switches, decided on the concrete values: features that are off everywhere
    # cost nothing in the compiled loop (and leave the preset's numbers bit for bit).
    if _features is None:
        friction, uses_b_hat = static_features(params, gains)
    else:
        friction, uses_b_hat = _known_features(_features, params, gains)
    noisy, quantised = sensor.flags() if sensor is not None else (False, False)
    # The controller estimates its mode itself when it measures through a sensor or
    # assumes its own backlash; otherwise its mode is the plant's, computed once.
    estimates = sensor is not None or uses_b_hat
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
    elif not isinstance(controller_state0, jax.core.Tracer) and not np.isfinite(
            np.asarray(controller_state0, dtype=float)).all():
        raise ValueError("controller_state0 contains NaN or inf")
    x0 = jnp.asarray(x0, dtype)
    c0 = jnp.asarray(controller_state0, dtype)
    lead = np.broadcast_shapes(x0.shape[:-1], c0.shape[:-1])
    z0 = jnp.concatenate([jnp.broadcast_to(x0, lead + (6,)), jnp.broadcast_to(c0, lead + (2,))], axis=-1)
    if disturbance is not None:
        disturbance = jax.tree_util.tree_map(canon, disturbance)
    if sensor is not None:
        sensor = sensor.canonical(dtype)
    batch_shape = _leaf_batch_shape(params, gains, z0, disturbance, sensor)
    if 0 in batch_shape:
        raise ValueError(f"the batch is empty (batch shape {tuple(batch_shape)}): a leaf of params, gains, x0, "
                         "disturbance or sensor has a zero-length batch axis")
    arrays = (params, gains, reference, z0, jnp.asarray(dt, dtype=dtype), jnp.asarray(divergence_threshold, dtype=dtype),
              None if mode_temperature is None else jnp.asarray(mode_temperature, dtype=dtype), disturbance, sensor,
              None if _drive_only is None else jnp.asarray(_drive_only, dtype=bool))
    devices = _devices.local_devices(devices)
    if lane_block is None:
        lane_block = _devices.default_lane_block(devices, np.dtype(dtype).itemsize)
    elif not (isinstance(lane_block, (int, np.integer)) and lane_block >= 0 and lane_block % _devices.LANES == 0):
        raise ValueError(f"lane_block must be 0 (no blocks) or a positive multiple of {_devices.LANES} lanes, "
                         f"got {lane_block!r}")
    static = (("n_steps", n_steps), ("save_every", int(save_every)), ("controller", controller),
              ("contact_law", contact_law), ("method", method), ("sample_every", sample_every),
              ("checkpoint", bool(checkpoint)), ("devices", devices), ("lane_block", int(lane_block or 0) or None),
              ("anti_windup", anti_windup), ("friction", friction), ("estimates", estimates), ("noisy", noisy),
              ("quantised", quantised))
    return Setup(arrays, static, tuple(batch_shape), float(t_final), float(dt), np.dtype(dtype))


def run(setup: Setup, observer) -> Any:
    """Run the closed loop of ``setup`` under one jit, reporting every saved sample to ``observer``."""
    return _run_jit(*setup.arrays, observer=observer, batch_shape=setup.batch_shape, **setup.options)


def _segment_length(n: int) -> int:
    """Largest divisor of n not above sqrt(n): the outer segment length for checkpointing."""
    best = 1
    for s in range(1, int(math.isqrt(n)) + 1):
        if n % s == 0:
            best = s
    return best


class Sample(NamedTuple):
    """What an observer sees of a block of B saved samples (batch on the minor axis).

    Attributes:
        j: (B,) sample indices, t = j * save_every * dt.
        t: (B,) sample times [s].
        z: (B, 8, size) closed-loop state [x (6), q, xf]; a diverged run's state is frozen at
            its last finite value (the trajectory reports NaN there, the metrics are masked:
            finite values keep gradients of the other runs free of NaN).
        mode: (B, size) contact mode p at z (hard, Algorithm 1).
        u: (B, 2, size) voltages acting from t on [V] (after saturation).
        bad: (B, size) the run has diverged (at or before this sample).
        ref: (B,) the reference acting from t on [rad].
    """

    j: jax.Array
    t: jax.Array
    z: jax.Array
    mode: jax.Array
    u: jax.Array
    bad: jax.Array
    ref: jax.Array


@dataclasses.dataclass(frozen=True)
class TrajectoryObserver:
    """Stores every saved sample: the observer of ``simulate``.

    Two layouts, the same numbers:

    * ``buffered`` (default): blocks of samples are transposed while they are in cache
      and written into batch-major output buffers carried by the loop, so the trajectory
      never exists in the scan's time-major layout. Measured (batch 1024, 20 s,
      save_every=1, float64): 2.2x the final-state-only run, against 5-7x for stacking
      time-major and transposing at the end (XLA's CPU transpose of (T, C, batch) to
      (batch, T, C) alone took 2.7 s of the 4.4-6.3 s).
    * ``stacked``: the scan stacks each sample, one transpose at the end. Used with
      ``checkpoint=True``, whose rematerialised segments must not carry the buffers.
    """

    buffered: bool = True

    def block_length(self, n_saved: int) -> int:
        # Blocks of up to 32 samples (a divisor of n_saved): 32 x 10 words x 1024 lanes of
        # float64 is 2.6 MB, the order of the L2 cache.
        return max(d for d in range(1, min(32, n_saved) + 1) if n_saved % d == 0)

    def init(self, z0, n_saved, ref_at, time_at):
        if not self.buffered:
            return ()
        size = z0.shape[1:]
        return (jnp.zeros(size + (n_saved, 6), z0.dtype), jnp.zeros(size + (n_saved, 2), z0.dtype),
                jnp.zeros(size + (n_saved, 2), z0.dtype), jnp.zeros(size + (n_saved,), jnp.int32))

    @staticmethod
    def _masked(sample: Sample):
        # A diverged run reads NaN from its divergence on.
        nan = jnp.asarray(jnp.nan, sample.z.dtype)
        bad = sample.bad[:, None]
        return jnp.where(bad, nan, sample.z), sample.mode, jnp.where(bad, nan, sample.u)

    def block(self, state, samples: Sample, after: Sample):
        outs = self._masked(samples)
        if not self.buffered:
            return state, outs
        # The block's samples and the one after it, (block + 1, ...), batch moved first.
        z, mode, u = (jnp.concatenate([a, b]) for a, b in zip(outs, self._masked(after)))
        j0 = samples.j[0]
        lead = (0,) * (z.ndim - 2)
        minor = lambda a: jnp.moveaxis(a, (0, 1), (-2, -1)) if a.ndim > 2 else a  # (*size, block + 1, C)
        xs, cs, us, ms = state
        state = (jax.lax.dynamic_update_slice(xs, minor(z[:, :6]), lead + (j0, 0)),
                 jax.lax.dynamic_update_slice(cs, minor(z[:, 6:]), lead + (j0, 0)),
                 jax.lax.dynamic_update_slice(us, minor(u), lead + (j0, 0)),
                 jax.lax.dynamic_update_slice(ms, jnp.moveaxis(mode, 0, -1), lead + (j0,)))
        return state, None

    def finish(self, state, stacked, last: Sample, n_samples):
        """The lanes' trajectories, lanes first: x (lanes, T, 6), c, u, mode, diverged."""
        if self.buffered:
            # The last block wrote the last sample (its "after" sample) in place: a write here,
            # outside the loop, would copy the whole buffer.
            xs, cs, us, ms = state
        else:
            zs, ms, us = (jnp.concatenate([a, b]) for a, b in zip(stacked, self._masked(last)))
            if zs.ndim == 3:  # (T, C, lanes) -> (lanes, T, C); (T, lanes) -> (lanes, T)
                zs, us, ms = jnp.moveaxis(zs, -1, 0), jnp.moveaxis(us, -1, 0), jnp.moveaxis(ms, -1, 0)
            xs, cs = zs[..., :6], zs[..., 6:]
        return dict(x=xs, c=cs, u=us, mode=ms, diverged=last.bad[0])

    def assemble(self, lanes, t, ref, batch_shape):
        """The ``Trajectory``: lanes back to the batch shape (a free reshape)."""
        shape = lambda a, trailing: a.reshape(batch_shape + a.shape[a.ndim - trailing:])
        if batch_shape:
            lanes = dict(x=shape(lanes["x"], 2), c=shape(lanes["c"], 2), u=shape(lanes["u"], 2),
                         mode=shape(lanes["mode"], 1), diverged=shape(lanes["diverged"], 0))
        return Trajectory(t=t, x=lanes["x"], mode=lanes["mode"], u=lanes["u"], ref=ref,
                          controller_state=lanes["c"], diverged=lanes["diverged"])


@functools.partial(
    jax.jit,
    static_argnames=("n_steps", "save_every", "controller", "contact_law", "method", "sample_every",
                     "checkpoint", "batch_shape", "observer", "devices", "lane_block", "anti_windup", "friction",
                     "estimates", "noisy", "quantised"),
)
def _run_jit(params, gains, reference, z0, dt, threshold, temperature, disturbance, sensor, drive_only, *, n_steps,
             save_every, controller, contact_law, method, sample_every, checkpoint, batch_shape, observer, devices,
             lane_block, anti_windup, friction, estimates, noisy, quantised):
    size = math.prod(batch_shape)
    n_saved = n_steps // save_every
    t = jnp.arange(n_saved + 1, dtype=dt.dtype) * (save_every * dt)
    piecewise = bool(reference.piecewise_constant)
    # The reference acting from each saved sample on (see _loop's ref_from).
    ref = jax.vmap(lambda tk: reference(tk + 0.5 * dt) if piecewise else reference(tk))(t)
    static = dict(n_steps=n_steps, save_every=save_every, controller=controller, contact_law=contact_law,
                  method=method, sample_every=sample_every, checkpoint=checkpoint, observer=observer,
                  anti_windup=anti_windup, friction=friction, estimates=estimates, noisy=noisy, quantised=quantised)
    loop = functools.partial(_loop, reference=reference, dt=dt, threshold=threshold, temperature=temperature,
                             drive_only=drive_only, **static)

    def to_minor(a, trailing=0):
        # (*batch, *trailing) -> (*trailing, size) ; unbatched leaves stay as they are.
        a = jnp.asarray(a)
        if a.ndim == trailing:
            return a
        a = jnp.broadcast_to(a, batch_shape + a.shape[a.ndim - trailing:]).reshape((size,) + a.shape[a.ndim - trailing:])
        return jnp.moveaxis(a, 0, -1)

    # Each input with the rank of its leaves' own axes: what lies in front is batch.
    ranks = (jax.tree_util.tree_map(lambda _: 0, params), _GAIN_RANKS, 1,
             None if disturbance is None else signal_ranks(disturbance),
             None if sensor is None else jax.tree_util.tree_map(lambda _: 0, sensor))
    inputs = (params, gains, z0, disturbance, sensor)
    p_in, g_in, z0, d_in, s_in = jax.tree_util.tree_map(to_minor, inputs, ranks)
    if not batch_shape:
        return observer.assemble(loop(p_in, g_in, z0, d_in, s_in), t, ref, batch_shape)
    z0 = jnp.broadcast_to(z0 if z0.ndim == 2 else z0[:, None], (8, size))
    shards, blocks, per_block = _devices.layout(size, len(devices), lane_block)
    padded = shards * blocks * per_block
    # Which leaves carry the lanes (last axis), and which are shared by every lane.
    lanes = (p_in, g_in, z0, d_in, s_in)
    batched = jax.tree_util.tree_map(lambda a, ndim0: a.ndim > ndim0, lanes, ranks)
    leaves, treedef = jax.tree_util.tree_flatten(lanes)
    flags = jax.tree_util.tree_leaves(batched)
    # Pad with copies of the last lane: the padding repeats a real run and is dropped.
    pad = lambda a: jnp.concatenate([a, jnp.repeat(a[..., -1:], padded - size, axis=-1)], axis=-1)
    leaves = [pad(a) if f and padded > size else a for a, f in zip(leaves, flags)]

    def run_lanes(*leaves_local):
        """One device's share: its lanes in blocks, one after the other."""
        def one_block(block_leaves):
            it = iter(block_leaves)
            full = [next(it) if f else a for a, f in zip(leaves_local, flags)]
            return loop(*jax.tree_util.tree_unflatten(treedef, full))

        moving = [a for a, f in zip(leaves_local, flags) if f]
        if blocks == 1:
            return one_block(moving)
        # (..., blocks * per_block) -> (blocks, ..., per_block): lax.map runs the blocks in turn.
        split = [jnp.moveaxis(a.reshape(a.shape[:-1] + (blocks, per_block)), -2, 0) for a in moving]
        out = jax.lax.map(one_block, split)
        return jax.tree_util.tree_map(lambda o: o.reshape((blocks * o.shape[1],) + o.shape[2:]), out)

    if shards == 1:
        out = run_lanes(*leaves)
    else:
        from jax.sharding import Mesh, PartitionSpec as P

        mesh = Mesh(np.asarray(devices[:shards]), ("lanes",))
        specs = tuple(P(*([None] * (a.ndim - 1)), "lanes") if f else P() for a, f in zip(leaves, flags))
        # Each device simulates its lanes on its own: no collective; check_vma is off
        # because the loop's carries are created inside the shard.
        out = jax.shard_map(run_lanes, mesh=mesh, in_specs=specs, out_specs=P("lanes"), check_vma=False)(*leaves)
    out = jax.tree_util.tree_map(lambda o: o[:size], out)
    return observer.assemble(out, t, ref, batch_shape)


def _signal_at(signal, t):
    """A signal's value at t for its lanes: leaves with lanes on their last axis (one more
    than their own rank) are read lane by lane, shared leaves once."""
    ranks = signal_ranks(signal)
    axes = jax.tree_util.tree_map(lambda a, r: -1 if a.ndim > r else None, signal, ranks)
    if all(a is None for a in jax.tree_util.tree_leaves(axes, is_leaf=lambda x: x is None)):
        return signal(t)
    return jax.vmap(lambda sig: sig(t), in_axes=(axes,), out_axes=-1)(signal)


def control_law(z, r, p_in, g_in, *, measured, controller, temperature, anti_windup, estimates, drive_only,
                weights=None):
    """The controller at the closed-loop state z: ``(mode, voltages (2, ...), dq, dxf, weights)``.

    ``_control.controller_output`` with the sweeps' drive-only flag applied (``drive_only``,
    a boolean scalar or None: V_a = 0 where set); ``weights`` as ``controller_output``'s.
    """
    p, u, dq, dxf, w = controller_output(z, r, p_in, g_in, controller=controller, temperature=temperature,
                                         anti_windup=anti_windup, measured=measured, estimates=estimates,
                                         weights=weights)
    if drive_only is not None:
        u = jnp.stack([u[0], jnp.where(drive_only, jnp.zeros_like(u[1]), u[1])])
    return p, u, dq, dxf, w


def mesh_mode(z, p_in, temperature):
    """The plant's contact mode at z and its smoothed weights (None for the hard switch)."""
    r3, _, r4 = mesh_deflections(z[0], z[1], z[2], z[3], p_in)
    return mode_from_deflection(r3, r4), None if temperature is None else mode_weights(r3, r4, temperature)


def plant_field(z, u, p, w, d, p_in, *, contact_law, anti_drive, friction, drive_only):
    """The plant's dx/dt (6, ...) under voltages u, with the drive-only flag's open anti-drive (d i_a = 0)."""
    dx = plant_rhs(z[:6], u, p, p_in, contact_law=contact_law, anti_drive_connected=anti_drive, weights=w,
                   friction=friction, disturbance=d)
    if drive_only is not None:
        dx = jnp.concatenate([dx[:5], jnp.where(drive_only, jnp.zeros_like(dx[5:]), dx[5:])])
    return dx


def closed_loop_field(z, r, disturbance, p_in, g_in, *, measured, controller, contact_law, temperature, anti_windup,
                      friction, estimates, drive_only):
    """(dz/dt (8, ...), (mode, applied voltages)) of the continuous closed loop at z: the one field
    that ``simulate``'s loop and ``jaxsim._adjoint`` integrate.

    Args:
        r: the reference acting [rad]; disturbance: a callable giving the load torque
            [N m] (or None), called after the controller as the loop always has.
        measured: the angles the controller sees (None: the plant's own).
        The other options as ``simulate``'s (``drive_only``: its ``_drive_only`` flag).
    """
    p, u, dq, dxf, w = control_law(z, r, p_in, g_in, measured=measured, controller=controller,
                                   temperature=temperature, anti_windup=anti_windup, estimates=estimates,
                                   drive_only=drive_only)
    if estimates:  # the plant's own mode: the controller's is its estimate
        p, w = mesh_mode(z, p_in, temperature)
    dx = plant_field(z, u, p, w, disturbance(), p_in, contact_law=contact_law,
                     anti_drive=controller in ANTI_DRIVE_CONTROLLERS, friction=friction, drive_only=drive_only)
    return jnp.concatenate([dx, dq[None], dxf[None]]), (p, u)


def _loop(p_in, g_in, z0, d_in, s_in, *, reference, dt, threshold, temperature, drive_only, n_steps, save_every,
          controller, contact_law, method, sample_every, checkpoint, observer, anti_windup, friction, estimates, noisy,
          quantised):
    """The closed loop for one block of lanes (z0 (8, lanes) or (8,)): the observer's lane outputs."""
    step = INTEGRATORS[method]
    anti_drive = controller in ANTI_DRIVE_CONTROLLERS
    piecewise = bool(reference.piecewise_constant)
    d_piecewise = d_in is not None and bool(d_in.piecewise_constant)

    def ref_from(t_k):
        # The reference value acting from t_k on. Piecewise-constant references are held
        # over each step at the step's midpoint value, so a jump on the step grid starts
        # exactly at a step (docs/model.md, "References"); smooth ones are read at t_k.
        return reference(t_k + 0.5 * dt) if piecewise else reference(t_k)

    def disturbance_at(t, d_step):
        # The same rule for a disturbance: a staircase held at its step-midpoint value.
        if d_in is None:
            return None
        return d_step if d_piecewise else _signal_at(d_in, t)

    if drive_only is not None:
        # The drive-only controller inside the switched one (``simulate``'s _drive_only):
        # mode 2 takes mode 0's gains and the anti-drive is open-circuit (V_a = 0,
        # d i_a = 0): the operations of controller="drive_only" on the same values.
        def remap(a):
            zero = jnp.zeros_like(a[1])
            return jnp.stack([a[0], jnp.where(drive_only, zero, a[1]), jnp.where(drive_only, a[0], a[2])])

        g_in = dataclasses.replace(g_in, kp=remap(g_in.kp), ki=remap(g_in.ki), kd=remap(g_in.kd))

    if getattr(observer, "adjoint", False):
        # evaluate(gradient="adjoint"): the loop with a hand-written backward pass (_adjoint).
        return observer.run(p_in, g_in, z0, d_in, reference=reference, dt=dt, threshold=threshold,
                            drive_only=drive_only, n_steps=n_steps, save_every=save_every, controller=controller,
                            anti_windup=anti_windup, friction=friction, estimates=estimates)

    def noise_at(k):
        # The sensor's standard normal draws of step(s) k, (2, [B,] lanes); None if noiseless.
        return step_noise(s_in.seed, k, z0.dtype) if noisy else None

    field = dict(controller=controller, contact_law=contact_law, temperature=temperature, anti_windup=anti_windup,
                 friction=friction, estimates=estimates, drive_only=drive_only)

    def measured_at(z, noise):
        return None if s_in is None else measure(z[0], z[2], s_in, noise, noisy=noisy, quantised=quantised)

    def control(z, r, noise=None):
        return control_law(z, r, p_in, g_in, measured=measured_at(z, noise), controller=controller,
                           temperature=temperature, anti_windup=anti_windup, estimates=estimates,
                           drive_only=drive_only)

    def plant_mode(z):
        return mesh_mode(z, p_in, temperature)

    def plant(z, u, p, w, d):
        return plant_field(z, u, p, w, d, p_in, contact_law=contact_law, anti_drive=anti_drive, friction=friction,
                           drive_only=drive_only)

    def closed_loop(t, z, r_step, d_step, noise):
        """(dz/dt, (mode, applied voltages)) of the continuous closed loop at (t, z)."""
        return closed_loop_field(z, r_step if piecewise else reference(t), lambda: disturbance_at(t, d_step), p_in,
                                 g_in, measured=measured_at(z, noise), **field)

    def plant_only(t, z, u, d_step):
        """(dz/dt, mode) with the voltages u held (sampled controller)."""
        p, w = plant_mode(z)
        dx = plant(z, u, p, w, disturbance_at(t, d_step))
        return jnp.concatenate([dx, jnp.zeros_like(z[6:])]), p

    def one_step(carry, k):
        """Step k -> k + 1 of the closed loop."""
        # r_step = ref_from(t_k) travels in the carry (computed at the end of the previous
        # step): computed here, XLA fuses it into every stage kernel and LLVM no longer
        # vectorises the rows that read the error (benchmarks/results/proposed_core.diff).
        z, u_held, bad, r_step = carry
        t_k = k * dt
        d_step = _signal_at(d_in, t_k + 0.5 * dt) if d_piecewise else None
        noise = noise_at(k)
        if sample_every is None:
            # Jitted so that the integrator's stages trace and lower the field once, not
            # once per stage; XLA inlines the calls (the same bits). Measured (2-core AMD
            # EPYC, 1024 x 20 s, alternating): tracing and lowering the final-state program
            # 0.28-0.38 s instead of 0.45-0.60 s, evaluate's 0.47-0.79 s instead of 0.72-0.87 s.
            field_at = jax.jit(lambda t, y: closed_loop(t, y, r_step, d_step, noise)[0])
            z_new = step(field_at, t_k, z, dt)
        else:
            is_sample = k % sample_every == 0
            _, u_new, dq, dxf, _ = control(z, r_step, noise)
            u_held = jnp.where(is_sample, u_new, u_held)
            ts = sample_every * dt
            ctrl = jnp.where(is_sample, z[6:] + ts * jnp.stack([dq, dxf]), z[6:])
            z_new = step(lambda t, y: plant_only(t, y, u_held, d_step)[0], t_k, z, dt)
            z_new = jnp.concatenate([z_new[:6], ctrl])
        bad_new = bad | jnp.any(~(jnp.abs(z_new) < threshold), axis=0)
        z_new = jnp.where(bad_new, z, z_new)
        return z_new, u_held, bad_new, ref_from((k + 1) * dt)

    step_fn = jax.checkpoint(one_step) if checkpoint else one_step

    def expand(records, j):
        """The saved samples j (B,) from their step-start carries: mode and voltages.

        Recomputed here for a whole block at once, vectorised over (B, batch), rather than
        taken out of each step's first stage: a step whose intermediate results leave it
        splits into several times more CPU kernels (measured: 55 per step against 12).
        """
        z, u_held, bad, r = records  # (B, 8, *size), (B, 2, *size), (B, *size), (B,)
        lanes = (1,) * (z.ndim - 2)
        zt = jnp.moveaxis(z, 1, 0)  # (8, B, *size): elementwise functions broadcast over B
        r_b = r.reshape(r.shape + lanes)
        k = j * save_every
        noise = None
        if noisy:  # (2, B, *seed lanes): a seed shared by every lane broadcasts over them
            noise = noise_at(k)
            noise = noise.reshape(noise.shape + (1,) * (zt.ndim - noise.ndim))
        p, u, _, _, _ = control(zt, r_b, noise)
        if estimates:
            p, _ = plant_mode(zt)
        if sample_every is not None:
            is_sample = (k % sample_every == 0).reshape(k.shape + lanes)
            u = jnp.where(is_sample, u, jnp.moveaxis(u_held, 1, 0))
        # Sample times as Trajectory.t computes them (j * (save_every * dt)), bit for bit.
        return Sample(j, j * (save_every * dt), z, p, jnp.moveaxis(u, 0, 1), bad, r)

    def chunk(carry, j):
        # Saved sample j is the state at the start of step j * save_every.
        record = carry
        if save_every == 1:  # no loop of one step: a nested while costs per step
            return step_fn(carry, j), record
        carry, _ = jax.lax.scan(lambda c, k: (step_fn(c, k), None), carry, j * save_every + jnp.arange(save_every))
        return carry, record

    # Samples 0 .. n_saved - 1 run in blocks of `block` samples, which the observer folds
    # into its state whole (vectorised over the block, once per block instead of once per
    # sample); with checkpointing, segments of blocks are rematerialised: O(sqrt(T))
    # carries stored instead of T. An observer that ``pads`` takes the last sample in
    # the loop too: the run goes on to whole blocks (at most block - 1 samples past
    # t_final), and the observer drops what lies past its last sample.
    n_saved = n_steps // save_every
    block = observer.block_length(n_saved)
    pads = getattr(observer, "pads", False)
    n_blocks = -(-(n_saved + 1) // block) if pads else n_saved // block
    per_segment = _segment_length(n_blocks) if checkpoint else n_blocks
    n_run = n_blocks
    if pads and 4 * per_segment ** 2 < n_blocks:
        # No divisor near sqrt(n_blocks) (a prime, say): whole segments of ~sqrt blocks,
        # the blocks past the run's end (fewer than a segment) left out of the observer.
        per_segment = math.isqrt(n_blocks)
        n_run = -(-n_blocks // per_segment) * per_segment
    one = lambda carry, j: expand(jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], carry), jnp.asarray([j]))

    def run_block(state, j0):
        carry, obs = state
        carry, records = jax.lax.scan(chunk, carry, j0 + jnp.arange(block))
        # The sample after the block (the next block's first, or the last one of the run),
        # for observers that write it in place here: written again by the next block with
        # the same value, and dropped by the compiler where no observer reads it.
        new, outs = observer.block(obs, expand(records, j0 + jnp.arange(block)), one(carry, j0 + block))
        if n_run > n_blocks:
            new = jax.tree_util.tree_map(lambda a, b: jnp.where(j0 <= n_saved, a, b), new, obs)
        return (carry, new), outs

    def run_segment(state, j0s):
        return jax.lax.scan(run_block, state, j0s)

    if checkpoint:
        run_segment = jax.checkpoint(run_segment)
    u0 = jnp.zeros((2,) + z0.shape[1:], z0.dtype)
    carry0 = (z0, u0, jnp.zeros(z0.shape[1:], bool), ref_from(jnp.zeros((), dt.dtype)))
    state0 = (carry0, observer.init(z0, n_saved + 1, lambda j: ref_from(j * (save_every * dt)),
                                    lambda j: j * (save_every * dt)))
    starts = (jnp.arange(n_run) * block).reshape(n_run // per_segment, per_segment)
    (carry, obs), outs = jax.lax.scan(run_segment, state0, starts)
    if pads:
        return observer.finish(obs, outs, None, n_saved + 1)
    outs = jax.tree_util.tree_map(lambda a: a.reshape((n_saved,) + a.shape[3:]), outs)
    # The last sample (t = t_final) has no step after it.
    return observer.finish(obs, outs, one(carry, n_saved), n_saved + 1)
