"""An open PID tuner to a crossover frequency and a phase margin (after MATLAB ``pidtune``).

MATLAB's ``pidtune`` (used by the paper, Section 3, Tables 1 and 2) is proprietary; what
its documentation says is the loop it assumes (unit negative feedback, C(s) in front of
the plant), its interface (crossover ``wc`` in rad/s, a phase margin that is "at least"
the target) and that the gains are found algebraically at the crossover:
C(j wc) P(j wc) = 1 at the angle -180 deg + PM. This module implements that
recipe in the open:

* ``"PI"``: the two conditions fix kp and ki (closed form, :func:`pi_gains`).
* ``"PID2Z"``: PID with a double real zero, C(s) = k (s + z)^2 / s, i.e. kp = 2 k z,
  ki = k z^2, kd = k, the structure every row of the paper's Table 1 has
  (kp^2 = 4 ki kd within 0.7 %). Two unknowns (k, z), two conditions: closed form
  (:func:`pid2z_gains`), with or without the derivative filter N of the simulator's PID
  (the double-zero relation is kept on the parallel gains; the filter then moves the zeros
  slightly, and the gains are solved with it in the loop).
* ``"PIDF"``: parallel PID with filter, four parameters and one equality (|L(j wc)| = 1);
  the remaining freedom (phase-margin excess at wc, the kp/kd split, the filter time
  constant) is chosen by a small grid search minimising a stated frequency-averaged score
  (:func:`pidf_objective`) over candidates whose closed loop is stable and whose phase
  margin meets the target.

Every tuned loop is then *measured*: all gain crossovers and their phase margins (the
reported margin is the one of smallest magnitude, as python-control's
``stability_margins``), gain margins, the peak sensitivity (:func:`loop_margins`, which
cannot step over a crossing however lightly damped the plant: see its docstring and
docs/reliability.md; pidtune's candidate screening uses the same), and closed-loop stability
from the eigenvalues of the loop including the controller states (the integral q and the
derivative-filter state xf of the simulator's controller). The plant is open-loop
unstable (the upright pendulum), so a phase margin alone says nothing about stability.
Plant modes that the loop cannot see (uncontrollable from its input or unobservable from
theta1, e.g. the decoupled drive in the gap mode) stay closed-loop eigenvalues whatever
the gains; they are reported separately and do not enter the verdict.

The closed-form solvers are plain JAX and differentiable (gains as functions of Params go
through ``mode_plant`` and ``siso_freqresp``); the measurement is numpy.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional, Sequence

import jax.numpy as jnp
import numpy as np

from ._linearize import StateSpace, mode_plant, tf2ss
from ._params import DEFAULT_GAINS_DESIGN

__all__ = [
    "PID",
    "PidtuneInfo",
    "LoopMargins",
    "FORMS",
    "DESIGN_FOCUS_WEIGHTS",
    "pidtune",
    "pi_gains",
    "pid2z_gains",
    "loop_margins",
    "closed_loop_matrix",
    "closed_loop_poles",
    "pidf_objective",
    "pidtune_modes",
]

FORMS = ("PI", "PID2Z", "PIDF")

# Weight w of reference tracking against disturbance rejection in the PIDF score
# w |T - wc/(s + wc)|^2 + (1 - w) |P S / P(j wc)|^2 (MATLAB's DesignFocus names; the
# numbers are this project's choice).
DESIGN_FOCUS_WEIGHTS = {"balanced": 0.5, "reference-tracking": 0.9, "disturbance-rejection": 0.1}
# Weight of the control-effort term |C S / C(j wc)|^2 in the PIDF score.
EFFORT_WEIGHT = 0.01
# Automatic crossover choice: the peak sensitivity the loop may have.
MAX_SENSITIVITY_PEAK = 2.0


class PID(NamedTuple):
    """Parallel PID gains C(s) = kp + ki / s + kd s / (1 + s / N).

    Attributes:
        kp: proportional gain [V/rad]. ki: integral gain [V/(rad s)].
        kd: derivative gain [V s/rad]. N: derivative-filter coefficient [rad/s]
            (``inf``: unfiltered derivative).
    """

    kp: float
    ki: float
    kd: float
    N: float = math.inf

    @classmethod
    def from_gains(cls, gains, mode: int) -> "PID":
        """Mode ``mode``'s loop of a (one-set) ``jaxsim.Gains``: the PID it applies in that mode."""
        if mode not in (0, 1, 2):
            raise ValueError(f"mode must be 0, 1 or 2, got {mode!r}")
        k = [np.asarray(getattr(gains, f)) for f in ("kp", "ki", "kd")]
        if any(a.shape != (3,) for a in k) or np.ndim(gains.N) != 0:
            raise ValueError("PID.from_gains needs one gain set: kp, ki, kd of shape (3,) and a scalar N")
        return cls(float(k[0][mode]), float(k[1][mode]), float(k[2][mode]), float(gains.N))

    def freqresp(self, w) -> np.ndarray:
        """C(j w) at angular frequencies ``w`` [rad/s] (numpy, complex)."""
        s = 1j * np.asarray(w, dtype=float)
        deriv = s if math.isinf(self.N) else s / (1.0 + s / self.N)
        return self.kp + self.ki / s + self.kd * deriv


class LoopMargins(NamedTuple):
    """Measured margins of a loop L = C P (all frequencies rad/s, angles deg).

    Attributes:
        gain_crossovers: (K,) every frequency with |L| = 1, increasing.
        phase_margins: (K,) 180 + angle L at each of them (wrapped to [-180, 180)).
        crossover: the gain crossover of smallest |phase margin| (python-control's
            choice), NaN if |L| never crosses 1.
        phase_margin: its phase margin (inf if there is no crossover).
        phase_crossovers: (G,) frequencies where L crosses the negative real axis.
        gain_margins: (G,) 1 / |L| there (< 1 means the gain may only be *reduced* by that
            factor, as for an open-loop unstable plant at low frequency).
        sensitivity_peak: Ms = max |1 / (1 + L(j w))| over the frequencies (python-control's
            ``1 / sm``), within 0.1 % by construction and to round-off in practice.
        sensitivity_peak_frequency: where it occurs [rad/s] (python-control's ``wms``).
    """

    gain_crossovers: np.ndarray
    phase_margins: np.ndarray
    crossover: float
    phase_margin: float
    phase_crossovers: np.ndarray
    gain_margins: np.ndarray
    sensitivity_peak: float
    sensitivity_peak_frequency: float


