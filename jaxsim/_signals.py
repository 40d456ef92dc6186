"""Reference trajectories r(t) [rad] for the pendulum angle.

Each reference is a frozen pytree whose numeric fields are array leaves, so references can
be batched and differentiated like parameters. Every reference offers:

* ``__call__(t)``: the value at time ``t`` [s] in JAX (traceable);
* ``piecewise_constant`` (class constant): whether the signal is a staircase. The fixed-step
  integrator then holds it over each step at the step's midpoint value, so that jumps on
  the step grid are exact (docs/model.md, "References");
* ``numpy_value(t)`` and ``jump_times(t_final)``: the same signal in plain numpy, for the
  scipy reference integrator (``jaxsim.scipy_sim``), which places a restart at each jump.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _register(cls, fields):
    return functools.partial(jax.tree_util.register_dataclass, data_fields=fields, meta_fields=[])(
        dataclasses.dataclass(frozen=True)(cls)
    )


class PiecewiseConstant:
    """Staircase: ``values[i]`` on ``times[i] <= t < times[i+1]`` (right-continuous).

    Attributes:
        times: (S,) increasing segment start times [s]; ``times[0]`` should be 0.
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


def paper_reference(level: float = 1.0, t_reverse: float = 10.0, dtype: Any = None) -> PiecewiseConstant:
    """The default reference: ``level`` rad for 0 <= t < ``t_reverse`` s, then 0 rad.

    The paper (Section 4) reverses direction at t = 10 s but gives no levels; 1 rad then
    0 rad is the project's stated assumption (docs/model.md).
    """
    return PiecewiseConstant(
        times=jnp.asarray([0.0, t_reverse], dtype=dtype), values=jnp.asarray([level, 0.0], dtype=dtype)
    )


def step(level: float = 1.0, t_step: float = 0.0, initial: float = 0.0, dtype: Any = None) -> PiecewiseConstant:
    """A step from ``initial`` to ``level`` [rad] at ``t_step`` [s]."""
    return PiecewiseConstant(
        times=jnp.asarray([0.0, t_step], dtype=dtype), values=jnp.asarray([initial, level], dtype=dtype)
    )


def steps(times, values, dtype: Any = None) -> PiecewiseConstant:
    """A staircase through ``values`` [rad] starting at ``times`` [s] (first time 0)."""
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
    """A user reference array, one value [rad] per integration step of ``dt`` [s]."""
    return Samples(values=jnp.asarray(values, dtype=dtype), dt=jnp.asarray(dt, dtype=dtype))


def square_wave(amplitude: float = 1.0, period: float = 10.0, offset: float = 0.0, dtype: Any = None) -> SquareWave:
    """A square wave of ``amplitude`` [rad] and ``period`` [s] about ``offset`` [rad]."""
    return SquareWave(*(jnp.asarray(v, dtype=dtype) for v in (amplitude, period, offset)))


def sine(amplitude: float = 0.5, frequency: float = 0.1, offset: float = 0.0, phase: float = 0.0, dtype: Any = None) -> Sine:
    """A sine of ``amplitude`` [rad] and ``frequency`` [Hz] about ``offset`` [rad]."""
    return Sine(*(jnp.asarray(v, dtype=dtype) for v in (amplitude, frequency, offset, phase)))
