"""Signals: reference trajectories r(t) [rad] for the pendulum angle, and load-torque
disturbances d(t) [N m] on the pendulum shaft (``simulate(..., disturbance=...)``).

The same signal classes serve both; the unit is the role's (rad for a reference, N m for
a disturbance; the constructors' messages speak of rad). Each signal is a frozen pytree
whose numeric fields are array leaves, so signals can be batched and differentiated like
parameters: a disturbance's leaves may carry leading batch axes in front of the field's
own axes (``FIELD_RANKS``), e.g. ``step(level=jnp.linspace(0, 0.2, 64), t_step=5.0)`` is
64 step disturbances. Every signal offers:

* ``__call__(t)``: the value at time ``t`` [s] in JAX (traceable);
* ``piecewise_constant`` (class constant): whether the signal is a staircase. The fixed-step
  integrator then holds it over each step at the step's midpoint value, so that jumps on
  the step grid are exact (docs/model.md, "References");
* ``numpy_value(t)`` and ``jump_times(t_final)``: the same signal in plain numpy, for the
  scipy reference integrator (``jaxsim.scipy_sim``), which places a restart at each jump.

The constructor functions (``paper_reference``, ``step``, ``steps``, ``square_wave``,
``sine``, ``samples``) check their concrete arguments and raise a ValueError naming the
argument and its unit. The classes themselves check nothing: JAX rebuilds them with
placeholder leaves under jit and vmap, and a traced argument is not checked either.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _concrete(fn: str, name: str, unit: str, value):
    """``value`` as a float numpy array, or None when it is traced (nothing to check then:
    a placeholder's value is not known until it runs)."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, (list, tuple)) and any(isinstance(v, jax.core.Tracer) for v in value):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{fn}: {name} [{unit}] must be numbers, got {value!r}") from None


def _check(fn: str, name: str, unit: str, value, *, positive=False, nonnegative=False):
    """Finite (and, when asked, > 0 or >= 0) elementwise, or a ValueError naming it."""
    v = _concrete(fn, name, unit, value)
    if v is None:
        return
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{fn}: {name} [{unit}] must be finite, got {value!r}")
    if positive and not np.all(v > 0):
        raise ValueError(f"{fn}: {name} [{unit}] must be > 0, got {value!r}")
    if nonnegative and not np.all(v >= 0):
        raise ValueError(f"{fn}: {name} [{unit}] must be >= 0, got {value!r}")


def _check_staircase(fn: str, times, values):
    """Segment start times [s] and levels [rad] of a staircase: same length >= 1 on the last
    axis, finite, the times strictly increasing from 0."""
    t, v = _concrete(fn, "times", "s", times), _concrete(fn, "values", "rad", values)
    if (t is not None and t.ndim == 0) or (v is not None and v.ndim == 0):
        raise ValueError(f"{fn}: times [s] and values [rad] must be sequences, got {times!r} and {values!r}")
    if t is not None and v is not None and t.shape[-1] != v.shape[-1]:
        raise ValueError(f"{fn}: times [s] and values [rad] must have the same length, got "
                         f"{t.shape[-1]} times and {v.shape[-1]} values")
    if t is not None:
        if t.shape[-1] < 1:
            raise ValueError(f"{fn}: needs at least one segment, got no times [s]")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"{fn}: times [s] must be finite, got {times!r}")
        if not np.all(t[..., 0] == 0):
            raise ValueError(f"{fn}: the first time [s] must be 0 (the staircase starts with the run), got {times!r}")
        if not np.all(np.diff(t, axis=-1) > 0):
            raise ValueError(f"{fn}: times [s] must be strictly increasing, got {times!r}")
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{fn}: values [rad] must be finite, got {values!r}")


def _register(cls, fields):
    return functools.partial(jax.tree_util.register_dataclass, data_fields=fields, meta_fields=[])(
        dataclasses.dataclass(frozen=True)(cls)
    )


class PiecewiseConstant:
    """Staircase: ``values[i]`` on ``times[i] <= t < times[i+1]`` (right-continuous).

    Attributes:
        times: (S,) increasing segment start times [s]; ``times[0]`` is 0 (``steps``
            checks it).
        values: (S,) levels [rad]. Before ``times[0]`` the first level holds.
    """

    times: jax.Array
    values: jax.Array
    piecewise_constant = True

    def __call__(self, t):
        # The number of jump times <= t, minus 1: what a right-sided search of the sorted
        # times gives, as an elementwise comparison instead of a while loop.
        count = jnp.sum(self.times <= jnp.asarray(t)[..., None], axis=-1)
        idx = jnp.clip(count - 1, 0, self.values.shape[-1] - 1)
        return jnp.take(self.values, idx, axis=-1)

    def numpy_value(self, t: float) -> float:
        times, values = np.asarray(self.times), np.asarray(self.values)
        idx = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(values) - 1))
        return float(values[idx])

    def jump_times(self, t_final: float) -> np.ndarray:
        times = np.asarray(self.times, dtype=float)
        return times[(times > 0) & (times < t_final)]


