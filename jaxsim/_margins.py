"""Differentiable loop margins of the three mode loops: phase margin and peak sensitivity.

``jaxsim.loop_margins`` measures a loop in numpy, with bounds that guarantee no crossing
is missed; it cannot be traced. The robustness constraint of the tuning loss needs the
same two numbers as differentiable functions of the (traced) gains:

* the phase margin PM = (angle L(j wc) mod 360 deg) - 180 deg at the gain crossover wc
  (|L(j wc)| = 1) of smallest |PM|, python-control's and ``loop_margins``' choice;
* the peak sensitivity Ms = max_w |1 / (1 + L(j w))|.

Both are found in two stages. The search (where is the crossover, where is the peak)
runs on the gains with ``lax.stop_gradient``: a fixed frequency grid, then bisection
(crossover) or golden-section search (peak) in log w inside the grid interval that holds
it. The value is then taken differentiably at that point:

* PM: one Newton step on f(u) = log|L(j e^u)| = 0 from the converged root u0,
  u = u0 - f(u0) / f'(u0), with the gains traced. At a root f(u0) = 0, so the value is
  unchanged and du/dgains = -(df/dgains) / f'(u0): the implicit-function derivative of the
  crossover. dPM/dgains follows by the chain rule through angle L(j e^u).
* Ms: |S| evaluated at the peak frequency held fixed. At an interior maximum
  d|S|/dw = 0, so by the envelope theorem dMs/dgains is the partial derivative at fixed
  w: the gradient is exact, not a smoothed surrogate (no log-sum-exp temperature).

Both are exact derivatives wherever the selection (which crossover, which local peak) does
not change; at a change they are one-sided, as the max itself is.

The grid is log-spaced (``per_decade`` points) over [w_lo, w_hi] with points packed
around every lightly damped plant pole (the mesh resonance at ~410 rad/s in contact),
so a crossing or a peak inside a resonance is not stepped over. Unlike ``loop_margins``
the grid is not refined with certified bounds; tests/test_tuners.py checks the values
against ``loop_margins`` (itself checked against python-control) on tuned and detuned gain
sets, and the gradients against central differences of ``loop_margins``.

The plants are constants: the linearised mode plants (``mode_plant``) of concrete
``Params``, and their responses on the grid are computed once in numpy.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._linearize import mode_plant

__all__ = ["MarginPlants", "SmoothMargins", "margin_plants", "nominal_params", "mode_margins", "margin_penalty"]

# Grid defaults [rad/s]: crossovers of stabilising PIDs on these plants lie in 1-1e3 rad/s;
# two decades of room either side.
W_LO, W_HI, PER_DECADE = 1e-2, 1e5, 100
# Crossover intervals refined per mode (a fixed count keeps the shapes static): the loops
# here have one or two gain crossovers.
MAX_CROSSOVERS = 4
# Safeguarded Newton steps of the searches (from a 1 %-wide bracket; measured: 3 reach
# round-off on the tuned and detuned loops of tests/test_tuners.py).
NEWTON_STEPS = 5


@functools.partial(jax.tree_util.register_dataclass, data_fields=["poles", "residues", "D", "P"],
                   meta_fields=["modes", "w"])
@dataclasses.dataclass(frozen=True)
class MarginPlants:
    """The mode loops' plants in modal form, and their responses on the search grid.

    Attributes:
        poles: (M, n) complex eigenvalues of the M mode plants' state matrices [1/s].
        residues: (M, n) complex residues: P(s) = D + sum_i residues_i / (s - poles_i).
        D: (M,) feedthrough.
        P: (M, W) complex plant responses on ``w`` (by linear solves, not the modal sum).
        modes: (M,) the contact modes (static).
        w: (W,) the search grid [rad/s] (static, a tuple).
    """

    poles: jax.Array
    residues: jax.Array
    D: jax.Array
    P: jax.Array
    modes: tuple
    w: tuple


class SmoothMargins(NamedTuple):
    """Margins of each mode loop, differentiable in the gains.

    Attributes:
        phase_margin: (M,) PM at the crossover of smallest |PM| [deg]; +inf without a
            crossover.
        crossover: (M,) that crossover [rad/s]; NaN without one.
        sensitivity_peak: (M,) Ms = max |1/(1 + L)| [-].
        sensitivity_peak_frequency: (M,) where it is [rad/s].
        n_crossovers: (M,) number of gain crossovers found on the grid (at most
            ``MAX_CROSSOVERS`` are refined).
    """

    phase_margin: jax.Array
    crossover: jax.Array
    sensitivity_peak: jax.Array
    sensitivity_peak_frequency: jax.Array
    n_crossovers: jax.Array


def nominal_params(params):
    """The batch's nominal plant: every leaf with a batch shape replaced by its median.

    Args:
        params: ``Params`` with leaves of shape () or (*batch) (concrete).

    Returns:
        ``Params`` with scalar leaves, same dtype.
    """
    def med(a):
        a = np.asarray(a)
        return jnp.asarray(np.median(a) if a.ndim else a, dtype=a.dtype)

    return jax.tree_util.tree_map(med, params)


def _grid(poles, lo, hi, per_decade):
    n = int(math.ceil(per_decade * math.log10(hi / lo))) + 1
    pts = [np.logspace(math.log10(lo), math.log10(hi), n)]
    # A pole x + jy with |x| < |y| (damping ratio < 0.7) makes |P| and the phase change
    # over a width ~|x| around w = |y|: 41 points within 4 |x| of it, spaced by |x| / 5.
    for p in poles:
        x, y = abs(p.real), abs(p.imag)
        if y > 0 and x < y and lo < y < hi:
            pts.append(y + max(x, 1e-9 * y) * np.linspace(-4.0, 4.0, 41))
    w = np.unique(np.concatenate(pts))
    return w[(w >= lo) & (w <= hi)]


def margin_plants(params, modes: Sequence[int] = (0, 1, 2), *, w_lo: float = W_LO, w_hi: float = W_HI,
                  per_decade: int = PER_DECADE) -> MarginPlants:
    """The linearised mode plants of ``params`` and their responses on the search grid.

    Args:
        params: ``Params`` with concrete leaves; batched leaves are reduced to the batch's
            nominal plant (``nominal_params``).
        modes: contact modes whose loops are measured (mode k's plant is
            ``mode_plant(params, k)``: V_d -> theta1 in contact, V_a -> theta1 in the gap).
        w_lo, w_hi: grid span [rad/s], 0 < w_lo < w_hi. Crossovers or peaks outside it are
            not seen.
        per_decade: log-grid density (points per decade), >= 10.

    Returns:
        ``MarginPlants``.

    Raises:
        ValueError: for an unknown mode, a bad span or density.
    """
    modes = tuple(int(k) for k in modes)
    if not modes or any(k not in (0, 1, 2) for k in modes):
        raise ValueError(f"margin_plants: modes must be a non-empty subset of (0, 1, 2), got {modes!r}")
    if not (0.0 < float(w_lo) < float(w_hi) < math.inf):
        raise ValueError(f"margin_plants: need 0 < w_lo < w_hi < inf [rad/s], got {w_lo!r}, {w_hi!r}")
    if not (isinstance(per_decade, (int, np.integer)) and per_decade >= 10):
        raise ValueError(f"margin_plants: per_decade must be an int >= 10, got {per_decade!r}")
    if any(np.ndim(a) for a in jax.tree_util.tree_leaves(params)):
        params = nominal_params(params)
    plants = [mode_plant(params, k) for k in modes]
    A = np.stack([np.asarray(s.A, float) for s in plants])
    B = np.stack([np.asarray(s.B, float)[:, 0] for s in plants])
    C = np.stack([np.asarray(s.C, float)[0] for s in plants])
    D = np.array([float(np.asarray(s.D)[0, 0]) for s in plants])
    w = _grid(np.concatenate([np.linalg.eigvals(a) for a in A]), float(w_lo), float(w_hi), int(per_decade))
    n = A.shape[1]
    # P(jw) = C (jw I - A)^-1 B + D on the grid, per mode (numpy, complex128).
    P = np.stack([np.linalg.solve(1j * w[:, None, None] * np.eye(n) - A[m],
                                  np.broadcast_to(B[m], (w.size, n))[..., None])[..., 0] @ C[m] + D[m]
                  for m in range(len(modes))])
    # The refinement evaluates P at arbitrary w many times: the modal (partial-fraction)
    # form is elementwise and cheap, where a complex 6 x 6 solve per point is not. It is
    # only used if it reproduces the solves on the grid (a defective or badly conditioned
    # eigenbasis would not; the preset's has condition numbers 58 to 6.1e3).
    lam, V = np.linalg.eig(A)
    res = np.einsum("mi,mi->mi", np.einsum("mj,mji->mi", C.astype(complex), V),
                    np.einsum("mij,mj->mi", np.linalg.inv(V), B.astype(complex)))
    P_modal = D[:, None] + np.sum(res[:, None, :] / (1j * w[None, :, None] - lam[:, None, :]), axis=-1)
    # Far above the poles the partial fractions cancel (|P| falls as w^-4 there, to 1e-16
    # of its peak at 1e5 rad/s) and lose relative accuracy; only frequencies where a loop
    # could cross over matter: within 180 dB of the plant's peak gain.
    scale = np.abs(P) + 1e-9 * np.max(np.abs(P), axis=1, keepdims=True)
    err = float(np.max(np.abs(P_modal - P) / scale))
    if not err < 1e-8:
        raise ValueError(f"margin_plants: the modal form of the mode plants is inaccurate (relative error {err:.1e}); "
                         "their state matrices are (nearly) defective")
    dt = jnp.result_type(params.m)
    cdt = jnp.result_type(dt, jnp.complex64)
    return MarginPlants(poles=jnp.asarray(lam, cdt), residues=jnp.asarray(res, cdt), D=jnp.asarray(D, dt),
                        P=jnp.asarray(P, cdt), modes=modes, w=tuple(float(x) for x in w))


def _plant_at(poles, residues, D, w):
    """P(j w) of one SISO plant from its modal form, at ``w`` [rad/s] (traceable, any shape)."""
    s = 1j * jnp.asarray(w)[..., None]
    return D + jnp.sum(residues / (s - poles), axis=-1)


def _pid_at(kp, ki, kd, N, w):
    """The simulator's PID C(jw) = kp + ki/(jw) + kd jw / (1 + jw/N) (``pid_freqresp``)."""
    s = 1j * w
    return kp + ki / s + kd * s / (1.0 + s / N)