@dataclasses.dataclass(frozen=True)
class PidtuneInfo:
    """What was asked of the tuner and what the tuned loop achieves.

    Attributes:
        form: "PI", "PID2Z" or "PIDF".
        requested_crossover: wc asked for [rad/s] (the chosen one if none was given).
        crossover_source: "given", or how the crossover was chosen.
        requested_phase_margin: target PM [deg].
        crossover: achieved gain crossover [rad/s] (the one defining the phase margin).
        phase_margin: achieved phase margin [deg] (smallest |PM| over the crossovers).
        margins: the full ``LoopMargins``.
        stable: closed-loop stability of the loop (controller states included, hidden
            plant modes excluded): all its poles have negative real part.
        closed_loop_poles: (n_loop,) poles of the loop [rad/s] (hidden modes excluded).
        hidden_poles: plant poles the loop cannot move (uncontrollable or unobservable).
        open_loop_unstable_poles: plant poles with positive real part (loop part).
        objective: the PIDF score of the result (None for PI / PID2Z).
    """

    form: str
    requested_crossover: float
    crossover_source: str
    requested_phase_margin: float
    crossover: float
    phase_margin: float
    margins: LoopMargins
    stable: bool
    closed_loop_poles: np.ndarray
    hidden_poles: np.ndarray
    open_loop_unstable_poles: np.ndarray
    objective: Optional[float] = None

    def summary(self) -> str:
        return (
            f"{self.form}: wc {self.requested_crossover:.6g} -> {self.crossover:.6g} rad/s, "
            f"PM {self.requested_phase_margin:.6g} -> {self.phase_margin:.6g} deg, "
            f"{'stable' if self.stable else 'UNSTABLE'} (max Re pole {np.max(self.closed_loop_poles.real):.4g} 1/s)"
        )


# --------------------------------------------------------------------------------------
# Closed-form gains (JAX; differentiable in P(j wc), wc, PM, N)
# --------------------------------------------------------------------------------------


def _controller_target(p_wc, phase_margin):
    """C(j wc) that makes L(j wc) = exp(j (-180 + PM) deg): its phase and magnitude."""
    phi_l = jnp.deg2rad(-180.0 + phase_margin)
    phi_c = phi_l - jnp.angle(p_wc)
    # wrap to (-pi, pi]: the controller phase must be expressible by the form
    phi_c = jnp.angle(jnp.exp(1j * phi_c))
    return phi_c, 1.0 / jnp.abs(p_wc)


def pi_gains(p_wc, wc, phase_margin):
    """PI gains placing the crossover at ``wc`` with phase margin ``phase_margin``.

    C(j wc) = exp(j (-180 + PM) deg) / P(j wc); kp = Re C, ki = -wc Im C
    (METRICS_AND_TUNING.md). Feasible (kp, ki > 0) when the needed controller phase lies
    in (-90, 0) deg.

    Args:
        p_wc: complex plant response P(j wc).
        wc: crossover [rad/s]. phase_margin: [deg].

    Returns:
        ``(kp, ki)``; NaN where the phase is out of reach.
    """
    phi_c, mag = _controller_target(p_wc, phase_margin)
    c = mag * jnp.exp(1j * phi_c)
    reachable = (phi_c > -0.5 * jnp.pi) & (phi_c < 0.0)
    return jnp.where(reachable, jnp.real(c), jnp.nan), jnp.where(reachable, -wc * jnp.imag(c), jnp.nan)


def pid2z_gains(p_wc, wc, phase_margin, N=None):
    """Double-real-zero PID (kp = 2 k z, ki = k z^2, kd = k) at crossover ``wc``.

    The controller's phase at wc depends on z only. Writing
    C(j w) / k = 2 z + z^2 / (j w) + j w / (1 + j w / N) = (2 z + b) + j (a - z^2 / w),
    with a = w / (1 + w^2/N^2), b = (w^2/N) / (1 + w^2/N^2) (a = w, b = 0 unfiltered), the
    phase condition tan(phi_C) = t is the quadratic z^2 / w + 2 t z + (b t - a) = 0, whose
    positive root is

        z = w (-t + sqrt(t^2 + (a - b t) / w)),

    and k = 1 / |P(j wc) C(j wc) / k|. The real part 2 z + b is positive, so the reachable
    controller phase is (-90, 90 - atan(wc / N)) deg; outside it the result is NaN.

    Args:
        p_wc: complex plant response P(j wc).
        wc: crossover [rad/s]. phase_margin: [deg].
        N: derivative-filter coefficient [rad/s]; ``None`` for the unfiltered PID.

    Returns:
        ``(kp, ki, kd)``.
    """
    phi_c, _ = _controller_target(p_wc, phase_margin)
    w = wc
    if N is None:
        a, b = w, 0.0 * w
    else:
        den = 1.0 + (w / N) ** 2
        a, b = w / den, (w * w / N) / den
    reachable = (phi_c > -0.5 * jnp.pi) & (phi_c < jnp.arctan2(a, b))
    t = jnp.tan(jnp.where(reachable, phi_c, 0.0))
    z = w * (-t + jnp.sqrt(t * t + (a - b * t) / w))
    shape = (2.0 * z + b) + 1j * (a - z * z / w)
    k = 1.0 / jnp.abs(p_wc * shape)
    nan = jnp.nan
    return (jnp.where(reachable, 2.0 * k * z, nan), jnp.where(reachable, k * z * z, nan),
            jnp.where(reachable, k, nan))


# --------------------------------------------------------------------------------------
# Measurement: frequency response, margins, closed-loop poles (numpy)
# --------------------------------------------------------------------------------------


def _as_plant(plant) -> StateSpace:
    if isinstance(plant, StateSpace):
        sys = plant
    elif isinstance(plant, (tuple, list)) and len(plant) == 2:
        for name, coeffs in zip(("numerator", "denominator"), plant):
            c = np.asarray(coeffs, dtype=float)
            if not np.all(np.isfinite(c)):
                raise ValueError(f"pidtune: the plant's {name} coefficients must be finite, got {c.tolist()}")
        sys = tf2ss(*plant)
    else:
        raise ValueError("plant must be a SISO jaxsim StateSpace or a (num, den) tuple of coefficients")
    sys = StateSpace(*(np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D)))
    for name, m in zip("ABCD", (sys.A, sys.B, sys.C, sys.D)):
        if not np.all(np.isfinite(m)):
            raise ValueError(f"pidtune: the plant's {name} matrix must be finite (a NaN or inf entry: check "
                             "the parameters it was built from)")
    if not sys.is_siso:
        raise ValueError(f"pidtune needs a SISO plant, got B {sys.B.shape}, C {sys.C.shape}; use .select(input, 0)")
    if np.any(sys.D != 0):
        raise ValueError("pidtune: plants with direct feedthrough (D != 0) are not supported")
    return sys