PiecewiseConstant = _register(PiecewiseConstant, ["times", "values"])


def _two_levels(t_jump, before, after, dtype) -> PiecewiseConstant:
    """``before`` on 0 <= t < ``t_jump``, then ``after``; array arguments give a batch of
    staircases (times and values (..., 2), broadcast together)."""
    t_jump, before, after = (jnp.asarray(v, dtype=dtype) for v in (t_jump, before, after))
    t_jump, before, after = jnp.broadcast_arrays(t_jump, before, after)
    return PiecewiseConstant(times=jnp.stack([jnp.zeros_like(t_jump), t_jump], axis=-1),
                             values=jnp.stack([before, after], axis=-1))


def paper_reference(level: float = 1.0, t_reverse: float = 10.0, dtype: Any = None) -> PiecewiseConstant:
    """The default reference: ``level`` rad for 0 <= t < ``t_reverse`` s, then 0 rad.

    The paper (Section 4) reverses direction at t = 10 s but gives no levels; 1 rad then
    0 rad is the project's stated assumption (docs/model.md).

    Raises:
        ValueError: a non-finite ``level`` [rad], or ``t_reverse`` [s] not finite and > 0.
    """
    _check("paper_reference", "level", "rad", level)
    _check("paper_reference", "t_reverse", "s", t_reverse, positive=True)
    return _two_levels(t_reverse, level, 0.0, dtype)


def step(level: float = 1.0, t_step: float = 0.0, initial: float = 0.0, dtype: Any = None) -> PiecewiseConstant:
    """A step from ``initial`` to ``level`` [rad] at ``t_step`` [s].

    ``t_step = 0`` gives a constant ``level`` from the start. Array arguments give a
    batch of steps (for disturbances; a reference is one signal for the whole batch).

    Raises:
        ValueError: non-finite levels [rad], or ``t_step`` [s] not finite and >= 0.
    """
    _check("step", "level", "rad", level)
    _check("step", "initial", "rad", initial)
    _check("step", "t_step", "s", t_step, nonnegative=True)
    return _two_levels(t_step, initial, level, dtype)


def steps(times, values, dtype: Any = None) -> PiecewiseConstant:
    """A staircase through ``values`` [rad] starting at ``times`` [s].

    Args:
        times: (S,) segment start times [s]: finite, strictly increasing, the first 0.
        values: (S,) levels [rad], finite; ``values[i]`` holds from ``times[i]``.

    Raises:
        ValueError: if ``times`` and ``values`` differ in length or break the rules above.
    """
    _check_staircase("steps", times, values)
    return PiecewiseConstant(times=jnp.asarray(times, dtype=dtype), values=jnp.asarray(values, dtype=dtype))


class SquareWave:
    """Square wave ``offset + amplitude * sign(sin(2 pi t / period))``, first half-period high.

    Attributes:
        amplitude: [rad]; period: [s]; offset: [rad].
    """

    amplitude: jax.Array
    period: jax.Array
    offset: jax.Array
    piecewise_constant = True

    def __call__(self, t):
        phase = jnp.mod(t, self.period) / self.period
        return self.offset + jnp.where(phase < 0.5, self.amplitude, -self.amplitude)

    def numpy_value(self, t: float) -> float:
        phase = np.mod(t, float(self.period)) / float(self.period)
        a = float(self.amplitude)
        return float(self.offset) + (a if phase < 0.5 else -a)

    def jump_times(self, t_final: float) -> np.ndarray:
        half = 0.5 * float(self.period)
        k = np.arange(1, int(np.ceil(t_final / half)) + 1)
        jumps = k * half
        return jumps[jumps < t_final]


SquareWave = _register(SquareWave, ["amplitude", "period", "offset"])


class Sine:
    """``offset + amplitude * sin(2 pi frequency t + phase)``.

    Attributes:
        amplitude: [rad]; frequency: [Hz]; offset: [rad]; phase: [rad].
    """

    amplitude: jax.Array
    frequency: jax.Array
    offset: jax.Array
    phase: jax.Array
    piecewise_constant = False

    def __call__(self, t):
        return self.offset + self.amplitude * jnp.sin(2 * jnp.pi * self.frequency * t + self.phase)

    def numpy_value(self, t: float) -> float:
        return float(self.offset) + float(self.amplitude) * float(
            np.sin(2 * np.pi * float(self.frequency) * t + float(self.phase))
        )

    def jump_times(self, t_final: float) -> np.ndarray:
        return np.zeros(0)