def _one_loop(poles, residues, D, P, w, kp, ki, kd, N):
    """Margins of one mode loop; gains scalars (traced), plant constants."""
    sg = jax.lax.stop_gradient
    fixed = (sg(kp), sg(ki), sg(kd), sg(N))
    traced = (kp, ki, kd, N)
    u_grid = jnp.log(w)

    def loop(u, gains):
        wk = jnp.exp(u)
        return _pid_at(*gains, wk) * _plant_at(poles, residues, D, wk)

    def deriv(fun, u):
        # fun and its derivative in u (one forward-mode pass).
        return jax.jvp(fun, (u,), (jnp.ones_like(u),))

    # ---- gain crossovers: sign changes of f = log|L| between grid points; safeguarded
    # Newton from the linear interpolant inside each bracket (the grid is 1 % wide, so
    # a handful of quadratically converging steps reach round-off); one final Newton step
    # with traced gains carries the implicit derivative.
    f_grid = jnp.log(jnp.abs(_pid_at(*fixed, w) * P))
    change = (f_grid[:-1] > 0) != (f_grid[1:] > 0)
    n_cross = jnp.sum(change)
    # The first MAX_CROSSOVERS sign changes: slot j is the first interval after which j + 1
    # changes have been seen (an argmax per slot compiles far faster than jnp.nonzero).
    slots = jnp.arange(MAX_CROSSOVERS)
    idx = jnp.argmax(jnp.cumsum(change)[None, :] > slots[:, None], axis=1)
    valid = slots < n_cross
    a, b, fa, fb = u_grid[idx], u_grid[idx + 1], f_grid[idx], f_grid[idx + 1]
    u = a + (b - a) * fa / jnp.where(fa != fb, fa - fb, 1.0)
    f_fixed = lambda u: jnp.log(jnp.abs(loop(u, fixed)))
    f_traced = lambda u: jnp.log(jnp.abs(loop(u, traced)))

    def newton_root(_, u):
        f0, df = deriv(f_fixed, u)
        return jnp.clip(u - f0 / jnp.where(df != 0, df, 1.0), a, b)

    # fori_loop, not a Python loop: the body (a forward-mode derivative) compiles once.
    u0 = sg(jax.lax.fori_loop(0, NEWTON_STEPS, newton_root, u))
    f0, df = deriv(f_traced, u0)
    # Unused slots stay at u0 with finite intermediates, so the zero cotangent they get
    # cannot turn into 0 * inf = NaN.
    uc = u0 - jnp.where(valid, f0, 0.0) / jnp.where(valid & (df != 0), df, 1.0)
    l_c = loop(uc, traced)
    pm_all = jnp.remainder(jnp.degrees(jnp.angle(l_c)), 360.0) - 180.0
    # The reported crossover: smallest |PM| among the valid ones (python-control's choice).
    k = jnp.argmin(jnp.where(valid, jnp.abs(sg(pm_all)), jnp.inf))
    has = n_cross > 0
    pm = jnp.where(has, pm_all[k], jnp.inf)
    wc = jnp.where(has, jnp.exp(uc[k]), jnp.nan)

    # ---- peak sensitivity: the grid minimum of h = |1 + L|^2, then Newton on h' = 0
    # inside the two grid intervals around it; the value is taken at the frequency held
    # fixed (envelope theorem: at the peak the frequency's own sensitivity is zero).
    g_grid = jnp.abs(1.0 + _pid_at(*fixed, w) * P)
    i = jnp.argmin(g_grid)
    lo = u_grid[jnp.maximum(i - 1, 0)]
    hi = u_grid[jnp.minimum(i + 1, w.shape[0] - 1)]
    h = lambda u: jnp.abs(1.0 + loop(u, fixed)) ** 2
    dh = lambda u: jax.grad(h)(u)

    def newton_min(_, u):
        d1, d2 = deriv(dh, u)
        # A Newton step where h is locally convex; elsewhere to the bracket end downhill.
        return jnp.clip(jnp.where(d2 > 0, u - d1 / jnp.where(d2 > 0, d2, 1.0), jnp.where(d1 > 0, lo, hi)), lo, hi)

    u = jax.lax.fori_loop(0, NEWTON_STEPS, newton_min, u_grid[i])
    # Keep the grid point if the search did not beat it (a peak at the grid's end).
    u_ms = sg(jnp.where(h(u) < g_grid[i] ** 2, u, u_grid[i]))
    ms = 1.0 / jnp.abs(1.0 + loop(u_ms, traced))
    return pm, wc, ms, jnp.exp(u_ms), n_cross


