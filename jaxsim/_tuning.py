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

The tuners, all returning a ``TuneResult`` whose ``TuneHistory`` has the same columns
(wall and process CPU time after compilation, and the cost in forward-run equivalents):

* ``tune``: any optax optimiser (Adam by default) on reverse- or forward-mode gradients.
* ``tune_lbfgs``: optax's L-BFGS with its zoom line search (strong Wolfe conditions),
  value and gradient by reverse mode.
* ``tune_levenberg_marquardt``: the RMSE is a sum of squares, so Gauss-Newton with
  Levenberg-Marquardt damping on the residual vector (the sampled tracking errors of
  every training plant) with its Jacobian by forward mode, one tangent per free gain.
* ``tune_gradient_free``: Nelder-Mead (scipy), random search, CMA-ES (pycma, optional).

Robustness constraint: ``margin_weight > 0`` adds, for every mode loop linearised at the
upright equilibrium (``jaxsim._margins``), margin_weight * (max(0, PM_min - PM)^2 +
max(0, Ms - Ms_max)^2), with the phase margin PM [deg] and the peak sensitivity Ms
computed differentiably in the gains.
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

from ._margins import margin_penalty, margin_plants, mode_margins
from ._metrics import cvar
from ._params import Gains, Params
from ._signals import paper_reference
from ._adjoint import ADJOINT_METRICS
from ._evaluate import adjoint_unsupported, evaluate
from ._simulate import DEFAULT_T_FINAL, FRICTION_FIELDS, Trajectory, _friction_set, simulate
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
    "tune_lbfgs",
    "tune_levenberg_marquardt",
    "make_residuals",
    "tune_gradient_free",
    "GRADIENT_FREE_METHODS",
    "forward_run_time",
]