def _np_freqresp(sys: StateSpace, w) -> np.ndarray:
    """(W,) P(j w) by batched solves (numpy)."""
    w = np.atleast_1d(np.asarray(w, dtype=float))
    n = sys.A.shape[0]
    m = 1j * w[:, None, None] * np.eye(n)[None] - sys.A[None]
    x = np.linalg.solve(m, np.broadcast_to(sys.B.astype(complex), (w.size, n, 1)))
    return (sys.C[None] @ x)[:, 0, 0] + sys.D[0, 0]


def _plant_zeros(sys: StateSpace) -> np.ndarray:
    """Finite zeros of a SISO ``(A, B, C, 0)`` [rad/s] (numpy only: no generalised eigensolver).

    With relative degree r (the first r with C A^(r-1) B != 0) the zeros are the eigenvalues
    of the zero dynamics: ``A - B (C A^(r-1) B)^-1 C A^r`` restricted to the kernel of
    ``[C; C A; ...; C A^(r-1)]``, which that matrix maps into itself. Modes the loop cannot
    see (uncontrollable or unobservable) come out as zeros too, cancelling their poles.

    Returns:
        (n - r,) complex zeros; empty for a zero transfer function.
    """
    A, B, C = sys.A, sys.B, sys.C
    n = A.shape[0]
    rows = []
    for _ in range(n):
        cv = float((C @ B)[0, 0])
        # Relative to the sizes of its factors: a Markov parameter that is zero in exact
        # arithmetic comes out as round-off of those sizes.
        if abs(cv) > 1e-10 * np.linalg.norm(C) * np.linalg.norm(B):
            break
        rows.append(C)
        C = C @ A
    else:
        return np.zeros(0, dtype=complex)
    r = len(rows) + 1
    if r == n:
        return np.zeros(0, dtype=complex)
    obs = np.vstack(rows + [C])  # C, C A, ..., C A^(r-1)
    kernel = np.linalg.svd(obs)[2][r:].T  # orthonormal (n, n - r)
    zero_dyn = A - B @ (C @ A) / cv
    return np.linalg.eigvals(kernel.T @ zero_dyn @ kernel)


def _pid_roots(gains: PID):
    """Zeros and poles of C(s) = kp + ki/s + kd s/(1 + s/N) [rad/s]."""
    kp, ki, kd, n_f = (float(v) for v in gains)
    if math.isinf(n_f) or kd == 0.0:
        num, poles = [kd, kp, ki], [0.0]
    else:
        # (kp + ki/s)(1 + s/N) + kd s, over (1 + s/N), times s / s.
        num, poles = [kp / n_f + kd, kp + ki / n_f, ki], [0.0, -n_f]
    num = np.trim_zeros(np.asarray(num, dtype=float), "f")
    zeros = np.roots(num) if num.size > 1 else np.zeros(0)
    return zeros.astype(complex), np.asarray(poles, dtype=complex)


class _LoopRoots(NamedTuple):
    """Zeros and poles of L = C P, which bound how fast log L(j w) can change."""

    zeros: np.ndarray
    poles: np.ndarray

    @property
    def all(self) -> np.ndarray:
        return np.concatenate([self.zeros, self.poles])

    def dlog(self, w) -> np.ndarray:
        """d/dw log L(j w) (complex): real part d log|L|/dw, imaginary part d angle L/dw [1/(rad/s)]."""
        jw = 1j * np.asarray(w, dtype=float)[:, None]
        return 1j * (np.sum(1.0 / (jw - self.zeros[None]), axis=1) - np.sum(1.0 / (jw - self.poles[None]), axis=1))

    def bounds(self, a, b):
        """Bounds on the derivatives of log|L| and angle L over each [a, b] of the j w axis.

        A root r = x + j y adds, with t = w - y, the terms ``+-t / (x^2 + t^2)`` to
        d log|L| / dw, ``+-x / (x^2 + t^2)`` to d angle L / dw, and their derivatives
        ``+-(x^2 - t^2) / (x^2 + t^2)^2`` and ``+-2 x t / (x^2 + t^2)^2``. Each is bounded
        by its largest magnitude over the |t| of the interval, root by root. Keeping the
        phase apart from the magnitude matters: far from a root its phase terms fall off
        as 1/t^2 and 1/t^3, so a phase that creeps towards -180 deg without reaching it
        (a resonance above crossover) is settled on a coarse grid.

        Returns:
            ``(mag1, phase1, mag2, phase2)``, each (K,): bounds of |f'|, |phi'|, |f''|,
            |phi''| on the K intervals (inf where a root sits on the axis inside one).
        """
        r = self.all[None]
        x = np.abs(r.real)
        lo, hi = a[:, None] - r.imag, b[:, None] - r.imag
        t_min = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
        t_max = np.maximum(np.abs(lo), np.abs(hi))
        x2 = x * x

        def at(t):
            return x2 + t * t

        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.clip(x, t_min, t_max)
            mag1 = t1 / at(t1)
            phase1 = x / at(t_min)
            mag2 = 1.0 / at(t_min)
            t2 = np.clip(x / math.sqrt(3.0), t_min, t_max)
            phase2 = 2.0 * x * t2 / at(t2) ** 2
        # 0/0 only for a root on the axis inside the interval: a singular point of L.
        terms = [np.where(np.isnan(m), np.inf, m) for m in (mag1, phase1, mag2, phase2)]
        return tuple(np.sum(m, axis=1) for m in terms)


def _loop_roots(sys: StateSpace, gains: PID) -> _LoopRoots:
    cz, cp = _pid_roots(gains)
    return _LoopRoots(np.concatenate([_plant_zeros(sys), cz]), np.concatenate([np.linalg.eigvals(sys.A), cp]))


def _resonance_points(roots, lo: float, hi: float, du: float = 0.2) -> np.ndarray:
    """Frequencies packed around every root near the imaginary axis.

    A root r = x + j y makes log L vary on the scale of the distance |j w - r|, which is
    |x| at w = |y| (|x| = zeta wn for a lightly damped pair, whose resonance is about
    2 zeta wn wide). The points
    ``|y| + |x| sinh(u)``, u = ±du/2, ±3du/2, ..., are spaced about du |x| within |x|
    of the resonance and geometrically (ratio ~e^du) beyond, out to |y| on either side,
    so every resonance is resolved however narrow. The resonance itself (u = 0) is left
    out: for a root on the axis it is a singular point of L.
    """
    pts = []
    for r in np.atleast_1d(roots):
        y, x = abs(r.imag), abs(r.real)
        if y == 0.0 or not (lo < y < hi):
            continue
        x = max(x, 1e-12 * y)
        if x >= y:  # a well-damped root: the log grid resolves it
            continue
        u = du * (np.arange(math.ceil(math.asinh(y / x) / du)) + 0.5)
        off = x * np.sinh(u)
        pts.append(y + off)
        pts.append(y - off[off < y])
    out = np.concatenate(pts) if pts else np.zeros(0)
    return out[(out > lo) & (out < hi)]