def mode_margins(plants: MarginPlants, gains) -> SmoothMargins:
    """Phase margin and peak sensitivity of each mode loop, differentiable in ``gains``.

    Args:
        plants: from ``margin_plants``.
        gains: ``Gains`` of one set (kp, ki, kd (3,), N ()), possibly traced; mode k's loop
            uses column k.

    Returns:
        ``SmoothMargins`` of (M,) arrays, M = len(plants.modes).
    """
    w = jnp.asarray(np.asarray(plants.w), plants.D.dtype)
    idx = np.asarray(plants.modes)
    kp, ki, kd = (jnp.asarray(getattr(gains, f))[idx] for f in ("kp", "ki", "kd"))
    N = jnp.broadcast_to(jnp.asarray(gains.N, plants.D.dtype), kp.shape)
    out = jax.vmap(_one_loop, in_axes=(0, 0, 0, 0, None, 0, 0, 0, 0))(
        plants.poles, plants.residues, plants.D, plants.P, w, kp, ki, kd, N)
    return SmoothMargins(*out)


def margin_penalty(margins: SmoothMargins, min_phase_margin: float = 30.0, max_sensitivity: float = 2.0):
    """Sum over the loops of max(0, PM_min - PM)^2 + max(0, Ms - Ms_max)^2.

    PM in degrees (a deficit of 1 deg costs 1), Ms dimensionless (an excess of 0.1 costs
    0.01). A loop without a crossover (PM = +inf) has no PM term; the double ``where``
    keeps its inf out of the gradient.

    Returns:
        scalar penalty [deg^2 + 1].
    """
    pm = margins.phase_margin
    finite = jnp.isfinite(pm)
    pm_safe = jnp.where(finite, pm, min_phase_margin)
    pm_term = jnp.where(finite, jnp.maximum(0.0, min_phase_margin - pm_safe) ** 2, 0.0)
    ms_term = jnp.maximum(0.0, margins.sensitivity_peak - max_sensitivity) ** 2
    return jnp.sum(pm_term + ms_term)