# Row order of the (3, 3) gain matrix used throughout: rows kp, ki, kd; columns mode 0, 1, 2.
GAIN_NAMES = ("kp", "ki", "kd")
RISKS = ("mean", "cvar", "max")
PARAMETERIZATIONS = ("log", "relative")
GRADIENT_MODES = ("reverse", "forward")
LOSS_GRADIENTS = ("auto", "adjoint", "autodiff")
GRADIENT_FREE_METHODS = ("nelder-mead", "random", "cma-es")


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
        # replace, not a new Gains: the controller's other fields (N and whatever the
        # compensation schemes add) keep gains0's values and array types.
        return dataclasses.replace(self.gains0, kp=g[0], ki=g[1], kd=g[2])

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
        phase_margin: (M,) the mode loops' phase margins [deg] when the loss has the
            margin constraint (``make_loss(margin_weight > 0)``), else None. Not per plant:
            the loops are linearised on one (nominal) plant.
        sensitivity_peak: (M,) their peak sensitivities Ms [-], or None.
        margin_penalty: () the unweighted margin penalty [deg^2 + 1], or None.
    """

    loss: jax.Array
    rmse: jax.Array
    overshoot: jax.Array
    effort: jax.Array
    voltage: jax.Array
    diverged: jax.Array
    phase_margin: Any = None
    sensitivity_peak: Any = None
    margin_penalty: Any = None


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
    margin_weight: float = 0.0,
    min_phase_margin: float = 30.0,
    max_sensitivity: float = 2.0,
    margin_params: Optional[Params] = None,
    gradient: str = "auto",
    switch_times: bool = False,
    **sim_kwargs: Any,
) -> Callable:
    """The closed-loop loss as a pure function, ready for ``jax.grad`` / ``jax.jit``.

    loss = risk(per-plant losses) + margin_weight * margin penalty, where the margin
    penalty (``jaxsim.tuning.margin_penalty``) is the sum over the three mode loops of
    max(0, min_phase_margin - PM)^2 + max(0, Ms - max_sensitivity)^2, PM in degrees, on
    the linearised mode plants (``mode_plant``) of ``margin_params``. PM and Ms are
    differentiable functions of the gains (``jaxsim.tuning.mode_margins``).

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
        margin_weight: weight of the margin penalty [rad per deg^2] (0: no constraint,
            the default; the margins are then not computed).
        min_phase_margin: PM_min of every mode loop [deg], in (0, 180) (default 30).
        max_sensitivity: Ms_max of every mode loop [-], > 1 (default 2, 6 dB).
        margin_params: concrete ``Params`` whose mode plants carry the constraint
            (default ``params``; a batch is reduced to its nominal plant, the median of
            each batched leaf, ``jaxsim.tuning.nominal_params``). Fixed when the loss is
            built: a ``params`` passed to the loss later does not move it.
        gradient: how reverse mode differentiates the runs: ``"adjoint"`` (the
            hand-written adjoint of ``evaluate(gradient="adjoint")``, several times cheaper;
            for a loss of RMSE alone, no overshoot, effort or voltage term, and the options
            it covers, ``jaxsim._adjoint``), ``"autodiff"`` (JAX's own derivatives) or
            ``"auto"`` (default: the adjoint wherever it applies). Forward mode
            (``value_and_grad_fn(mode="forward")``) always uses JAX's derivatives.
        switch_times: add the mode switches' timing to the adjoint's gradient
            (``evaluate(switch_times=True)``): the gradient of the continuous-time loss,
            within 0.55 % of the event-located truth on the 20 s paper run with
            back-calculation (1.02 % without), about 20 % more backward time. Needs the
            adjoint (an RMSE-only loss, the options it covers); reverse mode only.
        **sim_kwargs: passed to ``simulate`` (t_final, dt, controller, checkpoint,
            mode_temperature, save_every, contact_law, x0, ...). The loss streams its
            metrics through the run (``jaxsim.evaluate``): no trajectory is stored.

    Returns:
        ``loss(arg, params=params) -> (scalar, LossTerms)``; ``params`` may be replaced by
        another batch of the same shapes without retracing a jitted caller.
        ``loss.autodiff`` is the same loss with JAX's own derivatives (for forward mode).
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
    _check_margin_options("make_loss", margin_weight, min_phase_margin, max_sensitivity)
    # The linearised plants are constants of the loss: computed once, here.
    plants = margin_plants(params if margin_params is None else margin_params) if margin_weight else None
    penalties = dict(overshoot_weight=overshoot_weight, effort_weight=effort_weight, voltage_weight=voltage_weight,
                     divergence_penalty=divergence_penalty)
    horizon = float(sim_kwargs.get("t_final", DEFAULT_T_FINAL))
    # The streamed metrics need the reference's segments only for step metrics, which no
    # loss term reads: none, so a traced reference works too.
    stream = dict(metrics=LOSS_METRICS, segment_starts=(),
                  voltage_limit=math.inf if voltage_limit is None else float(voltage_limit))

    if gradient not in LOSS_GRADIENTS:
        raise ValueError(f"gradient must be one of {LOSS_GRADIENTS}, got {gradient!r}")
    rmse_only = not (overshoot_weight or effort_weight or voltage_weight)
    if gradient == "adjoint" and not rmse_only:
        raise ValueError("gradient='adjoint' needs a loss of RMSE alone (overshoot_weight, effort_weight and "
                         "voltage_weight 0); use gradient='auto' or 'autodiff'")
    if switch_times and (gradient == "autodiff" or not rmse_only):
        raise ValueError("switch_times=True is a term of the adjoint: it needs gradient='auto' or 'adjoint' and a "
                         "loss of RMSE alone (overshoot_weight, effort_weight and voltage_weight 0)")

    # Friction is decided on the plants the loss is built with: a jitted caller passes them
    # traced, and a traced program would otherwise compute friction torques of zero (the
    # forward run 1.3-1.6x slower; jaxsim._simulate.static_features). Plants passed later
    # that have friction where these have none: a ValueError when concrete, NaN when traced.
    friction = _friction_set(params)
    run_options = dict(sim_kwargs, _features=(friction, True))

    def metrics_of(params, gains, use):
        if use == "auto":
            why = adjoint_unsupported(params, gains, reference, **run_options) if rmse_only else "a penalty term"
            if why is not None and switch_times:
                raise ValueError(f"switch_times=True needs the adjoint, which does not cover {why}")
            use = "adjoint" if why is None else "autodiff"
        if use == "adjoint":
            return evaluate(params, gains, reference, metrics=ADJOINT_METRICS, gradient="adjoint",
                            switch_times=switch_times, **run_options)
        return evaluate(params, gains, reference, **stream, **run_options)

    def build(use):
        def loss(arg, params=params):
            gains = gain_map.to_gains(arg) if gain_map is not None else arg
            terms = per_plant_loss(metrics_of(params, gains, use), horizon=horizon, **penalties)
            value = _aggregate(terms.loss, risk, cvar_alpha)
            if not friction:  # the runs left friction out: plants with friction get NaN, not a wrong loss
                has = sum(jnp.any(jnp.asarray(getattr(params, f)) != 0) for f in FRICTION_FIELDS)
                value = jnp.where(has > 0, jnp.nan, value)
            if plants is not None:
                m = mode_margins(plants, gains)
                pen = margin_penalty(m, min_phase_margin, max_sensitivity)
                value = value + margin_weight * pen
                terms = terms._replace(phase_margin=m.phase_margin, sensitivity_peak=m.sensitivity_peak,
                                       margin_penalty=pen)
            return value, terms

        return loss

    loss = build(gradient)
    loss.switch_times = bool(switch_times)
    # The same loss with JAX's own derivatives, for forward mode (jax.jvp cannot pass
    # through the adjoint's custom VJP): value_and_grad_fn(loss, "forward") uses it.
    loss.autodiff = build("autodiff")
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

    if getattr(loss, "switch_times", False):
        raise ValueError("forward mode has no switch-time term (make_loss(switch_times=True)); use mode='reverse'")
    autodiff = getattr(loss, "autodiff", loss)  # make_loss's loss: its JAX-derivative twin

    def forward(theta, params):
        f = lambda th: autodiff(th, params)
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        # The primal does not depend on the tangent, so vmap keeps it unbatched (out_axes None).
        value, tangents, terms = jax.vmap(
            lambda v: jax.jvp(f, (theta,), (v,), has_aux=True), out_axes=(None, 0, None)
        )(basis)
        return (value, terms), tangents

    return forward


# --------------------------------------------------------------------------------------
# Results, histories, option checks
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TuneHistory:
    """One row per evaluated point, the same columns for every tuner.

    ``tune`` and ``tune_lbfgs``: one row per optimiser step (the gains *before* that step's
    update) plus a last row for the final gains (``grad_norm`` NaN there).
    ``tune_levenberg_marquardt``: the starting point, then every trial point, accepted or
    not (``grad_norm`` NaN for rejected ones). ``tune_gradient_free``: one row per loss
    evaluation (``grad_norm`` NaN).

    Attributes:
        loss: (R,) training loss of the row's gains [rad] (``make_loss``'s value; for
            Levenberg-Marquardt the same number computed from its residuals).
        rmse_mean: (R,) mean per-plant RMSE [rad] (NaN where the tuner does not see it:
            the L-BFGS line search returns values only).
        grad_norm: (R,) Euclidean norm of the gradient the tuner used [rad per unit theta;
            Levenberg-Marquardt: of its own objective, the mean square error, rad^2].
        gains: the gains of every row, a ``Gains`` with kp, ki, kd of shape (R, 3)
            (``history.gains.kp[k]`` is row k's kp per mode) and the fixed other fields.
        n_diverged: (R,) diverged plants in the training batch (-1: not seen).
        wall_time: (R,) wall-clock seconds since the tuner started iterating (after
            compiling; the compile time is ``TuneResult.compile_time``).
        n_simulations: (R,) cumulative closed-loop runs of the batch: a forward run, a
            value-and-gradient and a Jacobian each count 1 (``cost`` weighs them).
        cpu_time: (R,) process CPU seconds (all threads, ``time.process_time``) since the
            tuner started iterating: the budget ``max_time`` is in these.
        cost: (R,) ``cpu_time`` in forward-run equivalents: divided by the CPU time of one
            batched forward evaluation of the loss (``TuneResult.info["forward_time"]``).
        margin_penalty: (R,) the unweighted margin penalty [deg^2 + 1] (NaN where the loss
            has no margin constraint or the tuner does not see it).
    """

    loss: np.ndarray
    rmse_mean: np.ndarray
    grad_norm: np.ndarray
    gains: Gains
    n_diverged: np.ndarray
    wall_time: np.ndarray
    n_simulations: np.ndarray
    cpu_time: np.ndarray
    cost: np.ndarray
    margin_penalty: np.ndarray


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What every tuner returns.

    Attributes:
        gains: the gains with the lowest training loss seen (``Gains``).
        final_gains: the last row's gains.
        initial_gains: the starting gains.
        loss: training loss of ``gains`` [rad].
        initial_loss: training loss of ``initial_gains`` [rad].
        history: ``TuneHistory``.
        gain_map: the ``GainMap`` (free gains, parameterisation).
        method: e.g. ``"adam (reverse mode)"``, ``"lbfgs"``, ``"levenberg-marquardt"``,
            ``"nelder-mead"``, ``"cma-es"``.
        compile_time: wall seconds spent compiling before the first row [s].
        stop_reason: why the tuner stopped (``"steps"``, ``"max_time"``, ``"max_evals"``,
            ``"gtol"``, ``"xtol"``, ``"ftol"``, ``"damping"``, ``"line search"``,
            ``"converged"``).
        info: tuner-specific numbers (``forward_time`` [s of CPU per forward run], and e.g.
            the Levenberg-Marquardt damping history, the L-BFGS line-search counts).
    """

    gains: Gains
    final_gains: Gains
    initial_gains: Gains
    loss: float
    initial_loss: float
    history: TuneHistory
    gain_map: GainMap
    method: str
    compile_time: float = math.nan
    stop_reason: str = ""
    info: dict = dataclasses.field(default_factory=dict)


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


def _check_margin_options(fn, margin_weight, min_phase_margin, max_sensitivity) -> None:
    _check_number(fn, "margin_weight", margin_weight, "rad/deg^2", lo=0.0, lo_open=False)
    _check_number(fn, "min_phase_margin", min_phase_margin, "deg", lo=0.0, hi=180.0)
    # Ms >= 1 for every strictly proper loop (|S| -> 1 at high frequency).
    _check_number(fn, "max_sensitivity", max_sensitivity, "-", lo=1.0)


def _check_loss_options(fn, risk, cvar_alpha, overshoot_weight, effort_weight, voltage_weight, voltage_limit,
                        divergence_penalty, verbose, margin_weight=0.0, min_phase_margin=30.0,
                        max_sensitivity=2.0) -> None:
    """The loss options the tuners share, checked before any tracing."""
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
    _check_margin_options(fn, margin_weight, min_phase_margin, max_sensitivity)
    _check_int(fn, "verbose", verbose, 0)


def _check_budget(fn, max_time, forward_time) -> None:
    _check_number(fn, "max_time", max_time, "s of CPU time", lo=0.0, optional=True)
    _check_number(fn, "forward_time", forward_time, "s of CPU time", lo=0.0, optional=True)


def _gains_matrix(g: Gains) -> np.ndarray:
    return np.stack([np.asarray(g.kp), np.asarray(g.ki), np.asarray(g.kd)])


def _gains_from_matrix(m, like: Gains) -> Gains:
    """Gains from (..., 3, 3) matrices (rows kp, ki, kd; columns modes), N from ``like``."""
    dt = jnp.result_type(like.kp)
    m = np.asarray(m)
    return dataclasses.replace(like, kp=jnp.asarray(m[..., 0, :], dt), ki=jnp.asarray(m[..., 1, :], dt),
                               kd=jnp.asarray(m[..., 2, :], dt))


def _check_simulation(params, gains, reference, sim_kwargs):
    # simulate validates its concrete arguments before tracing; under eval_shape the
    # closed-over values stay concrete and nothing is compiled or run.
    jax.eval_shape(lambda: simulate(params, gains, reference, **sim_kwargs))


def _setup(params, gains0, reference, mask, parameterization, sim_kwargs):
    """dtype, starting gains, gain map and reference of a tuner (validated)."""
    dtype = jnp.result_type(params.m)
    gains0 = Gains.default(dtype) if gains0 is None else gains0
    gmap = make_gain_map(gains0, mask, parameterization)
    reference = paper_reference(dtype=dtype) if reference is None else reference
    _check_simulation(params, gains0, reference, sim_kwargs)
    return dtype, gains0, gmap, reference


def _checked_loss(fn, params, gains0, reference, mask, parameterization, sim_kwargs, *, max_time, forward_time,
                  risk, cvar_alpha, overshoot_weight, effort_weight, voltage_weight, voltage_limit,
                  divergence_penalty, verbose, margin_weight, min_phase_margin, max_sensitivity, margin_params,
                  switch_times=False):
    """A loss-based tuner's shared set-up: its loss and budget options checked (before any
    tracing), then ``_setup`` and ``make_loss``. Returns (dtype, gains0, gain map, reference, loss)."""
    _check_loss_options(fn, risk, cvar_alpha, overshoot_weight, effort_weight, voltage_weight, voltage_limit,
                        divergence_penalty, verbose, margin_weight, min_phase_margin, max_sensitivity)
    _check_budget(fn, max_time, forward_time)
    dtype, gains0, gmap, reference = _setup(params, gains0, reference, mask, parameterization, sim_kwargs)
    loss = make_loss(params, reference, gain_map=gmap, risk=risk, cvar_alpha=cvar_alpha,
                     overshoot_weight=overshoot_weight, effort_weight=effort_weight, voltage_weight=voltage_weight,
                     voltage_limit=voltage_limit, divergence_penalty=divergence_penalty, margin_weight=margin_weight,
                     min_phase_margin=min_phase_margin, max_sensitivity=max_sensitivity,
                     margin_params=margin_params, switch_times=switch_times, **sim_kwargs)
    return dtype, gains0, gmap, reference, loss


def forward_run_time(fn: Callable, *args, repeats: int = 3) -> float:
    """Process CPU time of one call of ``fn(*args)`` [s], the median of ``repeats`` calls.

    ``fn`` should already be compiled (the tuners pass their compiled forward loss). This is
    the unit of ``TuneHistory.cost``; pass the same number as ``forward_time`` to several
    tuners to put their costs on one scale.
    """
    times = []
    for _ in range(repeats):
        c0 = time.process_time()
        jax.block_until_ready(fn(*args))
        times.append(time.process_time() - c0)
    return float(np.median(times))


class _Recorder:
    """History rows, progress lines and the callback, shared by the tuners.

    The clocks start at ``start()`` (after compiling); every row reads both. Gains are
    recorded from theta in numpy: a row must cost nothing next to a forward run (~30 ms
    for 16 plants over 20 s), and a few host-side JAX dispatches per row would not.
    """

    def __init__(self, gmap: GainMap, forward_time: float, verbose: int, callback, unit: str = "step"):
        self.gmap, self.forward_time, self.verbose, self.callback, self.unit = gmap, forward_time, verbose, callback, unit
        self.rows = []
        self._m0 = np.asarray(gmap.matrix0(), float)
        self._idx = np.nonzero(gmap.mask)

    def start(self):
        self.cpu0, self.wall0 = time.process_time(), time.perf_counter()

    def cpu(self) -> float:
        return time.process_time() - self.cpu0

    def matrix(self, theta) -> np.ndarray:
        th = np.asarray(theta, float)
        m = self._m0.copy()
        m[self._idx] = self._m0[self._idx] * (np.exp(th) if self.gmap.parameterization == "log" else 1.0 + th)
        return m

    def add(self, theta, loss, *, rmse_mean=math.nan, grad_norm=math.nan, n_diverged=-1, n_simulations,
            margin_penalty=math.nan, force_print=False) -> dict:
        cpu = self.cpu()
        row = dict(step=len(self.rows), loss=float(loss), rmse_mean=float(rmse_mean), grad_norm=float(grad_norm),
                   gains=self.matrix(theta), n_diverged=int(n_diverged), wall_time=time.perf_counter() - self.wall0,
                   n_simulations=int(n_simulations), cpu_time=cpu, cost=cpu / self.forward_time,
                   margin_penalty=float(margin_penalty))
        self.rows.append(row)
        if self.callback is not None:
            self.callback(row["step"], dict(row, gains=_gains_from_matrix(row["gains"], self.gmap.gains0)))
        k = row["step"]
        if self.verbose and (k % self.verbose == 0 or force_print):
            best = min(r["loss"] for r in self.rows)
            names = self.gmap.names
            shown = ", ".join(f"{n}={row['gains'][GAIN_NAMES.index(n[:2]), int(n[2])]:.4g}" for n in names[:4])
            more = " ..." if len(names) > 4 else ""
            print(f"{self.unit} {k:5d}  loss {row['loss']:.6f} rad  best {best:.6f}  |grad| {row['grad_norm']:.3e}  "
                  f"[{shown}{more}]  cpu {cpu:.1f} s = {row['cost']:.0f} runs", flush=True)
        return row


def _summary(terms: LossTerms) -> jax.Array:
    """(3,) [mean RMSE, diverged count, margin penalty (NaN: none)], computed where the loss is.

    Inside the compiled call: reducing the LossTerms on the host would cost a few JAX
    dispatches per history row, a few % of a short forward run.
    """
    pen = jnp.nan if terms.margin_penalty is None else terms.margin_penalty
    return jnp.stack([jnp.mean(terms.rmse), jnp.sum(terms.diverged).astype(terms.rmse.dtype),
                      jnp.asarray(pen, terms.rmse.dtype)])


def _terms_row(summary) -> dict:
    """The history columns of a ``_summary`` (host floats)."""
    s = np.asarray(summary, float)
    return dict(rmse_mean=s[0], n_diverged=int(s[1]), margin_penalty=s[2])


def _with_summary(loss: Callable) -> Callable:
    """``loss`` returning ``(value, _summary(terms))``."""
    def f(theta, params):
        value, terms = loss(theta, params)
        return value, _summary(terms)

    return f


def _result(rows, gains0, gmap, method, *, compile_time=math.nan, stop_reason="", info=None) -> TuneResult:
    """A TuneResult from the history rows; the best finite loss wins."""
    cols = {name: np.asarray([r[name] for r in rows]) for name in
            ("loss", "rmse_mean", "grad_norm", "gains", "n_diverged", "wall_time", "n_simulations", "cpu_time",
             "cost", "margin_penalty")}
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
        compile_time=float(compile_time),
        stop_reason=stop_reason,
        info=dict(info or {}),
    )


def _compile(fn, *args):
    """Ahead-of-time compile of ``jax.jit(fn)`` for ``args``: the compiled callable."""
    return jax.jit(fn).lower(*args).compile()


# --------------------------------------------------------------------------------------
# First-order: any optax optimiser
# --------------------------------------------------------------------------------------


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
    switch_times: bool = False,
    risk: str = "mean",
    cvar_alpha: float = 0.8,
    overshoot_weight: float = 0.0,
    effort_weight: float = 0.0,
    voltage_weight: float = 0.0,
    voltage_limit: Optional[float] = None,
    divergence_penalty: float = 10.0,
    margin_weight: float = 0.0,
    min_phase_margin: float = 30.0,
    max_sensitivity: float = 2.0,
    margin_params: Optional[Params] = None,
    max_time: Optional[float] = None,
    forward_time: Optional[float] = None,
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
        steps: optimiser steps (at most).
        optimizer: any ``optax.GradientTransformation`` on theta (default
            ``optax.adam(learning_rate)``).
        learning_rate: for the default optimiser, finite and > 0 (or an optax schedule);
            theta is a log-gain (``"log"``), so 0.05 is a ~5 % gain change per step.
        mask: free gains, see ``gain_mask`` (default all nine).
        parameterization: ``"log"`` or ``"relative"`` (see ``GainMap``).
        gradient: ``"reverse"`` (default) or ``"forward"`` (see ``value_and_grad_fn``).
        switch_times: add the mode switches' timing to the reverse-mode gradient
            (``make_loss(switch_times=True)``; the adjoint's options only).
        risk, cvar_alpha: aggregation over the plant batch (see ``make_loss``).
        overshoot_weight, effort_weight, voltage_weight, voltage_limit,
            divergence_penalty: see ``per_plant_loss``.
        margin_weight, min_phase_margin, max_sensitivity, margin_params: the robustness
            constraint (see ``make_loss``; off by default).
        max_time: CPU-time budget [s of process CPU time, after compiling]; the tuner
            stops before a step once it is spent (default: none).
        forward_time: the CPU time of one forward evaluation of the loss [s], the unit of
            ``history.cost`` (default: measured, ``forward_run_time``).
        verbose: print progress every ``verbose`` steps (0: silent).
        callback: called as ``callback(row, info)`` after each history row with the
            row's columns (``loss``, ``rmse_mean``, ``grad_norm``, ``gains`` (a
            ``Gains``), ``n_diverged``, ``wall_time``, ``cpu_time``, ``cost``, ...).
        **sim_kwargs: passed to ``simulate`` (t_final, dt, controller, checkpoint,
            mode_temperature, save_every, contact_law, x0, ...). For reverse mode over
            long horizons pass ``checkpoint=True``.

    Returns:
        ``TuneResult``.

    Raises:
        ValueError: on invalid options, before tracing: ``steps`` not an int >= 0,
            ``learning_rate`` not finite and > 0, ``risk`` / ``gradient`` unknown,
            ``cvar_alpha`` not in [0, 1), a weight not finite and >= 0, ``voltage_limit``
            not finite and > 0, ``divergence_penalty`` not finite and > 0,
            ``min_phase_margin`` not in (0, 180), ``max_sensitivity`` not > 1,
            ``max_time`` / ``forward_time`` not > 0, a bad mask or parameterization; then
            whatever ``simulate`` rejects (dt, t_final, ...).
    """
    _check_int("tune", "steps", steps, 0)
    if not callable(learning_rate):  # an optax schedule is checked by optax
        _check_number("tune", "learning_rate", learning_rate, "theta/step", lo=0.0)
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"tune: gradient mode must be one of {GRADIENT_MODES}, got {gradient!r}")
    dtype, gains0, gmap, reference, loss = _checked_loss(
        "tune", params, gains0, reference, mask, parameterization, sim_kwargs, max_time=max_time, forward_time=forward_time,
        risk=risk, cvar_alpha=cvar_alpha, overshoot_weight=overshoot_weight, effort_weight=effort_weight,
        voltage_weight=voltage_weight, voltage_limit=voltage_limit, divergence_penalty=divergence_penalty,
        verbose=verbose, margin_weight=margin_weight, min_phase_margin=min_phase_margin,
        max_sensitivity=max_sensitivity, margin_params=margin_params, switch_times=switch_times)
    vg = value_and_grad_fn(loss, gradient)
    opt = optax.adam(learning_rate) if optimizer is None else optimizer

    def step(theta, opt_state, params):
        (value, terms), grad = vg(theta, params)
        updates, opt_state = opt.update(grad, opt_state, theta)
        new_theta = gmap.project(optax.apply_updates(theta, updates))
        return new_theta, opt_state, value, _summary(terms), jnp.linalg.norm(grad)

    theta = jnp.zeros((gmap.size,), dtype)
    opt_state = opt.init(theta)
    w0 = time.perf_counter()
    step_c = _compile(step, theta, opt_state, params)
    eval_c = _compile(_with_summary(loss), theta, params)
    compile_time = time.perf_counter() - w0
    unit = forward_run_time(eval_c, theta, params) if forward_time is None else float(forward_time)
    rec = _Recorder(gmap, unit, verbose, callback)
    rec.start()
    stop = "steps"
    for k in range(steps):
        if max_time is not None and rec.cpu() >= max_time:
            stop = "max_time"
            break
        new_theta, opt_state, value, terms, gnorm = step_c(theta, opt_state, params)
        rec.add(theta, value, grad_norm=float(gnorm), n_simulations=k + 1, **_terms_row(terms))
        theta = new_theta
    value, terms = eval_c(theta, params)
    rec.add(theta, value, n_simulations=len(rec.rows) + 1, force_print=True, **_terms_row(terms))
    method = f"{'adam' if optimizer is None else 'optax optimizer'} ({gradient} mode)"
    return _result(rec.rows, gains0, gmap, method, compile_time=compile_time, stop_reason=stop,
                   info=dict(forward_time=unit))


