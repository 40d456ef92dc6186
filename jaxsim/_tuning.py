"""Gradient-based tuning of the switched PID gains: differentiate the whole closed loop.

The loss of a gain set is a function of ``simulate``'s trajectory, so ``jax.grad`` of it
is the sensitivity of the closed-loop performance to the nine gains (three modes x
kp, ki, kd), through every RK4 step of the hybrid plant. ``tune`` minimises it with any
optax optimiser, in one jitted step (simulate + loss + gradient + update).

Robust tuning is a batch of plants: put the batch on ``Params`` leaves (e.g. ``B`` of shape
(n,) drawn from a distribution) and choose how the per-plant losses are combined: the
mean (expected loss over the sample) or the CVaR at level ``alpha`` (the mean of the worst
``1 - alpha`` fraction, ``jaxsim.cvar``).

Gains stay physical: the optimiser works on ``theta``, one number per free gain, with
either ``gain = gain0 * exp(theta)`` (``"log"``, sign-preserving, scale-free: the nine
default gains span three decades) or ``gain = gain0 * (1 + theta)`` projected onto
``gain >= 0`` after each update (``"relative"``).

Gradients across contact-mode switches: the hard switch (an elementwise select) is
differentiated piecewise, so the sensitivity of the switching *times* to the gains is
dropped. ``mode_temperature`` (passed through to ``simulate``) blends the modes smoothly
instead; docs/tuning.md reports how far each gradient is from a finite difference of the
loss and which to use when.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._metrics import cvar
from ._params import Gains, Params
from ._signals import paper_reference
from ._evaluate import evaluate
from ._simulate import DEFAULT_T_FINAL, Trajectory, simulate
from ._summary import summarize

__all__ = [
    "GAIN_NAMES",
    "LossTerms",
    "TuneHistory",
    "TuneResult",
    "GainMap",
    "gain_mask",
    "make_gain_map",
    "per_plant_loss",
    "make_loss",
    "value_and_grad_fn",
    "tune",
    "tune_gradient_free",
]

# Row order of the (3, 3) gain matrix used throughout: rows kp, ki, kd; columns mode 0, 1, 2.
GAIN_NAMES = ("kp", "ki", "kd")
RISKS = ("mean", "cvar", "max")
PARAMETERIZATIONS = ("log", "relative")
GRADIENT_MODES = ("reverse", "forward")


# --------------------------------------------------------------------------------------
# Free gains <-> Gains
# --------------------------------------------------------------------------------------


def gain_mask(spec: Any = "all") -> np.ndarray:
    """Which of the nine gains are free, as a (3, 3) bool array (rows kp, ki, kd; columns modes).

    Args:
        spec: ``"all"`` (default), ``"drive"`` (modes 0 and 2), ``"anti_drive"`` (mode 1),
            ``"mode0"``, a comma-separated list of names like ``"kp0,kd0,ki1"``, a (3, 3)
            array-like of bools, or a ``Gains`` whose kp/ki/kd are bool (3,) arrays.

    Returns:
        (3, 3) numpy bool array.

    Raises:
        ValueError: for an unknown name or shape, or a mask with no free gain.
    """
    if isinstance(spec, Gains):
        mask = np.stack([np.asarray(spec.kp, bool), np.asarray(spec.ki, bool), np.asarray(spec.kd, bool)])
    elif isinstance(spec, str):
        mask = np.zeros((3, 3), bool)
        presets = {"all": [0, 1, 2], "drive": [0, 2], "anti_drive": [1], "mode0": [0], "mode1": [1], "mode2": [2]}
        if spec in presets:
            mask[:, presets[spec]] = True
        else:
            for name in spec.split(","):
                name = name.strip()
                if len(name) != 3 or name[:2] not in GAIN_NAMES or name[2] not in "012":
                    raise ValueError(
                        f"gain mask: unknown entry {name!r}; use {sorted(presets)} or names like 'kp0', 'ki1', 'kd2'"
                    )
                mask[GAIN_NAMES.index(name[:2]), int(name[2])] = True
    else:
        mask = np.asarray(spec, dtype=bool)
        if mask.shape != (3, 3):
            raise ValueError(f"gain mask must have shape (3, 3) (rows kp, ki, kd; columns modes), got {mask.shape}")
    if not mask.any():
        raise ValueError("gain mask selects no gain")
    return mask


@dataclasses.dataclass(frozen=True)
class GainMap:
    """The map between the optimiser's free vector ``theta`` and ``Gains``.

    Attributes:
        gains0: the starting ``Gains`` (kp, ki, kd of shape (3,)); fixed gains keep these values.
        mask: (3, 3) bool, free gains (rows kp, ki, kd; columns modes).
        parameterization: ``"log"`` (gain = gain0 exp(theta)) or ``"relative"``
            (gain = gain0 (1 + theta), kept >= 0 by ``project``).

    ``theta = 0`` is ``gains0``. The map is the same for every gain, so ``theta`` is
    dimensionless and one learning rate suits gains of any size.
    """

    gains0: Gains
    mask: np.ndarray
    parameterization: str = "log"

    @property
    def size(self) -> int:
        """Number of free gains."""
        return int(self.mask.sum())

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the free gains in ``theta`` order, e.g. ``("kp0", "ki0", ...)``."""
        return tuple(f"{GAIN_NAMES[i]}{j}" for i, j in zip(*np.nonzero(self.mask)))

    def matrix0(self) -> jax.Array:
        """(3, 3) starting gains, rows kp, ki, kd [V/rad, V/(rad s), V s/rad]."""
        return jnp.stack([self.gains0.kp, self.gains0.ki, self.gains0.kd])

    def to_gains(self, theta: jax.Array) -> Gains:
        """Gains for the free vector ``theta`` (k,) (traceable)."""
        g0 = self.matrix0()
        idx = np.nonzero(self.mask)
        free0 = g0[idx]
        free = free0 * jnp.exp(theta) if self.parameterization == "log" else free0 * (1.0 + theta)
        g = g0.at[idx].set(free)
        return Gains(kp=g[0], ki=g[1], kd=g[2], N=self.gains0.N)

    def project(self, theta: jax.Array) -> jax.Array:
        """Keep the gains physical: for ``"relative"``, gain >= 0, i.e. theta >= -1."""
        return theta if self.parameterization == "log" else jnp.maximum(theta, -1.0)

    def from_gains(self, gains: Gains) -> jax.Array:
        """Free vector ``theta`` (k,) that gives ``gains`` (inverse of ``to_gains``)."""
        g = np.stack([np.asarray(gains.kp), np.asarray(gains.ki), np.asarray(gains.kd)])[self.mask]
        g0 = np.asarray(self.matrix0())[self.mask]
        theta = np.log(g / g0) if self.parameterization == "log" else g / g0 - 1.0
        return jnp.asarray(theta, dtype=jnp.result_type(self.gains0.kp))


