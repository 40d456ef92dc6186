"""What the controller measures: seeded Gaussian noise and encoder quantisation.

The controller of ``simulate(..., sensor=Sensor(...))`` sees

    theta_m = Q(theta + sigma n_k),   Q(a) = delta round(a / delta),  delta = 2 pi / counts,

for the pendulum angle theta1 and the pinion angle theta_p, where n_k is a standard
normal draw per integration step k (held over the step, so a continuous controller sees
the noise of its step at every stage of the integrator, and a sampled one the noise at its
sampling instant), and ``counts`` is the encoder's resolution in counts per revolution
(0: no quantisation). The draws come from ``jax.random`` with one key per run,
``fold_in(key(seed), k)``: a run's noise depends only on its seed and the step, never on
the batch it runs in, its device or its lane block, so sweeps stay reproducible and
resumable sample by sample.

The plant evolves with the true state: its contact mode is always the true one. The
switched controller's mode detection (Algorithm 1) uses the measured angles and its own
backlash estimate ``Gains.B_hat``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

SENSOR_FIELDS = ("noise_theta1", "noise_theta_p", "counts_theta1", "counts_theta_p", "seed")
_UNITS = {"noise_theta1": "rad", "noise_theta_p": "rad", "counts_theta1": "counts/rev",
          "counts_theta_p": "counts/rev", "seed": "int"}


@functools.partial(jax.tree_util.register_dataclass, data_fields=list(SENSOR_FIELDS), meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Sensor:
    """Angle sensors of the pendulum shaft and the pinion; every leaf () or (*batch).

    Attributes:
        noise_theta1: standard deviation of the pendulum-angle noise [rad] (>= 0).
        noise_theta_p: standard deviation of the pinion-angle noise [rad] (>= 0).
        counts_theta1: encoder resolution on the pendulum shaft [counts/rev]; 0: none.
        counts_theta_p: encoder resolution on the pinion [counts/rev]; 0: none.
        seed: non-negative integer seed of the noise (per run when batched).

    The defaults measure perfectly: ``Sensor()`` gives the same numbers as no sensor
    except that the switched controller then detects its mode from the measured angles
    and ``B_hat`` (the same mode when B_hat is the plant's B).
    """

    noise_theta1: Any = 0.0
    noise_theta_p: Any = 0.0
    counts_theta1: Any = 0.0
    counts_theta_p: Any = 0.0
    seed: Any = 0

    def validate(self) -> "Sensor":
        """Raise a ValueError naming the field on a negative / non-finite value or a bad seed."""
        for k in SENSOR_FIELDS:
            v = getattr(self, k)
            if isinstance(v, jax.core.Tracer):
                continue
            try:
                a = np.asarray(v)
                af = a.astype(float)
            except (TypeError, ValueError):
                raise ValueError(f"Sensor.{k} [{_UNITS[k]}] must be numbers, got {v!r}") from None
            if not np.isfinite(af).all() or (af < 0).any():
                raise ValueError(f"Sensor.{k} [{_UNITS[k]}] must be finite and >= 0, got {v!r}")
            if k == "seed" and (a.dtype.kind not in "iu" or (af >= 2**32).any()):
                raise ValueError(f"Sensor.seed must be a non-negative integer (< 2**32), got {v!r}")
            if k.startswith("counts") and (af != np.round(af)).any():
                raise ValueError(f"Sensor.{k} [{_UNITS[k]}] must be whole counts per revolution, got {v!r}")
        return self

    def batch_shape(self) -> tuple[int, ...]:
        return tuple(np.broadcast_shapes(*(np.shape(getattr(self, k)) for k in SENSOR_FIELDS)))

    def canonical(self, dtype) -> "Sensor":
        """Float leaves in ``dtype``, the seed as uint32."""
        fl = {k: jnp.asarray(getattr(self, k), dtype) for k in SENSOR_FIELDS[:-1]}
        return Sensor(**fl, seed=jnp.asarray(self.seed, jnp.uint32))

    def flags(self) -> tuple[bool, bool]:
        """(noise, quantise): whether any run has noise / an encoder (True when traced)."""
        def any_nonzero(*names):
            for k in names:
                v = getattr(self, k)
                if isinstance(v, jax.core.Tracer) or np.any(np.asarray(v) != 0):
                    return True
            return False

        return any_nonzero("noise_theta1", "noise_theta_p"), any_nonzero("counts_theta1", "counts_theta_p")


def step_noise(seed, k, dtype):
    """Standard normal draws (2, *seed.shape) for step(s) ``k`` of runs seeded ``seed``.

    ``seed``: uint32 (*lanes); ``k``: int scalar, or (B,) for B steps at once, giving
    (2, B, *lanes).
    """
    def one(s, kk):
        return jax.random.normal(jax.random.fold_in(jax.random.key(s), kk), (2,), dtype)

    k = jnp.asarray(k)
    if k.ndim == 0:
        draw = one
        for _ in range(seed.ndim):
            draw = jax.vmap(draw, in_axes=(0, None), out_axes=1)
        return draw(seed, k)
    per_k = jax.vmap(lambda kk: step_noise(seed, kk, dtype), out_axes=1)
    return per_k(k)


def quantise(angle, counts):
    """``angle`` [rad] on an encoder of ``counts`` per revolution (0: unchanged)."""
    on = counts > 0
    per_rad = jnp.where(on, counts, 1.0) * (1.0 / (2 * math.pi))
    return jnp.where(on, jnp.round(angle * per_rad) * (1.0 / per_rad), angle)


def measure(theta1, theta_p, sensor: Sensor, noise, *, noisy: bool, quantised: bool):
    """The measured (theta1, theta_p) [rad] from the true angles and step draws ``noise``."""
    if noisy:
        theta1 = theta1 + sensor.noise_theta1 * noise[0]
        theta_p = theta_p + sensor.noise_theta_p * noise[1]
    if quantised:
        theta1 = quantise(theta1, sensor.counts_theta1)
        theta_p = quantise(theta_p, sensor.counts_theta_p)
    return theta1, theta_p


__all__ = ["SENSOR_FIELDS", "Sensor", "measure", "quantise", "step_noise"]