def _robust_grid(roots, lo: float, hi: float, per_decade: int = 50) -> np.ndarray:
    """Log grid on [lo, hi] with ``per_decade`` points per decade, plus the resonance points."""
    n = max(2, int(math.ceil(per_decade * math.log10(hi / lo))) + 1)
    return np.unique(np.concatenate([np.logspace(math.log10(lo), math.log10(hi), n),
                                     _resonance_points(roots, lo, hi)]))


def _loop_span(roots) -> tuple[float, float]:
    """[1e-4 of the slowest, 1e4 times the fastest] nonzero root of L [rad/s]."""
    mags = np.abs(np.asarray(roots))
    mags = mags[np.isfinite(mags) & (mags > 1e-9 * max(1.0, mags.max(initial=1.0)))]
    if not mags.size:
        mags = np.ones(1)
    return float(mags.min()) * 1e-4, float(mags.max()) * 1e4


def _extend_span(loop, roots: "_LoopRoots", lo: float, hi: float) -> tuple[float, float]:
    """Widen [lo, hi] past a gain crossover that the asymptotes put outside it.

    Four decades beyond every nonzero root, L(j w) is ``c (j w)^n`` to within about 1e-4
    (n the integer log-slope there: integrators, differentiators, the relative degree),
    so ``|L| = 1`` has at most one more solution on each side, at
    ``w_end |L(j w_end)|^(-1/n)``. An integrator with a small gain puts it far below the
    slowest root, for instance. The span is widened to 100 times beyond it.
    """
    ends = np.array([lo, hi])
    with np.errstate(divide="ignore"):
        f = np.log(np.abs(loop(ends)))
    slope = np.rint(ends * roots.dlog(ends).real)
    with np.errstate(divide="ignore", invalid="ignore"):
        w_star = ends * np.exp(-f / slope)
    if slope[0] != 0 and np.isfinite(w_star[0]) and w_star[0] < lo:
        lo = float(w_star[0]) / 100.0
    if slope[1] != 0 and np.isfinite(w_star[1]) and w_star[1] > hi:
        hi = float(w_star[1]) * 100.0
    return lo, hi


def _bisect_log(fun, w_lo, w_hi, iters: int = 60):
    """Vectorised bisection in log w for sign changes of ``fun`` on [w_lo, w_hi]."""
    a, b = np.log(w_lo), np.log(w_hi)
    fa = fun(np.exp(a))
    for _ in range(iters):
        m = 0.5 * (a + b)
        fm = fun(np.exp(m))
        left = np.sign(fm) == np.sign(fa)
        a = np.where(left, m, a)
        fa = np.where(left, fm, fa)
        b = np.where(left, b, m)
    return np.exp(0.5 * (a + b))


def _pm_of(l):
    return np.remainder(np.angle(l, deg=True), 360.0) - 180.0


# Bounds are multiplied by this before they decide anything: the roots come from
# eigensolvers, L from linear solves, and neither is exact.
_BOUND_SAFETY = 2.0
# An interval this narrow relative to its frequency is not split further (a double root
# of |L| = 1 or a root of L on the axis: no finite refinement separates those).
_MIN_REL_WIDTH = 1e-12
_MAX_ROUNDS = 200


def _merge(w, l, w_new, l_new):
    order = np.argsort(np.concatenate([w, w_new]), kind="stable")
    return np.concatenate([w, w_new])[order], np.concatenate([l, l_new])[order]


def _settled(fa, fb, da, db, b1, b2, h, turn):
    """Which intervals provably hold at most one zero of F, and which none.

    ``fa, fb`` are F at the ends, ``da, db`` F' there, ``b1, b2`` bounds of |F'| and |F''|
    over the interval of width h. None: |F| at an end exceeds b1 h (F cannot travel to
    0), or the quadratic envelope from an end, ``|F + F' s| - b2 s^2 / 2``, stays > 0
    (it is concave in s, so its ends decide). At most one: |F'| > b2 h at an end (F is
    monotone). With ``turn`` (the phase), both also need b1 h < pi, so that 0 is not
    met again a turn later.
    """
    half = 0.5 * b2 * h * h
    none = ((np.abs(fa) > b1 * h) | (np.abs(fb) > b1 * h)
            | ((fa * (fa + da * h) > 0) & (np.abs(fa + da * h) > half))
            | ((fb * (fb - db * h) > 0) & (np.abs(fb - db * h) > half)))
    mono = (np.abs(da) > b2 * h) | (np.abs(db) > b2 * h)
    if turn:
        small = b1 * h < np.pi
        none, mono = none & small, mono & small
    return none | mono


def _isolate_crossings(loop, roots: _LoopRoots, w, l):
    """Refine the grid until every interval provably holds at most one crossing of each kind.

    The two functions are ``f = log|L|`` (zero at a gain crossover) and ``phi = angle(-L)``
    in (-pi, pi] (zero at a phase crossover); ``_settled`` says, from their values and
    derivatives at the ends of an interval and the bounds of ``_LoopRoots.bounds``
    (multiplied by ``_BOUND_SAFETY``), whether the interval is settled for each.
    Unsettled intervals are split at their geometric mean. A crossing is then exactly a
    sign change at the ends of an interval.
    """
    for _ in range(_MAX_ROUNDS):
        a, b = w[:-1], w[1:]
        mag1, phase1, mag2, phase2 = (_BOUND_SAFETY * m for m in roots.bounds(a, b))
        h = b - a
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.log(np.abs(l))
            d = roots.dlog(w)
        phi = np.angle(-l)
        # phi continued from a across the interval (valid once it turns by less than pi).
        phi_b = phi[:-1] + np.angle(l[1:] / l[:-1])
        ok = (_settled(f[:-1], f[1:], d.real[:-1], d.real[1:], mag1, mag2, h, False)
              & _settled(phi[:-1], phi_b, d.imag[:-1], d.imag[1:], phase1, phase2, h, True))
        split = ~ok & (h > _MIN_REL_WIDTH * b)
        if not split.any():
            break
        w_new = np.sqrt(a[split] * b[split])
        w, l = _merge(w, l, w_new, loop(w_new))
    return w, l