Sine = _register(Sine, ["amplitude", "frequency", "offset", "phase"])


class Samples:
    """A user array with one value per integration step, held over that step.

    ``values[k]`` [rad] applies on ``k dt <= t < (k+1) dt``. ``simulate`` checks that
    ``len(values)`` equals the number of steps and that ``dt`` matches its own step.

    Attributes:
        values: (n_steps,) reference levels [rad].
        dt: the step [s] the values are given on.
    """

    values: jax.Array
    dt: jax.Array
    piecewise_constant = True

    def __call__(self, t):
        n = self.values.shape[-1]
        idx = jnp.clip(jnp.floor(t / self.dt).astype(jnp.int32), 0, n - 1)
        return jnp.take(self.values, idx, axis=-1)

    def numpy_value(self, t: float) -> float:
        values = np.asarray(self.values)
        # A relative nudge so that t = k dt (computed in floating point) falls in step k.
        idx = int(np.clip(np.floor(t / float(self.dt) * (1 + 1e-12) + 1e-9), 0, len(values) - 1))
        return float(values[idx])

    def jump_times(self, t_final: float) -> np.ndarray:
        values = np.asarray(self.values)
        k = np.nonzero(np.diff(values) != 0)[0] + 1
        jumps = k * float(self.dt)
        return jumps[jumps < t_final]


Samples = _register(Samples, ["values", "dt"])


def samples(values, dt: float, dtype: Any = None) -> Samples:
    """A user reference array, one value [rad] per integration step of ``dt`` [s].

    Raises:
        ValueError: ``values`` [rad] empty, a scalar or not finite, or ``dt`` [s] not finite
            and > 0.
    """
    v = _concrete("samples", "values", "rad", values)
    if v is not None:
        if v.ndim == 0 or v.shape[-1] == 0:
            raise ValueError(f"samples: values [rad] must be a non-empty sequence, one per step, got {values!r}")
        if not np.all(np.isfinite(v)):
            raise ValueError("samples: values [rad] must be finite (got a NaN or inf)")
    _check("samples", "dt", "s", dt, positive=True)
    return Samples(values=jnp.asarray(values, dtype=dtype), dt=jnp.asarray(dt, dtype=dtype))


def square_wave(amplitude: float = 1.0, period: float = 10.0, offset: float = 0.0, dtype: Any = None) -> SquareWave:
    """A square wave of ``amplitude`` [rad] and ``period`` [s] about ``offset`` [rad].

    Raises:
        ValueError: non-finite ``amplitude`` or ``offset`` [rad], or ``period`` [s] not
            finite and > 0.
    """
    _check("square_wave", "amplitude", "rad", amplitude)
    _check("square_wave", "period", "s", period, positive=True)
    _check("square_wave", "offset", "rad", offset)
    return SquareWave(*(jnp.asarray(v, dtype=dtype) for v in (amplitude, period, offset)))


def sine(amplitude: float = 0.5, frequency: float = 0.1, offset: float = 0.0, phase: float = 0.0, dtype: Any = None) -> Sine:
    """A sine of ``amplitude`` [rad] and ``frequency`` [Hz] about ``offset`` [rad].

    Raises:
        ValueError: non-finite ``amplitude``, ``offset`` or ``phase`` [rad], or
            ``frequency`` [Hz] not finite and >= 0.
    """
    _check("sine", "amplitude", "rad", amplitude)
    _check("sine", "frequency", "Hz", frequency, nonnegative=True)
    _check("sine", "offset", "rad", offset)
    _check("sine", "phase", "rad", phase)
    return Sine(*(jnp.asarray(v, dtype=dtype) for v in (amplitude, frequency, offset, phase)))


class RandomSines:
    """A band-limited random signal: ``offset + sum_i a_i sin(2 pi f_i t + phi_i)``.

    Built by ``random_disturbance`` from a seed: frequencies uniform on (0, bandwidth],
    phases uniform on [0, 2 pi), equal amplitudes ``std sqrt(2 / n)``, so that the
    signal's mean square over time about ``offset`` is ``std**2``.

    Attributes:
        amplitudes: (n,) [N m]; frequencies: (n,) [Hz]; phases: (n,) [rad]; offset: [N m].
    """

    amplitudes: jax.Array
    frequencies: jax.Array
    phases: jax.Array
    offset: jax.Array
    piecewise_constant = False

    def __call__(self, t):
        t = jnp.asarray(t)[..., None]
        return self.offset + jnp.sum(self.amplitudes * jnp.sin(2 * jnp.pi * self.frequencies * t + self.phases),
                                     axis=-1)

    def numpy_value(self, t: float) -> float:
        a, f, ph = (np.asarray(v, dtype=float) for v in (self.amplitudes, self.frequencies, self.phases))
        return float(np.asarray(self.offset, dtype=float) + np.sum(a * np.sin(2 * np.pi * f * t + ph)))

    def jump_times(self, t_final: float) -> np.ndarray:
        return np.zeros(0)