# --------------------------------------------------------------------------------------
# Quasi-Newton: L-BFGS with a zoom line search (optax)
# --------------------------------------------------------------------------------------


def tune_lbfgs(
    params: Params,
    gains0: Optional[Gains] = None,
    reference: Any = None,
    *,
    steps: int = 50,
    memory_size: int = 10,
    max_linesearch_steps: int = 20,
    gtol: float = 1e-9,
    mask: Any = "all",
    switch_times: bool = False,
    risk: str = "mean",
    cvar_alpha: float = 0.8,
    overshoot_weight: float = 0.0,
    effort_weight: float = 0.0,
    voltage_weight: float = 0.0,
    voltage_limit: Optional[float] = None,
    divergence_penalty: float = 10.0,
    margin_weight: float = 0.0,
    min_phase_margin: float = 30.0,
    max_sensitivity: float = 2.0,
    margin_params: Optional[Params] = None,
    max_time: Optional[float] = None,
    forward_time: Optional[float] = None,
    verbose: int = 0,
    callback: Optional[Callable[[int, dict], None]] = None,
    **sim_kwargs: Any,
) -> TuneResult:
    """Minimise the closed-loop loss with L-BFGS and a zoom line search (``optax.lbfgs``).

    Each iteration: the L-BFGS direction from the last ``memory_size`` steps and gradient
    changes, then optax's zoom line search (Nocedal and Wright, Algorithms 3.5 / 3.6) for a
    step length satisfying the strong Wolfe conditions (sufficient decrease, slope
    reduced to 0.9 of its initial size), first trying the full quasi-Newton step. Every
    line-search trial is one value-and-gradient by reverse mode through ``make_loss``; the
    value and gradient at the accepted point are reused for the next direction. The
    whole iteration (direction, line search, its simulations) is one compiled call.

    The gains are log-gains (``parameterization="log"``, unconstrained: any step keeps
    every gain's sign), so the line search needs no projection.

    Args:
        params, gains0, reference, mask, switch_times, loss options, margin options, max_time,
            forward_time, verbose, callback, **sim_kwargs: as ``tune``. For long
            horizons pass ``checkpoint=True`` (reverse mode).
        steps: L-BFGS iterations (at most); each costs ``info["linesearch_steps"][k]``
            value-and-gradients.
        memory_size: pairs of past updates kept (optax's ``memory_size``).
        max_linesearch_steps: trials per line search.
        gtol: stop when the gradient norm falls below this [rad per unit theta].

    Returns:
        ``TuneResult`` (method ``"lbfgs"``); history rows per iteration, ``rmse_mean``,
        ``n_diverged`` and ``margin_penalty`` filled only at the first and last rows (the
        line search returns values, not the loss terms). ``info["linesearch_steps"]``:
        trials per iteration.

    Raises:
        ValueError: as ``tune``; ``steps`` not an int >= 0, ``memory_size`` or
            ``max_linesearch_steps`` not an int >= 1, ``gtol`` not >= 0.
    """
    _check_int("tune_lbfgs", "steps", steps, 0)
    _check_int("tune_lbfgs", "memory_size", memory_size, 1)
    _check_int("tune_lbfgs", "max_linesearch_steps", max_linesearch_steps, 1)
    _check_number("tune_lbfgs", "gtol", gtol, "rad", lo=0.0, lo_open=False)
    dtype, gains0, gmap, reference, loss = _checked_loss(
        "tune_lbfgs", params, gains0, reference, mask, "log", sim_kwargs, max_time=max_time, forward_time=forward_time,
        risk=risk, cvar_alpha=cvar_alpha, overshoot_weight=overshoot_weight, effort_weight=effort_weight,
        voltage_weight=voltage_weight, voltage_limit=voltage_limit, divergence_penalty=divergence_penalty,
        verbose=verbose, margin_weight=margin_weight, min_phase_margin=min_phase_margin,
        max_sensitivity=max_sensitivity, margin_params=margin_params, switch_times=switch_times)
    # initial_guess_strategy "one": try the full quasi-Newton step first (optax's advice for L-BFGS).
    opt = optax.lbfgs(memory_size=memory_size, linesearch=optax.scale_by_zoom_linesearch(
        max_linesearch_steps=max_linesearch_steps, initial_guess_strategy="one"))

    def first(theta, plants):
        (value, terms), grad = jax.value_and_grad(loss, has_aux=True)(theta, plants)
        return value, _summary(terms), grad

    def step(theta, state, value, grad, plants):
        updates, state = opt.update(grad, state, theta, value=value, grad=grad,
                                    value_fn=lambda th: loss(th, plants)[0])
        new_theta = optax.apply_updates(theta, updates)
        # The line search's last value and gradient belong to the accepted point.
        new_value = optax.tree_utils.tree_get(state, "value")
        new_grad = optax.tree_utils.tree_get(state, "grad")
        n_ls = optax.tree_utils.tree_get(state, "num_linesearch_steps")
        return new_theta, state, new_value, new_grad, n_ls

    theta = jnp.zeros((gmap.size,), dtype)
    state = opt.init(theta)
    w0 = time.perf_counter()
    first_c = _compile(first, theta, params)
    value0 = jnp.zeros((), dtype)
    step_c = _compile(step, theta, state, value0, theta, params)
    if forward_time is None:
        eval_c = _compile(_with_summary(loss), theta, params)
    else:  # no forward program needed: the last row's terms come from a value-and-gradient
        eval_c = lambda th, p: first_c(th, p)[:2]
    compile_time = time.perf_counter() - w0
    unit = forward_run_time(eval_c, theta, params) if forward_time is None else float(forward_time)
    rec = _Recorder(gmap, unit, verbose, callback)
    rec.start()
    value, terms, grad = first_c(theta, params)
    n_sim, ls_steps, stop = 1, [], "steps"
    gnorm = float(jnp.linalg.norm(grad))
    rec.add(theta, value, grad_norm=gnorm, n_simulations=n_sim, **_terms_row(terms))
    for k in range(steps):
        if gnorm <= gtol:
            stop = "gtol"
            break
        if max_time is not None and rec.cpu() >= max_time:
            stop = "max_time"
            break
        new_theta, state, value, grad, n_ls = step_c(theta, state, value, grad, params)
        n_sim += int(n_ls)
        ls_steps.append(int(n_ls))
        moved = bool(jnp.any(new_theta != theta))
        theta = new_theta
        gnorm = float(jnp.linalg.norm(grad))
        rec.add(theta, value, grad_norm=gnorm, n_simulations=n_sim)
        if not moved:  # the line search found no step that decreases the loss
            stop = "line search"
            break
    if len(rec.rows) > 1:
        # The last row's loss terms, for the record (one forward run, not counted).
        _, terms = eval_c(theta, params)
        rec.rows[-1].update(_terms_row(terms))
    return _result(rec.rows, gains0, gmap, "lbfgs", compile_time=compile_time, stop_reason=stop,
                   info=dict(forward_time=unit, linesearch_steps=np.asarray(ls_steps, int)))