def _sensitivity_peak(loop, roots: _LoopRoots, w, l, rtol: float = 1e-3):
    """Ms = max |1/(1 + L)| and its frequency, by branch and bound, then a local polish.

    On [a, b], ``|L(w) - L(a)| <= |L(a)| expm1(V)`` with V the bound on the change of
    log L, which bounds ``|1 + L|`` from below. Intervals whose lower bound is within
    ``rtol`` of the smallest sampled ``|1 + L|`` are split until none is; the sampled
    minimum is then within ``rtol`` of the true one, and a golden-section search around
    each near-best sample makes it exact to round-off.
    """
    for _ in range(_MAX_ROUNDS):
        a, b = w[:-1], w[1:]
        mag1, phase1, _, _ = roots.bounds(a, b)
        h = b - a
        # |log L(w) - log L(a)| <= h (|f'| + |phi'|) bounds.
        grow = np.expm1(np.minimum(_BOUND_SAFETY * h * (mag1 + phase1), 700.0))
        g = np.abs(1.0 + l)
        best = np.min(g)
        lower = np.maximum(g[:-1] - np.abs(l[:-1]) * grow, g[1:] - np.abs(l[1:]) * grow)
        split = (lower < best * (1.0 - rtol)) & (h > _MIN_REL_WIDTH * b)
        if not split.any():
            break
        w_new = np.sqrt(a[split] * b[split])
        w, l = _merge(w, l, w_new, loop(w_new))
    g = np.abs(1.0 + l)
    best = np.min(g)
    # The local minima of the samples that come near the best one; one golden-section
    # search each, in log w, between its neighbours.
    k = np.flatnonzero((g[1:-1] <= g[:-2]) & (g[1:-1] <= g[2:]) & (g[1:-1] <= best * (1.0 + 2.0 * rtol))) + 1
    w_best, g_best = w[np.argmin(g)], best
    if k.size:
        def cost(x):
            return np.abs(1.0 + loop(np.exp(x)))

        lo, hi = np.log(w[k - 1]), np.log(w[k + 1])
        ratio = 0.5 * (math.sqrt(5.0) - 1.0)
        x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
        f1, f2 = cost(x1), cost(x2)
        for _ in range(60):
            left = f1 < f2
            # Keep [lo, x2] (the old x1 becomes the new x2) or [x1, hi] (x2 becomes x1).
            lo, hi = np.where(left, lo, x1), np.where(left, x2, hi)
            x_new = np.where(left, hi - ratio * (hi - lo), lo + ratio * (hi - lo))
            f_new = cost(x_new)
            x1, x2, f1, f2 = (np.where(left, x_new, x2), np.where(left, x1, x_new),
                              np.where(left, f_new, f2), np.where(left, f1, f_new))
        xs, fs = np.concatenate([x1, x2]), np.concatenate([f1, f2])
        j = int(np.argmin(fs))
        if fs[j] < g_best:
            w_best, g_best = math.exp(xs[j]), fs[j]
    return 1.0 / float(g_best), float(w_best)


def loop_margins(plant, gains: PID, w=None) -> LoopMargins:
    """Gain crossovers, phase margins, gain margins and Ms of L = C P.

    No crossing can be missed, however narrow a resonance: the frequency axis is cut
    into intervals that each provably hold at most one |L| = 1 crossing and at most one
    -180 deg crossing (bounds on how fast log L(j w) can change, from the zeros and poles
    of the plant and the controller: see ``_isolate_crossings``), and each crossing is
    then refined by bisection in log w. The starting grid is log-spaced (50 points per
    decade) from 1e-4 of the slowest to 1e4 times the fastest zero or pole of L, with
    points packed around every lightly damped pole and zero (``_resonance_points``); the
    guarantee covers that span. Ms is bounded the same way (``_sensitivity_peak``).

    The conventions are python-control's ``stability_margins``: PM = (angle L mod 360) -
    180 at each crossover, and the reported one has the smallest |PM|.

    Args:
        plant: SISO ``StateSpace`` or (num, den).
        gains: ``PID`` (finite gains).
        w: optional increasing starting grid [rad/s]; the guarantee then covers
            [w[0], w[-1]].

    Returns:
        ``LoopMargins``.

    Raises:
        ValueError: non-finite gains, or a grid that is not positive and increasing.
    """
    sys = _as_plant(plant)
    if not all(math.isfinite(float(v)) for v in gains[:3]) or not float(gains.N) > 0:
        raise ValueError(f"loop_margins: kp, ki, kd must be finite and N [rad/s] > 0, got {tuple(gains)}")
    roots = _loop_roots(sys, gains)

    def loop(wk):
        return gains.freqresp(wk) * _np_freqresp(sys, wk)

    empty = np.zeros(0)
    if not np.any(np.asarray(gains[:3], dtype=float) != 0) or not np.any(loop(np.array([1.0, 2.0, 3.0])) != 0):
        return LoopMargins(empty, empty, math.nan, math.inf, empty, empty, 1.0, math.nan)
    if w is None:
        lo, hi = _extend_span(loop, roots, *_loop_span(roots.all))
        w = _robust_grid(roots.all, lo, hi)
    else:
        w = np.asarray(w, dtype=float)
        if w.ndim != 1 or w.size < 2 or not (w[0] > 0 and np.all(np.diff(w) > 0) and np.isfinite(w[-1])):
            raise ValueError("loop_margins: w [rad/s] must be a positive, increasing 1-D grid of >= 2 points")
    w, l = _isolate_crossings(loop, roots, w, loop(w))

    logmag = np.log(np.abs(l))
    idx = np.flatnonzero((logmag[:-1] > 0) != (logmag[1:] > 0))
    wgc = _bisect_log(lambda x: np.log(np.abs(loop(x))), w[idx], w[idx + 1]) if idx.size else empty
    pms = _pm_of(loop(wgc)) if wgc.size else empty

    # Phase crossovers: phi = angle(-L) passes through 0. The continuation of phi over an
    # isolated interval is phi(a) + angle(L(b) / L(a)) (it changes by less than pi).
    phi = np.angle(-l)
    phi_end = phi[:-1] + np.angle(l[1:] / l[:-1])
    jdx = np.flatnonzero((phi[:-1] > 0) != (phi_end > 0))
    wpc = _bisect_log(lambda x: np.imag(loop(x)), w[jdx], w[jdx + 1]) if jdx.size else empty
    if wpc.size:
        lp = loop(wpc)
        keep = np.real(lp) < 0
        wpc, gms = wpc[keep], 1.0 / np.abs(lp[keep])
    else:
        gms = empty

    if wgc.size:
        k = int(np.argmin(np.abs(pms)))
        crossover, pm = float(wgc[k]), float(pms[k])
    else:
        crossover, pm = math.nan, math.inf
    ms, w_ms = _sensitivity_peak(loop, roots, w, l)
    return LoopMargins(wgc, pms, crossover, pm, wpc, gms, ms, w_ms)