def make_gain_map(gains0: Gains, mask: Any = "all", parameterization: str = "log") -> GainMap:
    """The ``GainMap`` of ``tune``: free gains ``mask`` (see ``gain_mask``) of ``gains0`` (one set).

    Raises:
        ValueError: for a batched ``gains0``, an unknown parameterisation, or free gains
            the parameterisation cannot represent (log: > 0; relative: >= 0).
    """
    if parameterization not in PARAMETERIZATIONS:
        raise ValueError(f"parameterization must be one of {PARAMETERIZATIONS}, got {parameterization!r}")
    gains0.validate()
    for k in GAIN_NAMES:
        if np.shape(getattr(gains0, k)) != (3,):
            raise ValueError(f"tune: gains0.{k} must have shape (3,) (one gain set), got {np.shape(getattr(gains0, k))}")
    m = gain_mask(mask)
    g0 = np.stack([np.asarray(gains0.kp), np.asarray(gains0.ki), np.asarray(gains0.kd)])
    if parameterization == "log" and np.any(g0[m] <= 0):
        bad = [f"{GAIN_NAMES[i]}{j}" for i, j in zip(*np.nonzero(m & (g0 <= 0)))]
        raise ValueError(
            f"log parameterization needs free gains > 0 (it preserves sign and cannot leave 0); "
            f"got <= 0 for {bad}: fix them with the mask or use parameterization='relative'"
        )
    if parameterization == "relative" and np.any(g0[m] < 0):
        raise ValueError("relative parameterization keeps gains >= 0: free starting gains must be >= 0")
    return GainMap(gains0=gains0, mask=m, parameterization=parameterization)


# --------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------


class LossTerms(NamedTuple):
    """Per-plant loss and its parts, each of shape (*batch).

    Attributes:
        loss: the per-plant loss that is aggregated over the batch [rad].
        rmse: tracking RMSE sqrt(mean((theta1 - r)^2)) over the saved samples [rad].
        overshoot: RMS overshoot past the reference, in the direction of its last jump [rad].
        effort: mean of V_d^2 + V_a^2 over the saved samples [V^2].
        voltage: mean of the squared excess of |V| over the voltage limit [V^2].
        diverged: True where the run diverged (its loss is ``divergence_penalty``).
    """

    loss: jax.Array
    rmse: jax.Array
    overshoot: jax.Array
    effort: jax.Array
    voltage: jax.Array
    diverged: jax.Array