# --------------------------------------------------------------------------------------
# Gauss-Newton / Levenberg-Marquardt on the tracking residuals
# --------------------------------------------------------------------------------------


def make_residuals(
    params: Params,
    reference: Any = None,
    *,
    gain_map: GainMap,
    divergence_penalty: float = 10.0,
    margin_weight: float = 0.0,
    min_phase_margin: float = 30.0,
    max_sensitivity: float = 2.0,
    margin_params: Optional[Params] = None,
    **sim_kwargs: Any,
) -> Callable:
    """The residual vector of the mean-square tracking error, as a pure function of theta.

    r = [e / sqrt(n), sqrt(w) max(0, PM_min - PM), sqrt(w) max(0, Ms - Ms_max)] where e
    are the tracking errors theta1 - r of every plant at every saved sample (the grid is
    ``simulate``'s ``save_every``), n their number and w = ``margin_weight``. So
    ||r||^2 = mean over plants of the mean square error + w * margin penalty: the
    Levenberg-Marquardt objective. A diverged plant's errors are replaced by
    ``divergence_penalty`` (its RMSE, as in ``per_plant_loss``) with no derivative.

    Args:
        params, reference: as ``make_loss``.
        gain_map: the free gains (theta).
        divergence_penalty, margin_weight, min_phase_margin, max_sensitivity,
            margin_params: as ``make_loss``.
        **sim_kwargs: passed to ``simulate`` (t_final, dt, save_every, controller, ...).

    Returns:
        ``residuals(theta, params=params) -> (r, aux)`` with r of shape
        (n + 2 M,) (n only without the margin constraint) and aux a dict of scalars:
        ``loss`` (mean RMSE + w * penalty: ``make_loss``'s value on the same grid),
        ``rmse_mean``, ``n_diverged``, ``margin_penalty``.
    """
    _check_margin_options("make_residuals", margin_weight, min_phase_margin, max_sensitivity)
    _check_number("make_residuals", "divergence_penalty", divergence_penalty, "rad", lo=0.0)
    reference = paper_reference(dtype=jnp.result_type(params.m)) if reference is None else reference
    plants = margin_plants(params if margin_params is None else margin_params) if margin_weight else None
    sqrt_w = math.sqrt(margin_weight)

    def residuals(theta, params=params):
        gains = gain_map.to_gains(theta)
        traj = simulate(params, gains, reference, **sim_kwargs)
        bad = traj.diverged[..., None]
        e = traj.x[..., 0] - traj.ref
        # Double where: the NaN samples of a diverged run never reach a derivative.
        e = jnp.where(bad, divergence_penalty, jnp.where(bad, 0.0, e))
        rmse = jnp.sqrt(jnp.mean(e * e, axis=-1))
        parts = [jnp.ravel(e) / math.sqrt(e.size)]
        aux = dict(loss=jnp.mean(rmse), rmse_mean=jnp.mean(rmse), n_diverged=jnp.sum(traj.diverged),
                   margin_penalty=jnp.asarray(jnp.nan, e.dtype))
        if plants is not None:
            m = mode_margins(plants, gains)
            pm = m.phase_margin
            finite = jnp.isfinite(pm)
            pm_safe = jnp.where(finite, pm, min_phase_margin)
            parts.append(sqrt_w * jnp.where(finite, jnp.maximum(0.0, min_phase_margin - pm_safe), 0.0))
            parts.append(sqrt_w * jnp.maximum(0.0, m.sensitivity_peak - max_sensitivity))
            pen = margin_penalty(m, min_phase_margin, max_sensitivity)
            aux.update(loss=aux["loss"] + margin_weight * pen, margin_penalty=pen)
        return jnp.concatenate(parts), aux

    return residuals