def closed_loop_matrix(plant, gains: PID) -> np.ndarray:
    """State matrix of the unit-feedback loop with the simulator's PID, reference 0.

    State [x (n), q, xf]: q' = e, xf' = N (e - xf), u = kp e + ki q + kd N (e - xf),
    e = -C x (docs/model.md, "Controller"). With N = inf (unfiltered PID) there is no xf
    and u = kp e + ki q + kd de/dt, de/dt = -C (A x + B u), solved for u. A PI
    (kd = 0) has no xf either.

    Returns:
        (n + 2, n + 2) or (n + 1, n + 1) matrix.
    """
    sys = _as_plant(plant)
    A, B, C = sys.A, sys.B, sys.C
    kp, ki, kd, N = (float(v) for v in gains)
    if kd != 0.0 and not math.isinf(N):
        top = np.hstack([A - (kp + kd * N) * (B @ C), ki * B, -kd * N * B])
        mid = np.hstack([-C, np.zeros((1, 2))])
        bot = np.hstack([-N * C, np.zeros((1, 1)), -N * np.ones((1, 1))])
        return np.vstack([top, mid, bot])
    g = 1.0 / (1.0 + kd * float((C @ B)[0, 0]))
    top = np.hstack([A - g * (B @ (kp * C + kd * (C @ A))), g * ki * B])
    bot = np.hstack([-C, np.zeros((1, 1))])
    return np.vstack([top, bot])


def _hidden_modes(sys: StateSpace, tol: float = 1e-8) -> np.ndarray:
    """Plant eigenvalues that are uncontrollable from u or unobservable from y (PBH).

    Uses the eigenvectors (assumes a diagonalisable A): mode i is hidden when
    |C v_i| / (|C| |v_i|) or |w_i B| / (|w_i| |B|) is below ``tol`` (w_i the left
    eigenvectors, rows of V^-1).
    """
    lam, v = np.linalg.eig(sys.A)
    wl = np.linalg.inv(v)
    obs = np.abs(sys.C @ v)[0] / (np.linalg.norm(sys.C) * np.linalg.norm(v, axis=0))
    ctr = np.abs(wl @ sys.B)[:, 0] / (np.linalg.norm(sys.B) * np.linalg.norm(wl, axis=1))
    return lam[(obs < tol) | (ctr < tol)]


def closed_loop_poles(plant, gains: PID):
    """Poles of the tuned loop, controller states included, hidden plant modes apart.

    Returns:
        ``(loop_poles, hidden_poles)``: the eigenvalues of ``closed_loop_matrix`` with one
        match removed for each hidden plant mode (those are eigenvalues of the closed loop
        for any gains), and the hidden modes themselves [rad/s].
    """
    sys = _as_plant(plant)
    poles = list(np.linalg.eigvals(closed_loop_matrix(sys, gains)))
    hidden = _hidden_modes(sys)
    for h in hidden:
        k = int(np.argmin([abs(p - h) for p in poles]))
        poles.pop(k)
    return np.array(poles), hidden


# --------------------------------------------------------------------------------------
# PIDF: grid search over the remaining freedom
# --------------------------------------------------------------------------------------


def _objective_terms(p, c, w, wc, p_wc, weight):
    l = c * p
    s = 1.0 / (1.0 + l)
    t = l * s
    t_ref = wc / (1j * w + wc)
    track = np.abs(t - t_ref) ** 2
    dist = np.abs(p * s) ** 2 / np.abs(p_wc) ** 2
    effort = np.abs(c * s) ** 2 * np.abs(p_wc) ** 2
    return np.mean(weight * track + (1.0 - weight) * dist + EFFORT_WEIGHT * effort, axis=-1)


def pidf_objective(plant, gains: PID, wc: float, design_focus: str = "balanced", n: int = 400) -> float:
    """The PIDF score (lower is better), averaged over 400 log-spaced frequencies in [wc/100, 100 wc].

    score = mean_w [ w_T |T - wc/(s + wc)|^2 + (1 - w_T) |P S|^2 / |P(j wc)|^2
                     + 0.01 |C S|^2 |P(j wc)|^2 ]

    with T = L/(1+L), S = 1/(1+L), L = C P, and w_T from ``DESIGN_FOCUS_WEIGHTS``: the loop
    should follow a first-order reference model of bandwidth wc, reject a plant-input
    disturbance, and not amplify measurement noise into the voltage. Each term is made
    dimensionless by the plant's gain at wc.
    """
    sys = _as_plant(plant)
    w = np.logspace(np.log10(wc) - 2, np.log10(wc) + 2, n)
    p = _np_freqresp(sys, w)
    return float(_objective_terms(p, gains.freqresp(w), w, wc, _np_freqresp(sys, wc)[0],
                                  DESIGN_FOCUS_WEIGHTS[design_focus]))


def _pidf_candidates(c_star, wc, split, tau):
    """Parallel PIDF gains with |L(j wc)| = 1 and PM(wc) = target + extra.

    For a filter time constant Tf = tau / wc, Re C and Im C at wc are linear in
    (kp, ki, kd); ``split`` in (0, 1) places kd in its feasible interval (kp >= 0,
    ki >= 0), which fixes kp and ki.
    """
    tf = tau / wc
    q = 1.0 + (wc * tf) ** 2
    re, im = np.real(c_star), np.imag(c_star)
    kd_max = re * q / (wc * wc * tf)          # kp >= 0
    kd_min = np.maximum(0.0, im * q / wc)     # ki >= 0
    kd = kd_min + split * (kd_max - kd_min)
    kp = re - kd * wc * wc * tf / q
    ki = -wc * (im - kd * wc / q)
    ok = (kd_max > kd_min) & (re > 0)
    return kp, ki, kd, 1.0 / tf, ok


def _meets_margin(sys, gains: PID, phase_margin: float) -> bool:
    """Certified check of a PIDF candidate: the loop's phase margin (loop_margins') meets the target."""
    return loop_margins(sys, gains).phase_margin >= phase_margin - 1e-6


# How many of the best-scoring screened candidates get the certified margin check before
# the search gives up on a round (each check is one loop_margins call).
_PIDF_CHECKS = 25