RandomSines = _register(RandomSines, ["amplitudes", "frequencies", "phases", "offset"])


def random_disturbance(std: float, bandwidth: float, seed: Any = 0, *, n_components: int = 32, offset: float = 0.0,
                       dtype: Any = None) -> RandomSines:
    """A seeded band-limited random load torque: ``n_components`` sines up to ``bandwidth``.

    Args:
        std: root-mean-square of the fluctuation [N m], >= 0 (per run if an array).
        bandwidth: highest frequency [Hz], > 0.
        seed: int, or an int array (*batch): one independent signal per seed, so a sweep
            that gives every sample its own seed is reproducible and resumable sample by
            sample.
        n_components: number of sines (>= 1); 32 makes the amplitude close to Gaussian.
        offset: mean torque [N m].
        dtype: float dtype of the leaves (default float64 when x64 is on).

    Returns:
        ``RandomSines`` with leaves (*batch, n_components) (offset (*batch)).

    Raises:
        ValueError: on a negative or non-finite ``std``, a ``bandwidth`` not finite and > 0,
            ``n_components`` < 1, or a seed that is not a non-negative integer.
    """
    fn = "random_disturbance"
    _check(fn, "std", "N m", std, nonnegative=True)
    _check(fn, "bandwidth", "Hz", bandwidth, positive=True)
    _check(fn, "offset", "N m", offset)
    if not (isinstance(n_components, (int, np.integer)) and n_components >= 1):
        raise ValueError(f"{fn}: n_components must be an int >= 1, got {n_components!r}")
    seeds = np.asarray(seed)
    if seeds.dtype.kind not in "iu" or (seeds < 0).any() or (seeds >= 2**32).any():
        raise ValueError(f"{fn}: seed must be a non-negative integer (< 2**32) or an array of them, got {seed!r}")
    dtype = jnp.result_type(float) if dtype is None else dtype

    def draw(s):
        kf, kp = jax.random.split(jax.random.key(s))
        f = jax.random.uniform(kf, (n_components,), dtype, minval=0.0, maxval=1.0)
        return 1.0 - f, 2 * jnp.pi * jax.random.uniform(kp, (n_components,), dtype)  # f in (0, 1]

    flat = jnp.asarray(seeds.reshape(-1), jnp.uint32)
    unit_f, phases = jax.vmap(draw)(flat)
    shape = seeds.shape + (n_components,)
    std, bandwidth, offset = (jnp.asarray(v, dtype) for v in (std, bandwidth, offset))
    lead = jnp.broadcast_shapes(seeds.shape, std.shape, bandwidth.shape, offset.shape)
    freqs = unit_f.reshape(shape) * bandwidth[..., None]
    amps = jnp.broadcast_to((std * np.sqrt(2.0 / n_components))[..., None], lead + (n_components,))
    return RandomSines(amplitudes=amps, frequencies=jnp.broadcast_to(freqs, lead + (n_components,)),
                       phases=jnp.broadcast_to(phases.reshape(shape), lead + (n_components,)),
                       offset=jnp.broadcast_to(offset, lead))


# The rank of each field's own axes: leading axes beyond these are batch axes.
FIELD_RANKS = {
    PiecewiseConstant: {"times": 1, "values": 1},
    SquareWave: {"amplitude": 0, "period": 0, "offset": 0},
    Sine: {"amplitude": 0, "frequency": 0, "offset": 0, "phase": 0},
    Samples: {"values": 1, "dt": 0},
    RandomSines: {"amplitudes": 1, "frequencies": 1, "phases": 1, "offset": 0},
}


def is_signal(x) -> bool:
    """Whether ``x`` is one of jaxsim's signal types."""
    return type(x) in FIELD_RANKS


def signal_ranks(signal):
    """A pytree like ``signal`` holding each leaf's own rank (``FIELD_RANKS``)."""
    ranks = FIELD_RANKS[type(signal)]
    return dataclasses.replace(signal, **ranks)


def signal_batch_shape(signal) -> tuple[int, ...]:
    """The batch shape of a (disturbance) signal: its leaves' leading axes, broadcast."""
    ranks = FIELD_RANKS[type(signal)]
    shapes = [np.shape(getattr(signal, k))[: np.ndim(getattr(signal, k)) - r] for k, r in ranks.items()]
    return tuple(np.broadcast_shapes(*shapes))