def tune_levenberg_marquardt(
    params: Params,
    gains0: Optional[Gains] = None,
    reference: Any = None,
    *,
    steps: int = 100,
    damping: float = 1e-3,
    max_step: float = 1.0,
    gtol: float = 1e-12,
    xtol: float = 1e-10,
    ftol: float = 0.0,
    mask: Any = "all",
    parameterization: str = "log",
    divergence_penalty: float = 10.0,
    margin_weight: float = 0.0,
    min_phase_margin: float = 30.0,
    max_sensitivity: float = 2.0,
    margin_params: Optional[Params] = None,
    max_time: Optional[float] = None,
    forward_time: Optional[float] = None,
    verbose: int = 0,
    callback: Optional[Callable[[int, dict], None]] = None,
    **sim_kwargs: Any,
) -> TuneResult:
    """Minimise the mean square tracking error by Levenberg-Marquardt (Gauss-Newton with damping).

    The objective is F(theta) = ||r(theta)||^2 (``make_residuals``): the mean over the
    training plants of the mean square error on the saved-sample grid (pass
    ``save_every``: e.g. 10 for a 10 ms grid at dt = 1 ms), plus the weighted margin
    penalty. Its Jacobian J (n x k) comes from forward mode, one tangent per free gain
    (``jax.jvp`` vmapped over the k basis vectors), in the same compiled pass as r; only
    g = J^T r and the k x k matrix J^T J leave it.

    Each iteration solves (J^T J + mu D) delta = -J^T r, with D the running maximum of
    diag(J^T J) (Marquardt's scaling, kept non-decreasing as in MINPACK, so that a gain
    whose sensitivity collapses does not get an unbounded step) and delta clipped to
    ``max_step`` in the largest component. The trial point costs one forward run; it is
    accepted only when F falls, and then its Jacobian is computed. The damping follows the
    gain ratio rho = (F - F_trial) / (predicted decrease of the linear model)
    (Madsen, Nielsen and Tingleff, "Methods for non-linear least squares problems", 2004,
    Sec. 3.2): accepted, mu *= max(1/3, 1 - (2 rho - 1)^3); rejected, mu *= nu, nu *= 2.

    ``history.loss`` is ``make_loss``'s value (mean RMSE + margin_weight * penalty) on
    the same grid, computed from the same residuals, so that the tuners' curves compare;
    the method descends F, whose margin trade-off is 1 / (2 RMSE) times steeper.

    Args:
        params, gains0, reference, mask, parameterization, divergence_penalty, margin
            options, max_time, forward_time, verbose, callback: as ``tune``.
        steps: iterations (trial points) at most.
        damping: initial mu, relative to D (1e-3: nearly Gauss-Newton).
        max_step: largest change of one theta component per step (1.0: a factor e on a
            log-gain).
        gtol: stop when ||J^T r||_inf <= gtol [rad^2].
        xtol: stop when ||delta|| <= xtol (||theta|| + xtol).
        ftol: stop when an accepted step lowers F by less than ftol F (0: never).
        **sim_kwargs: passed to ``simulate``; ``save_every`` sets the residual grid.

    Returns:
        ``TuneResult`` (method ``"levenberg-marquardt"``); ``info``: ``damping`` (mu per
        row), ``accepted`` (bool per row), ``objective`` (F per row), ``forward_time``.

    Raises:
        ValueError: on invalid options, before tracing.
    """
    fn = "tune_levenberg_marquardt"
    _check_int(fn, "steps", steps, 0)
    _check_number(fn, "damping", damping, "-", lo=0.0)
    _check_number(fn, "max_step", max_step, "theta", lo=0.0)
    for name, v in (("gtol", gtol), ("xtol", xtol), ("ftol", ftol)):
        _check_number(fn, name, v, "-", lo=0.0, lo_open=False)
    _check_loss_options(fn, "mean", 0.8, 0.0, 0.0, 0.0, None, divergence_penalty, verbose, margin_weight,
                        min_phase_margin, max_sensitivity)
    _check_budget(fn, max_time, forward_time)
    dtype, gains0, gmap, reference = _setup(params, gains0, reference, mask, parameterization, sim_kwargs)
    res = make_residuals(params, reference, gain_map=gmap, divergence_penalty=divergence_penalty,
                         margin_weight=margin_weight, min_phase_margin=min_phase_margin,
                         max_sensitivity=max_sensitivity, margin_params=margin_params, **sim_kwargs)
    k = gmap.size

    def pack(aux):  # one host transfer per row: [loss, mean RMSE, diverged, penalty]
        return jnp.stack([aux["loss"], aux["rmse_mean"], aux["n_diverged"].astype(aux["loss"].dtype),
                          aux["margin_penalty"]])

    def forward(theta, plants):
        r, aux = res(theta, plants)
        return jnp.dot(r, r), pack(aux)

    def with_jacobian(theta, plants):
        f = lambda th: res(th, plants)
        basis = jnp.eye(k, dtype=theta.dtype)
        r, dr, aux = jax.vmap(lambda v: jax.jvp(f, (theta,), (v,), has_aux=True), out_axes=(None, 0, None))(basis)
        return jnp.dot(r, r), dr @ r, dr @ dr.T, pack(aux)  # F, J^T r (k,), J^T J (k, k)

    theta = jnp.zeros((k,), dtype)
    w0 = time.perf_counter()
    fwd_c = _compile(forward, theta, params)
    jac_c = _compile(with_jacobian, theta, params)
    compile_time = time.perf_counter() - w0
    unit = forward_run_time(fwd_c, theta, params) if forward_time is None else float(forward_time)
    rec = _Recorder(gmap, unit, verbose, callback, unit="iter")
    rec.start()

    def host(aux):
        return _terms_row(np.asarray(aux)[1:])

    F, g, A, aux = jac_c(theta, params)
    F, g, A = float(F), np.asarray(g, float), np.asarray(A, float)
    th = np.zeros(k)
    n_sim = 1
    mu, nu = float(damping), 2.0
    D = np.diag(A).copy()
    mus, accepted, objective = [mu], [True], [F]
    rec.add(th, aux[0], grad_norm=2.0 * float(np.linalg.norm(g)), n_simulations=n_sim, **host(aux))
    stop = "steps"
    for _ in range(steps):
        if np.max(np.abs(g), initial=0.0) <= gtol:
            stop = "gtol"
            break
        if max_time is not None and rec.cpu() >= max_time:
            stop = "max_time"
            break
        D = np.maximum(D, np.diag(A))
        # Gains without any effect on the residuals (a mode that never occurs) have a zero
        # column: a floor keeps the system regular, and their g_i = 0 gives delta_i = 0.
        Dk = np.maximum(D, 1e-12 * max(float(D.max(initial=0.0)), 1e-300))
        delta = np.linalg.solve(A + mu * np.diag(Dk), -g)
        big = np.max(np.abs(delta))
        if big > max_step:
            delta *= max_step / big
        th_new = np.asarray(gmap.project(jnp.asarray(th + delta, dtype)), float)
        delta = th_new - th
        if np.linalg.norm(delta) <= xtol * (np.linalg.norm(th) + xtol):
            stop = "xtol"
            break
        F_new, aux_new = fwd_c(jnp.asarray(th_new, dtype), params)
        F_new = float(F_new)
        n_sim += 1
        predicted = -(2.0 * delta @ g + delta @ A @ delta)
        rho = (F - F_new) / predicted if predicted > 0 else -1.0
        if math.isfinite(F_new) and F_new < F:
            F_old, th = F, th_new
            F, g, A, aux = jac_c(jnp.asarray(th, dtype), params)
            F, g, A = float(F), np.asarray(g, float), np.asarray(A, float)
            n_sim += 1
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * min(rho, 1.0) - 1.0) ** 3)
            nu = 2.0
            mus.append(mu), accepted.append(True), objective.append(F)
            rec.add(th, aux[0], grad_norm=2.0 * float(np.linalg.norm(g)), n_simulations=n_sim, **host(aux))
            if ftol and F_old - F <= ftol * F_old:
                stop = "ftol"
                break
        else:
            mu *= nu
            nu *= 2.0
            mus.append(mu), accepted.append(False), objective.append(F_new)
            rec.add(th_new, aux_new[0], n_simulations=n_sim, **host(aux_new))
            if mu > 1e16:  # no step of any length lowers F: a (local) minimum to round-off
                stop = "damping"
                break
    result = _result(rec.rows, gains0, gmap, "levenberg-marquardt", compile_time=compile_time, stop_reason=stop,
                     info=dict(forward_time=unit, damping=np.asarray(mus), accepted=np.asarray(accepted),
                               objective=np.asarray(objective)))
    # The last accepted point is the iterate (a rejected trial is not one).
    last = int(np.flatnonzero(result.info["accepted"])[-1])
    return dataclasses.replace(result, final_gains=_gains_from_matrix(rec.rows[last]["gains"], gains0))