def _pidf_search(sys, wc, phase_margin, design_focus):
    weight = DESIGN_FOCUS_WEIGHTS[design_focus]
    w = np.logspace(np.log10(wc) - 2, np.log10(wc) + 2, 400)
    p = _np_freqresp(sys, w)
    p_wc = _np_freqresp(sys, wc)[0]
    # The screen's grid: as loop_margins', packed around the plant's lightly damped poles
    # and zeros, so a crossover inside a narrow resonance is not stepped over.
    plant_roots = np.concatenate([np.linalg.eigvals(sys.A), _plant_zeros(sys)])
    w_scr = _robust_grid(plant_roots, wc / 100.0, wc * 100.0, per_decade=100)
    p_scr = _np_freqresp(sys, w_scr)
    hidden = _hidden_modes(sys)

    def evaluate(extra, split, tau):
        extra, split, tau = np.meshgrid(extra, split, tau, indexing="ij")
        extra, split, tau = extra.ravel(), split.ravel(), tau.ravel()
        phi_l = np.deg2rad(-180.0 + phase_margin + extra)
        c_star = np.exp(1j * phi_l) / p_wc
        kp, ki, kd, nf, ok = _pidf_candidates(c_star, wc, split, tau)

        def pid_on(wk):
            s = 1j * wk[None]
            return kp[:, None] + ki[:, None] / s + kd[:, None] * s / (1.0 + s / nf[:, None])

        score = _objective_terms(p[None], pid_on(w), w[None], wc, p_wc, weight)
        # Screening: every crossover in [wc/100, 100 wc] keeps the PM (read at the grid
        # point before it, hence the 1 deg slack), and the closed loop is stable.
        l = pid_on(w_scr) * p_scr[None]
        lm = np.log(np.abs(l))
        cross = np.sign(lm[:, :-1]) != np.sign(lm[:, 1:])
        pm_grid = _pm_of(l[:, :-1])
        pm_ok = ~np.any(cross & (np.abs(pm_grid) < phase_margin - 1.0), axis=1)
        stable = np.zeros(kp.shape, dtype=bool)
        cand = np.flatnonzero(ok & pm_ok & np.isfinite(score))
        if cand.size:
            mats = np.stack([closed_loop_matrix(sys, PID(kp[i], ki[i], kd[i], nf[i])) for i in cand])
            eig = np.linalg.eigvals(mats)
            # hidden modes stay eigenvalues: ignore eigenvalues that match one
            re_max = np.empty(cand.size)
            for j in range(cand.size):
                ev = list(eig[j])
                for h in hidden:
                    ev.pop(int(np.argmin(np.abs(np.array(ev) - h))))
                re_max[j] = max(e.real for e in ev)
            stable[cand] = re_max < 0
        score = np.where(ok & pm_ok & stable, score, np.inf)
        # The screen reads the PM on a grid; the best candidates are then checked exactly,
        # best first, and the first one that keeps the margin is this round's answer.
        best = None
        for i in np.argsort(score)[:_PIDF_CHECKS]:
            if not np.isfinite(score[i]):
                break
            if _meets_margin(sys, PID(kp[i], ki[i], kd[i], nf[i]), phase_margin):
                best = int(i)
                break
        return best, score, (kp, ki, kd, nf), (extra, split, tau)

    extras = np.linspace(0.0, 30.0, 7)
    splits = np.linspace(0.02, 0.98, 25)
    taus = np.logspace(-2.5, 0.0, 21)
    best, score, gains, coords = evaluate(extras, splits, taus)
    if best is None:
        return None, math.inf
    # Two rounds of local refinement around the best point.
    d_extra, d_split, d_ltau = 5.0, 0.04, 0.125
    for _ in range(2):
        e0, s0, t0 = (c[best] for c in coords)
        k, score_r, gains_r, coords_r = evaluate(
            np.clip(e0 + np.linspace(-d_extra, d_extra, 5), 0.0, 30.0),
            np.clip(s0 + np.linspace(-d_split, d_split, 5), 1e-3, 1 - 1e-3),
            t0 * 10 ** np.linspace(-d_ltau, d_ltau, 5),
        )
        if k is not None and score_r[k] <= score[best]:
            score, gains, coords, best = score_r, gains_r, coords_r, k
        d_extra, d_split, d_ltau = d_extra / 2.5, d_split / 2.5, d_ltau / 2.5
    kp, ki, kd, nf = (float(g[best]) for g in gains)
    return PID(kp, ki, kd, nf), float(score[best])


# --------------------------------------------------------------------------------------
# The tuner
# --------------------------------------------------------------------------------------


def _tune_at(sys, wc, phase_margin, form, N, design_focus):
    p_wc = complex(_np_freqresp(sys, wc)[0])
    if form == "PI":
        kp, ki = pi_gains(jnp.asarray(p_wc), wc, phase_margin)
        return PID(float(kp), float(ki), 0.0, math.inf), None
    if form == "PID2Z":
        kp, ki, kd = pid2z_gains(jnp.asarray(p_wc), wc, phase_margin, N)
        return PID(float(kp), float(ki), float(kd), math.inf if N is None else float(N)), None
    return _pidf_search(sys, wc, phase_margin, design_focus)


def _acceptable(sys, gains, phase_margin):
    if gains is None or not all(np.isfinite([gains.kp, gains.ki, gains.kd])):
        return False, None
    if min(gains.kp, gains.ki, gains.kd) < 0:
        return False, None
    m = loop_margins(sys, gains)
    poles, _ = closed_loop_poles(sys, gains)
    ok = bool(np.all(poles.real < 0)) and m.phase_margin >= phase_margin - 1e-6 and m.sensitivity_peak <= MAX_SENSITIVITY_PEAK
    return ok, m


def _choose_crossover(sys, phase_margin, form, N, design_focus):
    """Highest crossover on a log grid whose tuned loop is stable, keeps PM and Ms <= 2."""
    mags = np.abs(np.linalg.eigvals(sys.A))
    mags = mags[mags > 1e-9 * max(1.0, mags.max(initial=1.0))]
    lo, hi = (mags.min() / 100.0, mags.max() * 100.0) if mags.size else (1e-3, 1e3)
    grid = np.logspace(np.log10(lo), np.log10(hi), 81)
    # PIDF's search is costly per crossover: pick wc with its closed-form relative PID2Z.
    probe_form, probe_n = ("PID2Z", None) if form == "PIDF" else (form, N)
    best = None
    for wc in grid:
        g, _ = _tune_at(sys, float(wc), phase_margin, probe_form, probe_n, design_focus)
        ok, _ = _acceptable(sys, g, phase_margin)
        if ok:
            best = float(wc)
    if best is None:
        raise ValueError("pidtune: no crossover on the search grid gives a stable loop with the requested margin")
    how = (f"highest of 81 log-spaced crossovers in [{lo:.3g}, {hi:.3g}] rad/s whose {probe_form} loop is "
           f"stable with PM >= {phase_margin:g} deg and Ms <= {MAX_SENSITIVITY_PEAK:g}")
    return best, how