def _safe_sqrt(x, eps):
    # sqrt(x + eps^2) - eps: zero at x = 0 with a finite gradient there (plain sqrt's is inf).
    return jnp.sqrt(x + eps * eps) - eps


LOSS_METRICS = ("rmse", "overshoot_ms", "effort_d", "effort_a", "voltage_excess_ms", "diverged")
"""The ``jaxsim.METRICS`` keys a tuning loss reads."""


def per_plant_loss(
    metrics,
    *,
    horizon: Optional[float] = None,
    overshoot_weight: float = 0.0,
    effort_weight: float = 0.0,
    voltage_weight: float = 0.0,
    voltage_limit: Optional[float] = None,
    divergence_penalty: float = 10.0,
) -> LossTerms:
    """Per-plant loss from a run's metrics: RMSE plus optional smooth penalties.

    loss = rmse + overshoot_weight * overshoot + effort_weight * effort
           + voltage_weight * voltage

    with every term from the metric vocabulary (``jaxsim.METRICS``; ``jaxsim.evaluate``
    streams them, ``jaxsim.summarize`` computes them from a stored trajectory):

    * rmse: the paper's RMSE over the saved samples (Section 4), [rad].
    * overshoot: sqrt(``overshoot_ms``), the RMS of the excursion past the reference in
      the direction of its last change [rad] (a safe square root keeps the gradient
      finite at 0). Meant for staircase references.
    * effort: (``effort_d`` + ``effort_a``) / horizon, the time mean of V_d^2 + V_a^2
      [V^2].
    * voltage: ``voltage_excess_ms``, the mean squared excess of |V| over the
      ``voltage_limit`` the metrics were computed with [V^2]. The applied voltages are
      already clipped at ``V_max``, so this is for a limit below the saturation
      (headroom) or for runs with ``V_max = inf``.

    A diverged run gets ``divergence_penalty`` [rad] and no gradient (the double-``where``
    trick keeps its masked metrics out of the gradient of the batch).

    Args:
        metrics: dict with the keys ``LOSS_METRICS`` (each (*batch)), or a ``Trajectory``
            (whose metrics are computed here by ``summarize``, the samples of diverged
            runs replaced by finite ones first so that their NaN cannot reach a gradient).
        horizon: the run's length [s] (needed by the effort term; default: the
            trajectory's last sample time).
        overshoot_weight, effort_weight, voltage_weight: weights [-, rad/V^2, rad/V^2].
        voltage_limit: [V], for a ``Trajectory`` only (a metrics dict carries the limit it
            was computed with).
        divergence_penalty: loss of a diverged run [rad].

    Returns:
        ``LossTerms`` of (*batch) arrays.
    """
    if isinstance(metrics, Trajectory):
        traj = metrics
        horizon = float(np.asarray(traj.t)[-1]) if horizon is None else horizon
        bad = traj.diverged
        x = jnp.where(bad[..., None, None], 0.0, traj.x)
        x = x.at[..., 0].set(jnp.where(bad[..., None], traj.ref, traj.x[..., 0]))
        traj = dataclasses.replace(traj, x=x, u=jnp.where(bad[..., None, None], 0.0, traj.u))
        metrics = summarize(traj, (), voltage_limit=math.inf if voltage_limit is None else voltage_limit)
    if effort_weight and horizon is None:
        raise ValueError("effort_weight > 0 needs the horizon [s]")
    bad = metrics["diverged"]
    clean = lambda v, safe=0.0: jnp.where(bad, safe, v)  # diverged runs: finite, gradient-free
    rmse = clean(metrics["rmse"])
    zero = jnp.zeros_like(rmse)
    overshoot = effort = voltage = zero
    loss = rmse
    if overshoot_weight:
        overshoot = _safe_sqrt(clean(metrics["overshoot_ms"]), 1e-6)
        loss = loss + overshoot_weight * overshoot
    if effort_weight:
        effort = clean(metrics["effort_d"] + metrics["effort_a"]) / horizon
        loss = loss + effort_weight * effort
    if voltage_weight:
        voltage = clean(metrics["voltage_excess_ms"])
        loss = loss + voltage_weight * voltage
    loss = jnp.where(bad, jnp.asarray(divergence_penalty, loss.dtype), loss)
    return LossTerms(loss=loss, rmse=rmse, overshoot=overshoot, effort=effort, voltage=voltage, diverged=bad)