# --------------------------------------------------------------------------------------
# Gradient-free baselines
# --------------------------------------------------------------------------------------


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
    population: Optional[int] = None,
    risk: str = "mean",
    cvar_alpha: float = 0.8,
    overshoot_weight: float = 0.0,
    effort_weight: float = 0.0,
    voltage_weight: float = 0.0,
    voltage_limit: Optional[float] = None,
    divergence_penalty: float = 10.0,
    margin_weight: float = 0.0,
    min_phase_margin: float = 30.0,
    max_sensitivity: float = 2.0,
    margin_params: Optional[Params] = None,
    max_time: Optional[float] = None,
    forward_time: Optional[float] = None,
    verbose: int = 0,
    **sim_kwargs: Any,
) -> TuneResult:
    """The same loss, minimised without gradients: baselines for the gradient tuners.

    Every loss evaluation is one batched closed-loop simulation (compiled once).

    Args:
        params, gains0, reference, mask, parameterization, risk, cvar_alpha, penalties,
            margin options, max_time, forward_time, **sim_kwargs: as ``tune``.
        max_evals: number of loss evaluations (the budget; ``max_time`` may end it sooner).
        method: ``"nelder-mead"`` (scipy, initial simplex theta0 + ``initial_step`` e_i,
            adaptive parameters for the dimension), ``"random"`` (random search:
            Gaussian proposals of standard deviation ``initial_step`` around the best
            point so far, accepted when they improve it) or ``"cma-es"`` (pycma's CMA-ES,
            ``pip install cma``: initial step size ``initial_step``, default population
            4 + 3 ln k, candidates evaluated one after the other).
        initial_step: size of the initial simplex / proposal spread / CMA-ES sigma0 in
            theta (for ``"log"``, 0.1 is a ~10 % gain change).
        seed: random search and CMA-ES seed (pycma gets ``seed + 1``: its 0 means "from
            the clock").
        population: CMA-ES population size (default pycma's 4 + 3 ln k).
        verbose: print progress every ``verbose`` evaluations.

    Returns:
        ``TuneResult`` whose history has one row per evaluation (``grad_norm`` NaN).

    Raises:
        ValueError: on invalid options, before tracing: an unknown ``method``,
            ``max_evals`` not an int >= 1, ``initial_step`` not finite and > 0, ``seed``
            not an int >= 0, ``population`` not an int >= 2, and the loss options as
            ``tune``.
        ImportError: for ``"cma-es"`` without pycma installed.
    """
    fn = "tune_gradient_free"
    if method not in GRADIENT_FREE_METHODS:
        raise ValueError(f"{fn}: method must be one of {GRADIENT_FREE_METHODS}, got {method!r}")
    _check_int(fn, "max_evals", max_evals, 1)
    _check_number(fn, "initial_step", initial_step, "theta", lo=0.0)
    _check_int(fn, "seed", seed, 0)
    if population is not None:
        _check_int(fn, "population", population, 2)
    dtype, gains0, gmap, reference, loss = _checked_loss(
        fn, params, gains0, reference, mask, parameterization, sim_kwargs, max_time=max_time, forward_time=forward_time,
        risk=risk, cvar_alpha=cvar_alpha, overshoot_weight=overshoot_weight, effort_weight=effort_weight,
        voltage_weight=voltage_weight, voltage_limit=voltage_limit, divergence_penalty=divergence_penalty,
        verbose=verbose, margin_weight=margin_weight, min_phase_margin=min_phase_margin,
        max_sensitivity=max_sensitivity, margin_params=margin_params)
    if method == "cma-es":
        try:
            import cma
        except ImportError as err:  # an optional dependency: the tune / test extras
            raise ImportError("tune_gradient_free(method='cma-es') needs pycma: pip install cma "
                              "(or the jaxsim-backlash[tune] extra)") from err
    k = gmap.size
    theta0 = jnp.zeros((k,), dtype)
    w0 = time.perf_counter()
    eval_c = _compile(_with_summary(loss), theta0, params)
    compile_time = time.perf_counter() - w0
    unit = forward_run_time(eval_c, theta0, params) if forward_time is None else float(forward_time)
    rec = _Recorder(gmap, unit, verbose, None, unit="eval")
    rec.start()
    stop = ["max_evals"]

    def f(theta_np):
        if len(rec.rows) >= max_evals:
            raise _BudgetSpent
        if max_time is not None and rec.cpu() >= max_time:
            stop[0] = "max_time"
            raise _BudgetSpent
        theta = gmap.project(jnp.asarray(theta_np, dtype))
        value, terms = eval_c(theta, params)
        value = float(value)
        rec.add(theta, value, n_simulations=len(rec.rows) + 1, **_terms_row(terms))
        return value if math.isfinite(value) else float(divergence_penalty)

    x0 = np.zeros(k)
    try:
        if method == "nelder-mead":
            from scipy.optimize import minimize

            simplex = np.vstack([x0, x0 + initial_step * np.eye(k)])
            minimize(f, x0, method="Nelder-Mead",
                     options=dict(initial_simplex=simplex, maxfev=max_evals, adaptive=True, xatol=1e-8, fatol=1e-12))
            # scipy stops itself at maxfev = max_evals; otherwise its tolerances stopped it.
            stop[0] = "max_evals" if len(rec.rows) >= max_evals else "converged"
        elif method == "random":
            rng = np.random.default_rng(seed)
            best_x, best_f = x0, f(x0)
            while True:
                cand = best_x + initial_step * rng.standard_normal(k)
                fc = f(cand)
                if fc < best_f:
                    best_x, best_f = cand, fc
        else:
            opts = {"seed": seed + 1, "verbose": -9, "maxfevals": max_evals, "tolfun": 1e-14, "tolx": 1e-12}
            if population is not None:
                opts["popsize"] = population
            es = cma.CMAEvolutionStrategy(x0, initial_step, opts)
            f(x0)  # the starting point's row, as the other methods have
            while not es.stop():
                xs = es.ask()
                es.tell(xs, [f(x) for x in xs])
            stop[0] = "max_evals" if len(rec.rows) >= max_evals else "converged"
    except _BudgetSpent:
        pass
    return _result(rec.rows, gains0, gmap, method, compile_time=compile_time, stop_reason=stop[0],
                   info=dict(forward_time=unit))


class _BudgetSpent(Exception):
    pass