def pidtune(plant, wc: Optional[float] = None, phase_margin: float = 60.0, form: str = "PID2Z", *,
            N: Optional[float] = None, design_focus: str = "balanced"):
    """Tune a PID for the crossover ``wc`` and phase margin ``phase_margin`` (open ``pidtune``).

    Args:
        plant: SISO ``StateSpace`` (e.g. ``mode_plant(params, mode)``) or a (num, den)
            tuple of transfer-function coefficients, highest power first.
        wc: target gain crossover [rad/s] (MATLAB's ``wc``; the paper's Table 2 prints it
            as "Hz" but pidtune's unit is rad/s). ``None``: chosen as the highest
            crossover on a log grid (1/100 of the slowest to 100 times the fastest plant
            pole) whose tuned loop is closed-loop stable, keeps the target phase margin at
            every crossover and has a peak sensitivity Ms <= 2 (6 dB): the fastest loop
            that stays robust. ``info.crossover_source`` says what was chosen.
        phase_margin: target phase margin [deg] (MATLAB's default 60).
        form: ``"PI"``, ``"PID2Z"`` (double real zero, closed form) or ``"PIDF"`` (parallel
            PID with filter, grid search on ``pidf_objective``).
        N: derivative-filter coefficient [rad/s] for ``"PID2Z"`` (``None``: unfiltered, as
            MATLAB's "PID" type). Ignored by PI; PIDF chooses its own filter.
        design_focus: PIDF score weighting, a key of ``DESIGN_FOCUS_WEIGHTS``.

    Returns:
        ``(gains, info)``: ``PID`` and ``PidtuneInfo``.

    Raises:
        ValueError: bad arguments, an unreachable phase for the form at ``wc`` (e.g. PI
            needs a controller phase in (-90, 0) deg), or no feasible PIDF candidate.
    """
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    if design_focus not in DESIGN_FOCUS_WEIGHTS:
        raise ValueError(f"design_focus must be one of {tuple(DESIGN_FOCUS_WEIGHTS)}, got {design_focus!r}")
    if not (0.0 < float(phase_margin) < 180.0):
        raise ValueError(f"phase_margin must be in (0, 180) deg, got {phase_margin!r}")
    if N is not None and not (float(N) > 0 and math.isfinite(float(N))):
        raise ValueError(f"N must be a finite filter coefficient > 0 [rad/s] or None, got {N!r}")
    sys = _as_plant(plant)
    phase_margin = float(phase_margin)
    if wc is None:
        wc, source = _choose_crossover(sys, phase_margin, form, N, design_focus)
    else:
        wc = float(wc)
        if not (wc > 0 and math.isfinite(wc)):
            raise ValueError(f"wc must be a finite crossover > 0 [rad/s], got {wc!r}")
        source = "given"
    gains, objective = _tune_at(sys, wc, phase_margin, form, N, design_focus)
    if gains is None or not np.all(np.isfinite([gains.kp, gains.ki, gains.kd])):
        raise ValueError(
            f"pidtune: form {form} cannot reach a phase margin of {phase_margin:g} deg at wc = {wc:g} rad/s "
            f"(plant phase there {np.angle(_np_freqresp(sys, wc)[0], deg=True):.2f} deg)"
        )
    margins = loop_margins(sys, gains)
    poles, hidden = closed_loop_poles(sys, gains)
    ol = np.linalg.eigvals(sys.A)
    ol_unstable = np.array([p for p in ol if p.real > 0 and np.min(np.abs(hidden - p), initial=np.inf) > 1e-9 * max(1, abs(p))])
    info = PidtuneInfo(
        form=form,
        requested_crossover=wc,
        crossover_source=source,
        requested_phase_margin=phase_margin,
        crossover=margins.crossover,
        phase_margin=margins.phase_margin,
        margins=margins,
        stable=bool(np.all(poles.real < 0)),
        closed_loop_poles=poles,
        hidden_poles=hidden,
        open_loop_unstable_poles=ol_unstable,
        objective=objective,
    )
    return gains, info


# --------------------------------------------------------------------------------------
# The three mode controllers of the switched PID
# --------------------------------------------------------------------------------------

def pidtune_modes(params, crossovers: Sequence[Optional[float]] = DEFAULT_GAINS_DESIGN["crossovers"],
                  phase_margins: Sequence[float] = DEFAULT_GAINS_DESIGN["phase_margins"], *,
                  form: str = DEFAULT_GAINS_DESIGN["form"], N: Optional[float] = DEFAULT_GAINS_DESIGN["N"],
                  design_focus: str = "balanced"):
    """Tune the three mode controllers of the switched PID on their linearised plants.

    Mode k's controller is tuned on ``mode_plant(params, k)``: V_d -> theta1 in contact
    (modes 0 and 2, anti-drive winding short-circuited by its 0 V source) and
    V_a -> theta1 in the gap (mode 1).

    Args:
        params: ``Params`` (scalar leaves).
        crossovers: (3,) target crossovers [rad/s] per mode (None: chosen by pidtune);
            the default is the design of ``Gains.default()`` (``DEFAULT_GAINS_DESIGN``).
        phase_margins: (3,) target phase margins [deg].
        form, N, design_focus: passed to ``pidtune``. ``N`` is the filter the simulator
            applies to every mode (Gains.N is shared), so the loops are tuned with it.
            ``N=None`` tunes unfiltered loops (MATLAB's "PID" type); the returned Gains
            then carry N = 100 rad/s, because the simulator always filters.

    Returns:
        ``(gains, infos)``: ``jaxsim.Gains`` (kp, ki, kd of shape (3,), N) and the three
        ``PidtuneInfo``. PIDF picks a filter per mode; the Gains get mode 0's (the simulator
        has one N) and the infos keep each.
    """
    from ._params import Gains

    if len(crossovers) != 3 or len(phase_margins) != 3:
        raise ValueError("pidtune_modes needs three crossovers and three phase margins (modes 0, 1, 2)")
    results = [pidtune(mode_plant(params, k), crossovers[k], phase_margins[k], form, N=N,
                       design_focus=design_focus) for k in range(3)]
    g = [r[0] for r in results]
    n_filter = g[0].N if not math.isinf(g[0].N) else (DEFAULT_GAINS_DESIGN['N'] if N is None else N)
    gains = Gains.from_arrays([x.kp for x in g], [x.ki for x in g], [x.kd for x in g], n_filter,
                              dtype=jnp.result_type(params.m))
    return gains, [r[1] for r in results]