def _aggregate(values, risk, alpha):
    values = jnp.ravel(values)
    if risk == "mean":
        return jnp.mean(values)
    if risk == "cvar":
        return cvar(values, alpha)
    return jnp.max(values)


def make_loss(
    params: Params,
    reference: Any = None,
    *,
    gain_map: Optional[GainMap] = None,
    risk: str = "mean",
    cvar_alpha: float = 0.8,
    overshoot_weight: float = 0.0,
    effort_weight: float = 0.0,
    voltage_weight: float = 0.0,
    voltage_limit: Optional[float] = None,
    divergence_penalty: float = 10.0,
    **sim_kwargs: Any,
) -> Callable:
    """The closed-loop loss as a pure function, ready for ``jax.grad`` / ``jax.jit``.

    Args:
        params: ``Params``; a batch of plants on its leaves ((n,) each, or ()).
        reference: a jaxsim reference (default ``paper_reference()``).
        gain_map: if given, the loss takes the free vector ``theta`` (k,) of this map;
            otherwise it takes a ``Gains``.
        risk: how per-plant losses combine: ``"mean"`` (expected loss), ``"cvar"``
            (``jaxsim.cvar`` at level ``cvar_alpha``: the mean of the worst
            ``1 - cvar_alpha`` fraction) or ``"max"``.
        cvar_alpha: CVaR confidence level in [0, 1) (default 0.8: the worst 20 %).
        overshoot_weight, effort_weight, voltage_weight, voltage_limit,
            divergence_penalty: see ``per_plant_loss``.
        **sim_kwargs: passed to ``simulate`` (t_final, dt, controller, checkpoint,
            mode_temperature, save_every, contact_law, x0, ...). The loss streams its
            metrics through the run (``jaxsim.evaluate``): no trajectory is stored.

    Returns:
        ``loss(arg, params=params) -> (scalar, LossTerms)``; ``params`` may be replaced by
        another batch of the same shapes without retracing a jitted caller.
    """
    if risk not in RISKS:
        raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")
    if risk == "cvar" and not (0.0 <= cvar_alpha < 1.0):
        raise ValueError(f"cvar_alpha is a confidence level in [0, 1) (0.8: the worst 20 %), got {cvar_alpha!r}")
    reference = paper_reference(dtype=jnp.result_type(params.m)) if reference is None else reference
    if overshoot_weight and not getattr(reference, "piecewise_constant", False):
        raise ValueError("overshoot_weight needs a staircase reference (step, steps, paper_reference, square_wave)")
    if voltage_weight and voltage_limit is None:
        raise ValueError("voltage_weight > 0 needs a voltage_limit [V]")
    penalties = dict(overshoot_weight=overshoot_weight, effort_weight=effort_weight, voltage_weight=voltage_weight,
                     divergence_penalty=divergence_penalty)
    horizon = float(sim_kwargs.get("t_final", DEFAULT_T_FINAL))
    # The streamed metrics need the reference's segments only for step metrics, which no
    # loss term reads: none, so a traced reference works too.
    stream = dict(metrics=LOSS_METRICS, segment_starts=(),
                  voltage_limit=math.inf if voltage_limit is None else float(voltage_limit))

    def loss(arg, params=params):
        gains = gain_map.to_gains(arg) if gain_map is not None else arg
        metrics = evaluate(params, gains, reference, **stream, **sim_kwargs)
        terms = per_plant_loss(metrics, horizon=horizon, **penalties)
        return _aggregate(terms.loss, risk, cvar_alpha), terms

    return loss


def value_and_grad_fn(loss: Callable, mode: str = "reverse") -> Callable:
    """``(theta, params) -> ((value, terms), grad)`` by reverse or forward mode.

    Reverse mode (``jax.value_and_grad``) costs one forward and one backward pass whatever
    the number of gains, and stores the trajectory's residuals (use ``checkpoint=True`` in
    the loss's simulation options for long horizons). Forward mode pushes one tangent per
    free gain through the simulation alongside the primal (``jax.jvp`` vmapped over the
    basis vectors): no stored residuals, cost growing with the number of gains.

    Args:
        loss: from ``make_loss`` with a ``gain_map`` (takes theta (k,)).
        mode: ``"reverse"`` or ``"forward"``.
    """
    if mode not in GRADIENT_MODES:
        raise ValueError(f"gradient mode must be one of {GRADIENT_MODES}, got {mode!r}")
    if mode == "reverse":
        return jax.value_and_grad(loss, has_aux=True)

    def forward(theta, params):
        f = lambda th: loss(th, params)
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        # The primal does not depend on the tangent, so vmap keeps it unbatched (out_axes None).
        value, tangents, terms = jax.vmap(
            lambda v: jax.jvp(f, (theta,), (v,), has_aux=True), out_axes=(None, 0, None)
        )(basis)
        return (value, terms), tangents

    return forward


# --------------------------------------------------------------------------------------
# The optimiser loop
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TuneHistory:
    """One row per optimiser step (the gains *before* that step's update), plus a last row
    for the final gains (loss evaluated, no gradient: ``grad_norm`` NaN).

    Attributes:
        loss: (S+1,) aggregated training loss [rad].
        rmse_mean: (S+1,) mean per-plant RMSE [rad].
        grad_norm: (S+1,) Euclidean norm of d loss / d theta [rad].
        gains: the gains of every row, a ``Gains`` with kp, ki, kd of shape (S+1, 3)
            (``history.gains.kp[k]`` is row k's kp per mode) and the fixed N.
        n_diverged: (S+1,) diverged plants in the training batch.
        wall_time: (S+1,) seconds since the start of ``tune`` (the first includes compiling).
        n_simulations: (S+1,) cumulative closed-loop runs of the batch: a value-and-gradient
            counts as 1 (it is one forward simulation plus its derivative; its cost in
            forward-run equivalents is measured in docs/tuning.md).
    """

    loss: np.ndarray
    rmse_mean: np.ndarray
    grad_norm: np.ndarray
    gains: Gains
    n_diverged: np.ndarray
    wall_time: np.ndarray
    n_simulations: np.ndarray


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What ``tune`` (or ``tune_gradient_free``) returns.

    Attributes:
        gains: the gains with the lowest training loss seen (``Gains``).
        final_gains: the last iterate.
        initial_gains: the starting gains.
        loss: training loss of ``gains`` [rad].
        initial_loss: training loss of ``initial_gains`` [rad].
        history: ``TuneHistory``.
        gain_map: the ``GainMap`` (free gains, parameterisation).
        method: e.g. ``"adam (reverse)"`` or ``"nelder-mead"``.
    """

    gains: Gains
    final_gains: Gains
    initial_gains: Gains
    loss: float
    initial_loss: float
    history: TuneHistory
    gain_map: GainMap
    method: str


def _check_number(fn: str, name: str, value, unit: str, *, lo=None, lo_open=True, hi=None,
                  optional=False) -> None:
    """A concrete finite scalar above ``lo`` (or at it, with ``lo_open=False``) and below
    ``hi``; else a ValueError naming the option and its unit."""
    if value is None and optional:
        return
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{fn}: {name} [{unit}] must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v):
        raise ValueError(f"{fn}: {name} [{unit}] must be a finite number, got {value!r}")
    too_low = lo is not None and (v <= lo if lo_open else v < lo)
    if too_low or (hi is not None and v >= hi):
        if hi is None:
            need = f"{'>' if lo_open else '>='} {lo:g}"
        else:
            need = f"in {'(' if lo_open else '['}{lo:g}, {hi:g})"
        raise ValueError(f"{fn}: {name} [{unit}] must be {need}, got {value!r}")


def _check_int(fn: str, name: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{fn}: {name} must be an int >= {minimum}, got {value!r}")


def _check_loss_options(fn, risk, cvar_alpha, overshoot_weight, effort_weight, voltage_weight, voltage_limit,
                        divergence_penalty, verbose) -> None:
    """The loss options ``tune`` and ``tune_gradient_free`` share, checked before any tracing."""
    if risk not in RISKS:
        raise ValueError(f"{fn}: risk must be one of {RISKS}, got {risk!r}")
    _check_number(fn, "cvar_alpha", cvar_alpha, "-", lo=0.0, lo_open=False, hi=1.0)
    _check_number(fn, "overshoot_weight", overshoot_weight, "-", lo=0.0, lo_open=False)
    _check_number(fn, "effort_weight", effort_weight, "rad/V^2", lo=0.0, lo_open=False)
    _check_number(fn, "voltage_weight", voltage_weight, "rad/V^2", lo=0.0, lo_open=False)
    _check_number(fn, "voltage_limit", voltage_limit, "V", lo=0.0, optional=True)
    if voltage_weight and voltage_limit is None:
        raise ValueError(f"{fn}: voltage_weight > 0 needs a voltage_limit [V]")
    # A penalty <= 0 would make diverging the best thing a plant can do.
    _check_number(fn, "divergence_penalty", divergence_penalty, "rad", lo=0.0)
    _check_int(fn, "verbose", verbose, 0)


def _gains_matrix(g: Gains) -> np.ndarray:
    return np.stack([np.asarray(g.kp), np.asarray(g.ki), np.asarray(g.kd)])


def _gains_from_matrix(m, like: Gains) -> Gains:
    """Gains from (..., 3, 3) matrices (rows kp, ki, kd; columns modes), N from ``like``."""
    dt = jnp.result_type(like.kp)
    m = np.asarray(m)
    return Gains(kp=jnp.asarray(m[..., 0, :], dt), ki=jnp.asarray(m[..., 1, :], dt), kd=jnp.asarray(m[..., 2, :], dt),
                 N=like.N)


def tune(
    params: Params,
    gains0: Optional[Gains] = None,
    reference: Any = None,
    *,
    steps: int = 50,
    optimizer: Optional[optax.GradientTransformation] = None,
    learning_rate: float = 0.05,
    mask: Any = "all",
    parameterization: str = "log",
    gradient: str = "reverse",
    risk: str = "mean",
    cvar_alpha: float = 0.8,
    overshoot_weight: float = 0.0,
    effort_weight: float = 0.0,
    voltage_weight: float = 0.0,
    voltage_limit: Optional[float] = None,
    divergence_penalty: float = 10.0,
    verbose: int = 0,
    callback: Optional[Callable[[int, dict], None]] = None,
    **sim_kwargs: Any,
) -> TuneResult:
    """Minimise a closed-loop loss over the PID gains with an optax optimiser.

    One jitted step runs the simulation of the whole plant batch, the loss, its gradient
    with respect to the free gains (reverse or forward mode) and the optimiser update.

    Args:
        params: ``Params``; a batch of plants on its leaves for robust tuning.
        gains0: starting gains (default ``Gains.default()`` in the dtype of ``params``).
        reference: a jaxsim reference (default ``paper_reference()``).
        steps: optimiser steps.
        optimizer: any ``optax.GradientTransformation`` on theta (default
            ``optax.adam(learning_rate)``).
        learning_rate: for the default optimiser, finite and > 0 (or an optax schedule);
            theta is a log-gain (``"log"``), so 0.05 is a ~5 % gain change per step.
        mask: free gains, see ``gain_mask`` (default all nine).
        parameterization: ``"log"`` or ``"relative"`` (see ``GainMap``).
        gradient: ``"reverse"`` (default) or ``"forward"`` (see ``value_and_grad_fn``).
        risk, cvar_alpha: aggregation over the plant batch (see ``make_loss``).
        overshoot_weight, effort_weight, voltage_weight, voltage_limit,
            divergence_penalty: see ``per_plant_loss``.
        verbose: print progress every ``verbose`` steps (0: silent).
        callback: called as ``callback(step, info)`` after each step with a dict of the
            row just recorded (``loss``, ``rmse_mean``, ``grad_norm``, ``gains`` (a
            ``Gains``), ``n_diverged``, ``wall_time``, ``n_simulations``).
        **sim_kwargs: passed to ``simulate`` (t_final, dt, controller, checkpoint,
            mode_temperature, save_every, contact_law, x0, ...). For reverse mode over
            long horizons pass ``checkpoint=True``.

    Returns:
        ``TuneResult``.

    Raises:
        ValueError: on invalid options, before tracing: ``steps`` not an int >= 0,
            ``learning_rate`` not finite and > 0, ``risk`` / ``gradient`` unknown,
            ``cvar_alpha`` not in [0, 1), a weight not finite and >= 0, ``voltage_limit``
            not finite and > 0, ``divergence_penalty`` not finite and > 0, a bad mask or
            parameterization; then whatever ``simulate`` rejects (dt, t_final, ...).
    """
    _check_int("tune", "steps", steps, 0)
    if not callable(learning_rate):  # an optax schedule is checked by optax
        _check_number("tune", "learning_rate", learning_rate, "theta/step", lo=0.0)
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"tune: gradient mode must be one of {GRADIENT_MODES}, got {gradient!r}")
    _check_loss_options("tune", risk, cvar_alpha, overshoot_weight, effort_weight, voltage_weight, voltage_limit,
                        divergence_penalty, verbose)
    dtype = jnp.result_type(params.m)
    gains0 = Gains.default(dtype) if gains0 is None else gains0
    gmap = make_gain_map(gains0, mask, parameterization)
    reference = paper_reference(dtype=dtype) if reference is None else reference
    _check_simulation(params, gains0, reference, sim_kwargs)
    loss = make_loss(params, reference, gain_map=gmap, risk=risk, cvar_alpha=cvar_alpha,
                     overshoot_weight=overshoot_weight, effort_weight=effort_weight, voltage_weight=voltage_weight,
                     voltage_limit=voltage_limit, divergence_penalty=divergence_penalty, **sim_kwargs)
    vg = value_and_grad_fn(loss, gradient)
    opt = optax.adam(learning_rate) if optimizer is None else optimizer

    @jax.jit
    def step(theta, opt_state, params):
        (value, terms), grad = vg(theta, params)
        updates, opt_state = opt.update(grad, opt_state, theta)
        new_theta = gmap.project(optax.apply_updates(theta, updates))
        return new_theta, opt_state, value, terms, grad

    @jax.jit
    def evaluate(theta, params):
        return loss(theta, params)

    theta = jnp.zeros((gmap.size,), dtype)
    opt_state = opt.init(theta)
    rows = []
    t0 = time.perf_counter()

    def record(k, theta_k, value, terms, gnorm):
        row = dict(
            step=k,
            loss=float(value),
            rmse_mean=float(jnp.mean(terms.rmse)),
            grad_norm=gnorm,
            gains=_gains_matrix(gmap.to_gains(theta_k)),
            n_diverged=int(jnp.sum(terms.diverged)),
            wall_time=time.perf_counter() - t0,
            n_simulations=k + 1,
        )
        rows.append(row)
        if callback is not None:
            callback(k, dict(row, gains=gmap.to_gains(theta_k)))
        if verbose and (k % verbose == 0 or k == steps):
            names = gmap.names
            shown = ", ".join(f"{n}={row['gains'][GAIN_NAMES.index(n[:2]), int(n[2])]:.4g}" for n in names[:4])
            more = " ..." if len(names) > 4 else ""
            print(f"step {k:4d}  loss {row['loss']:.6f} rad  |grad| {gnorm:.3e}  diverged {row['n_diverged']}  "
                  f"[{shown}{more}]  {row['wall_time']:.1f} s", flush=True)

    for k in range(steps):
        new_theta, opt_state, value, terms, grad = step(theta, opt_state, params)
        record(k, theta, value, terms, float(jnp.linalg.norm(grad)))
        theta = new_theta
    value, terms = evaluate(theta, params)
    record(steps, theta, value, terms, float("nan"))

    method = f"{'adam' if optimizer is None else 'optax optimizer'} ({gradient} mode)"
    return _result(rows, gains0, gmap, method)


def _check_simulation(params, gains, reference, sim_kwargs):
    # simulate validates its concrete arguments before tracing; under eval_shape the
    # closed-over values stay concrete and nothing is compiled or run.
    jax.eval_shape(lambda: simulate(params, gains, reference, **sim_kwargs))


def tune_gradient_free(
    params: Params,
    gains0: Optional[Gains] = None,
    reference: Any = None,
    *,
    max_evals: int = 200,
    method: str = "nelder-mead",
    mask: Any = "all",
    parameterization: str = "log",
    initial_step: float = 0.1,
    seed: int = 0,
    risk: str = "mean",
    cvar_alpha: float = 0.8,
    overshoot_weight: float = 0.0,
    effort_weight: float = 0.0,
    voltage_weight: float = 0.0,
    voltage_limit: Optional[float] = None,
    divergence_penalty: float = 10.0,
    verbose: int = 0,
    **sim_kwargs: Any,
) -> TuneResult:
    """The same loss, minimised without gradients: a baseline for ``tune``.

    Every loss evaluation is one batched closed-loop simulation (jitted once).

    Args:
        params, gains0, reference, mask, parameterization, risk, cvar_alpha, penalties,
            **sim_kwargs: as ``tune``.
        max_evals: number of loss evaluations (the budget).
        method: ``"nelder-mead"`` (scipy, initial simplex theta0 + ``initial_step`` e_i,
            adaptive parameters for the dimension) or ``"random"`` (random search:
            Gaussian proposals of standard deviation ``initial_step`` around the best
            point so far, accepted when they improve it).
        initial_step: size of the initial simplex / proposal spread in theta (for
            ``"log"``, 0.1 is a ~10 % gain change).
        seed: random search seed.
        verbose: print progress every ``verbose`` evaluations.

    Returns:
        ``TuneResult`` whose history has one row per evaluation (``grad_norm`` NaN).

    Raises:
        ValueError: on invalid options, before tracing: an unknown ``method``,
            ``max_evals`` not an int >= 1, ``initial_step`` not finite and > 0, ``seed``
            not an int >= 0, and the loss options as ``tune``.
    """
    if method not in ("nelder-mead", "random"):
        raise ValueError(f"tune_gradient_free: method must be 'nelder-mead' or 'random', got {method!r}")
    _check_int("tune_gradient_free", "max_evals", max_evals, 1)
    _check_number("tune_gradient_free", "initial_step", initial_step, "theta", lo=0.0)
    _check_int("tune_gradient_free", "seed", seed, 0)
    _check_loss_options("tune_gradient_free", risk, cvar_alpha, overshoot_weight, effort_weight, voltage_weight,
                        voltage_limit, divergence_penalty, verbose)
    dtype = jnp.result_type(params.m)
    gains0 = Gains.default(dtype) if gains0 is None else gains0
    gmap = make_gain_map(gains0, mask, parameterization)
    reference = paper_reference(dtype=dtype) if reference is None else reference
    _check_simulation(params, gains0, reference, sim_kwargs)
    loss = make_loss(params, reference, gain_map=gmap, risk=risk, cvar_alpha=cvar_alpha,
                     overshoot_weight=overshoot_weight, effort_weight=effort_weight, voltage_weight=voltage_weight,
                     voltage_limit=voltage_limit, divergence_penalty=divergence_penalty, **sim_kwargs)
    evaluate = jax.jit(loss)
    rows = []
    t0 = time.perf_counter()

    def f(theta_np):
        theta = gmap.project(jnp.asarray(theta_np, dtype))
        if len(rows) >= max_evals:
            raise _BudgetSpent
        value, terms = evaluate(theta, params)
        value = float(value)
        rows.append(dict(loss=value, rmse_mean=float(jnp.mean(terms.rmse)), grad_norm=float("nan"),
                         gains=_gains_matrix(gmap.to_gains(theta)), n_diverged=int(jnp.sum(terms.diverged)),
                         wall_time=time.perf_counter() - t0, n_simulations=len(rows) + 1))
        if verbose and len(rows) % verbose == 0:
            best = min(r["loss"] for r in rows)
            print(f"eval {len(rows):5d}  loss {value:.6f} rad  best {best:.6f} rad  {rows[-1]['wall_time']:.1f} s",
                  flush=True)
        return value if math.isfinite(value) else float(divergence_penalty)

    k = gmap.size
    x0 = np.zeros(k)
    try:
        if method == "nelder-mead":
            from scipy.optimize import minimize

            simplex = np.vstack([x0, x0 + initial_step * np.eye(k)])
            minimize(f, x0, method="Nelder-Mead",
                     options=dict(initial_simplex=simplex, maxfev=max_evals, adaptive=True, xatol=1e-8, fatol=1e-12))
        else:
            rng = np.random.default_rng(seed)
            best_x, best_f = x0, f(x0)
            while True:
                cand = best_x + initial_step * rng.standard_normal(k)
                fc = f(cand)
                if fc < best_f:
                    best_x, best_f = cand, fc
    except _BudgetSpent:
        pass

    return _result(rows, gains0, gmap, method)


def _result(rows, gains0, gmap, method) -> "TuneResult":
    """A TuneResult from the per-evaluation history rows; the best finite loss wins."""
    cols = {name: np.asarray([r[name] for r in rows]) for name in
            ("loss", "rmse_mean", "grad_norm", "gains", "n_diverged", "wall_time", "n_simulations")}
    matrices = cols.pop("gains")
    hist = TuneHistory(gains=_gains_from_matrix(matrices, gains0), **cols)
    best = int(np.argmin(np.where(np.isfinite(hist.loss), hist.loss, np.inf)))
    return TuneResult(
        gains=_gains_from_matrix(matrices[best], gains0),
        final_gains=_gains_from_matrix(matrices[-1], gains0),
        initial_gains=gains0,
        loss=float(hist.loss[best]),
        initial_loss=float(hist.loss[0]),
        history=hist,
        gain_map=gmap,
        method=method,
    )


class _BudgetSpent(Exception):
    pass
