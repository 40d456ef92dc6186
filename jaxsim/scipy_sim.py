"""Independent reference integrator of the closed loop, in numpy + scipy only.

This module re-implements docs/model.md from the specification, without JAX and without
sharing code with the JAX simulator, so that it can check ``jaxsim.simulate``. It is an
adaptive, event-located, piecewise integration with ``scipy.integrate.solve_ivp``:

* The discrete states are held constant within each ``solve_ivp`` segment: the plant's
  contact mode p (Algorithm 1, with the true backlash B), the controller's mode (the
  same, or Algorithm 1 with its own estimate ``B_hat`` when that differs from B), the
  drive saturation state (unsaturated / at +V_max_d / at -V_max_d), the anti-windup
  clamp (off / on / sliding, see below), the anti-drive saturation state and, for the
  backlash inverse, the sign of the PID command inside the estimated gap. Inside a
  segment the vector field is therefore smooth (up to the max/min kinks of the
  "no-pull" law, see ``simulate_scipy``).
* Terminal events locate where a discrete state changes: r3 = 0 and r4 = 0 (contact),
  r4_hat = 0 (the controller's estimated flank, when B_hat != B), V_d_cmd = +-V_max_d
  and V_a_cmd = +-V_max_a (saturation), e = 0 while the drive is saturated (clamp on /
  off), the two exits of a sliding clamp, and pid_0 = 0 inside the estimated gap
  (backlash inverse). The new discrete state after an event follows from the direction
  of the crossing (which side the trajectory is going to), never from re-evaluating the
  inequalities at the boundary point, where round-off would decide. Restarts happen at
  the located point.
* Reference jumps (``reference.jump_times``), jumps of a piecewise-constant load-torque
  disturbance and, for the sampled controller, every sample instant are segment
  boundaries as well.

Model features beyond the paper (docs/model.md): smooth viscous + Coulomb friction on
both shafts (``Params`` b1, bp, Tc1, Tcp, omega_c; no events, the field is smooth), a
load torque on the pendulum shaft (``disturbance=``), the ``"preload"`` and
``"backlash_inverse"`` controllers, back-calculation anti-windup
(``anti_windup="back_calculation"``) and the controller's backlash estimate
``Gains.B_hat``.

Not here: the sensor model (``jaxsim.Sensor``: noise drawn per integration step and
encoder quantisation). A per-step random draw and a quantiser are not an event-located
ODE, so there is no continuous-time truth to integrate: ``simulate_scipy`` refuses a
sensor that is not perfect (a ValueError), and the sensor model must be checked by other
means (the draws' statistics and seeding, and the quantiser, on their own).

Nothing here imports JAX; ``Params`` / ``Gains`` objects are accepted by duck typing
(``params.to_dict()``, ``gains.kp`` ...), and plain dicts / arrays work too.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "PARAM_SYMBOLS",
    "ScipyTrajectory",
    "ZenoError",
    "closed_loop_rhs",
    "contact_mode_np",
    "energy",
    "simulate_scipy",
]

PARAM_SYMBOLS: tuple[str, ...] = (
    "g", "m", "l", "J_B", "J_s", "J_p", "r1", "r2", "K", "C", "B",
    "R_d", "L_d", "K1d", "K2d", "R_a", "L_a", "K1a", "K2a", "V_max_d", "V_max_a",
    "b1", "bp", "Tc1", "Tcp", "omega_c",
)  # fmt: skip
"""The parameter symbols of docs/model.md / ``jaxsim.Params`` (all SI)."""

_FRICTION_DEFAULTS: dict[str, float] = {"b1": 0.0, "bp": 0.0, "Tc1": 0.0, "Tcp": 0.0, "omega_c": 0.01}
"""Friction symbols a plain dict may leave out (the preset: no friction)."""
_REQUIRED_SYMBOLS = tuple(k for k in PARAM_SYMBOLS if k not in _FRICTION_DEFAULTS)

_CONTROLLERS = ("switched", "drive_only", "preload", "backlash_inverse")
_ANTI_DRIVE_CONTROLLERS = ("switched", "preload")  # the others leave the anti-drive open-circuit
_CONTACT_LAWS = ("linear", "no_pull")
_ANTI_WINDUP = ("clamp", "back_calculation")

# Clamp (anti-windup) states of the drive integrator.
_OFF, _ON, _SLIDE = 0, 1, 2

DEFAULT_OUTPUT_DT = 1e-3
"""Spacing [s] of the default output grid of ``simulate_scipy``."""


class ZenoError(RuntimeError):
    """Raised when discrete switches accumulate (chattering / Zeno behaviour)."""


# --------------------------------------------------------------------------------------
# Inputs: parameters, gains, references
# --------------------------------------------------------------------------------------


def _params_dict(params: Any) -> dict[str, float]:
    """{symbol: float} from a ``Params`` (anything with ``to_dict``) or a mapping."""
    if hasattr(params, "to_dict"):
        raw = params.to_dict()
    elif isinstance(params, Mapping):
        raw = params
    else:
        raise TypeError(f"params must be a Params (with .to_dict()) or a dict, got {type(params).__name__}")
    missing = [k for k in _REQUIRED_SYMBOLS if k not in raw]
    if missing:
        raise ValueError(f"params lacks the field(s) {missing}; required: {_REQUIRED_SYMBOLS} "
                         f"(optional, default {_FRICTION_DEFAULTS})")
    out = {}
    for k in PARAM_SYMBOLS:
        a = np.asarray(raw.get(k, _FRICTION_DEFAULTS.get(k)), dtype=float)
        if a.ndim != 0:
            raise ValueError(f"params.{k} must be a scalar (the reference integrates one plant), got shape {a.shape}")
        v = float(a)
        if math.isnan(v):
            raise ValueError(f"params.{k} is NaN")
        if math.isinf(v) and k not in ("V_max_d", "V_max_a"):
            raise ValueError(f"params.{k} must be finite, got {v}")
        out[k] = v
    # Only what the equations divide by must be > 0; R = 0, C = 0, B = 0 ... are allowed
    # (the energy-conservation check uses R = C = 0).
    for k in ("J_p", "r1", "r2", "L_d", "L_a", "V_max_d", "V_max_a", "omega_c"):
        if out[k] <= 0:
            raise ValueError(f"params.{k} must be > 0, got {out[k]}")
    if out["m"] * out["l"] ** 2 + out["J_B"] + out["J_s"] <= 0:
        raise ValueError("the pendulum-shaft inertia I1 = m l^2 + J_B + J_s must be > 0")
    if out["B"] < 0:
        raise ValueError(f"params.B (backlash, m) must be >= 0, got {out['B']}")
    for k, unit in (("b1", "N m s/rad"), ("bp", "N m s/rad"), ("Tc1", "N m"), ("Tcp", "N m")):
        if out[k] < 0:
            raise ValueError(f"params.{k} (friction, {unit}) must be >= 0, got {out[k]}")
    return out


@dataclasses.dataclass(frozen=True)
class _Gains:
    kp: tuple[float, float, float]
    ki: tuple[float, float, float]
    kd: tuple[float, float, float]
    N: float
    Tt: float = 0.63  # back-calculation tracking time [s]
    B_hat: float | None = None  # the controller's backlash [m]; None: the plant's B
    preload: float = 0.04  # preload torque [N m]
    k_bi: float = 240.0  # backlash-inverse gain [V/rad of motor angle]


def _gains(gains: Any) -> _Gains:
    get = (lambda k, d=None: gains.get(k, d)) if isinstance(gains, Mapping) else (lambda k, d=None: getattr(gains, k, d))
    vals = {}
    for k in ("kp", "ki", "kd"):
        v = get(k)
        if v is None:
            raise ValueError(f"gains has no '{k}'")
        a = np.asarray(v, dtype=float)
        if a.shape != (3,):
            raise ValueError(f"gains.{k} must have shape (3,), one gain per contact mode, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"gains.{k} must be finite, got {a}")
        vals[k] = tuple(float(x) for x in a)

    def scalar(k, default):
        a = np.asarray(get(k, default), dtype=float)
        if a.ndim != 0:
            raise ValueError(f"gains.{k} must be a scalar (the reference integrates one controller), "
                             f"got shape {a.shape}")
        return float(a)

    N = scalar("N", 100.0)
    if not (math.isfinite(N) and N > 0):
        raise ValueError(f"gains.N (derivative filter coefficient, rad/s) must be finite and > 0, got {N}")
    Tt = scalar("Tt", 0.63)
    if not (math.isfinite(Tt) and Tt > 0):
        raise ValueError(f"gains.Tt (back-calculation tracking time, s) must be finite and > 0, got {Tt}")
    B_hat = scalar("B_hat", math.nan)
    if math.isnan(B_hat):
        B_hat = None
    elif not (math.isfinite(B_hat) and B_hat >= 0):
        raise ValueError(f"gains.B_hat (assumed backlash, m) must be finite and >= 0, or NaN (the plant's B), "
                         f"got {B_hat}")
    preload = scalar("preload", 0.04)
    if not math.isfinite(preload):
        raise ValueError(f"gains.preload (preload torque, N m) must be finite, got {preload}")
    k_bi = scalar("k_bi", 240.0)
    if not (math.isfinite(k_bi) and k_bi >= 0):
        raise ValueError(f"gains.k_bi (backlash-inverse gain, V/rad) must be finite and >= 0, got {k_bi}")
    return _Gains(vals["kp"], vals["ki"], vals["kd"], N, Tt, B_hat, preload, k_bi)


class _RefSchedule:
    """The reference split into intervals [edge_i, edge_{i+1}) between its jumps.

    Within an interval the reference is evaluated so that no solver stage ever sees the
    next interval's value: a piecewise-constant reference (``piecewise_constant`` true)
    is the constant value of the interval (read at its midpoint); any other reference is
    read at t clipped into the interval, just short of its right end (the left limit).
    """

    def __init__(self, reference: Any, jumps: Sequence[float] | None, t_final: float):
        if hasattr(reference, "numpy_value") and hasattr(reference, "jump_times"):
            fn = reference.numpy_value
            j = np.asarray(reference.jump_times(t_final), dtype=float).ravel()
            if jumps is not None:
                j = np.concatenate([j, np.asarray(jumps, dtype=float).ravel()])
            pc = bool(getattr(reference, "piecewise_constant", False))
        elif callable(reference):
            fn = reference
            j = np.asarray([] if jumps is None else jumps, dtype=float).ravel()
            pc = False
        elif np.ndim(reference) == 0:
            level = float(reference)
            fn = lambda t: level  # noqa: E731
            j = np.zeros(0)
            pc = True
        else:
            raise TypeError(
                "reference must have numpy_value(t) and jump_times(t_final), be a callable r(t), or a number"
            )
        j = np.unique(j[(j > 0) & (j < t_final)])
        self.fn = fn
        self.pc = pc
        self.edges = np.concatenate([[0.0], j, [float(t_final)]])
        self.levels = [float(fn(0.5 * (a + b))) for a, b in zip(self.edges[:-1], self.edges[1:])] if pc else None

    @property
    def n_intervals(self) -> int:
        return len(self.edges) - 1

    def interval_of(self, t: float, tol: float = 0.0) -> int:
        """Index of the interval holding t (right-continuous; t within tol of a jump counts as at it)."""
        i = int(np.searchsorted(self.edges[1:-1], t + tol, side="right"))
        return min(i, self.n_intervals - 1)

    def value_fn(self, i: int) -> Callable[[float], float]:
        if self.pc:
            level = self.levels[i]
            return lambda t: level
        a, b = float(self.edges[i]), float(self.edges[i + 1])
        b_left = a + (b - a) * (1.0 - 1e-12) if i < self.n_intervals - 1 else b
        fn = self.fn
        return lambda t: float(fn(min(max(t, a), b_left)))

    def rate_fn(self, i: int) -> Callable[[float], float]:
        """dr/dt [rad/s] inside interval i (0 for a staircase; central differences otherwise)."""
        if self.pc:
            return lambda t: 0.0
        a, b = float(self.edges[i]), float(self.edges[i + 1])
        value = self.value_fn(i)

        def rate(t: float) -> float:
            h = 1e-6 * max(1.0, abs(t))
            lo, hi = max(a, t - h), min(b - 1e-12 * (b - a), t + h)
            return (value(hi) - value(lo)) / (hi - lo) if hi > lo else 0.0

        return rate


# --------------------------------------------------------------------------------------
# Model (docs/model.md), scalar Python for speed inside solve_ivp
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class _State:
    """Discrete state held over one segment."""

    p: int  # plant contact mode 0 / 1 / 2 (Algorithm 1 with the true backlash B)
    sd: int = 0  # drive saturation: 0 unsaturated, +1 at +V_max_d, -1 at -V_max_d
    cl: int = _OFF  # integrator clamp: _OFF (dq = e), _ON (dq = 0), _SLIDE (Filippov)
    sa: int = 0  # anti-drive saturation, as sd (meaningful in the controller's gap, switched only)
    pc: int | None = None  # the controller's mode (Algorithm 1 with B_hat); None: the same as p
    sg: int = 0  # backlash inverse in the controller's gap: +1 while pid_0 > 0, else -1 (0 elsewhere)

    def __post_init__(self) -> None:
        if self.pc is None:
            self.pc = self.p

    def copy(self, **kw: int) -> "_State":
        return dataclasses.replace(self, **kw)


class _Model:
    """Constants of one closed loop and its per-mode vector field."""

    def __init__(self, P: Mapping[str, float], G: _Gains, controller: str, contact_law: str,
                 anti_windup: str = "clamp"):
        self.P = dict(P)
        self.G = G
        self.switched = controller == "switched"
        self.preload = controller == "preload"
        self.bi = controller == "backlash_inverse"
        self.anti_connected = controller in _ANTI_DRIVE_CONTROLLERS
        self.back_calc = anti_windup == "back_calculation"
        self.no_pull = contact_law == "no_pull"
        self.n = P["r1"] / P["r2"]
        self.Kbar = P["K"] * P["r1"] * P["r2"]
        self.Cbar = P["C"] * P["r1"] * P["r2"]
        self.gap = P["B"] / P["r2"]
        self.I1 = P["m"] * P["l"] ** 2 + P["J_B"] + P["J_s"]
        self.mgl = P["m"] * P["g"] * P["l"]
        self.Vd_max = P["V_max_d"]
        self.Va_max = P["V_max_a"]
        self.sat_d = math.isfinite(self.Vd_max)
        self.sat_a = math.isfinite(self.Va_max)
        # The controller's own gap (motor radians). When it is the plant's, the controller's
        # mode is the plant's mode (one discrete state); otherwise it is tracked separately,
        # with its own event r4_hat = 0 (r3 = 0 bounds both modes alike).
        self.gap_hat = self.gap if G.B_hat is None else G.B_hat / P["r2"]
        self.split = self.gap_hat != self.gap
        self.friction = any(P[k] != 0.0 for k in ("b1", "bp", "Tc1", "Tcp"))
        # Preload: the anti-drive's constant command, its stall voltage for the torque.
        self.Va_cmd = P["R_a"] * G.preload / P["K2a"] if self.preload else 0.0

    # Algorithm 1 by value (for initial states and for the sampled controller only).
    def mode_by_value(self, theta1: float, theta_p: float, gap: float | None = None) -> int:
        r3 = self.n * theta1 - theta_p
        if r3 >= 0.0:
            return 0
        if r3 + (self.gap if gap is None else gap) <= 0.0:
            return 2
        return 1

    def drive_index(self, pc: int) -> int:
        return 2 if (self.switched and pc == 2) else 0

    def tau2(self, p: int, r3: float, r3dot: float) -> float:
        """Mesh torque on the pendulum shaft [N m] in contact mode p."""
        if p == 1:
            return 0.0
        s = self.Kbar * (r3 if p == 0 else r3 + self.gap)
        d = self.Cbar * r3dot
        if not self.no_pull:
            return s + d
        if p == 0:
            return max(0.0, s + min(s, d))
        return min(0.0, s + max(s, d))

    def pid_drive(self, z: Sequence[float], r: float) -> float:
        """pid_0 [V], the mode-0 PID command (the backlash inverse's command before its gap term)."""
        G = self.G
        e = r - z[0]
        return G.kp[0] * e + G.ki[0] * z[6] + G.kd[0] * (G.N * (e - z[7]))

    def controller_terms(self, z: Sequence[float], pc: int, sg: int, r: float, rdot: float):
        """(e, der, V_d_cmd, V_a_cmd, D, ki) for the drive gains of controller mode pc.

        der = N (e - xf) is the filtered derivative; D = d/dt (V_d_cmd - ki q), the rate of
        the drive command apart from its integral term (used by the sliding clamp). For the
        backlash inverse in its gap, V_d_cmd adds k_bi times the distance to the flank the
        PID command points at (r4_hat for sg > 0, r3 otherwise), whose rate is k_bi r3dot.
        """
        G = self.G
        theta1, omega1, q, xf = z[0], z[1], z[6], z[7]
        e = r - theta1
        der = G.N * (e - xf)
        k = self.drive_index(pc)
        kp, ki, kd = G.kp[k], G.ki[k], G.kd[k]
        vd = kp * e + ki * q + kd * der
        va = G.kp[1] * e + G.ki[1] * q + G.kd[1] * der if (self.switched and pc == 1) else self.Va_cmd
        D = (kp + kd * G.N) * (rdot - omega1) - kd * G.N * der
        if self.bi and pc == 1:
            r3 = self.n * theta1 - z[2]
            vd = vd + G.k_bi * (r3 + self.gap_hat if sg > 0 else r3)
            D = D + G.k_bi * (self.n * omega1 - z[3])
        return e, der, vd, va, D, ki

    def plant(self, x: Sequence[float], p: int, Vd: float, Va: float, d: float | None = None) -> list[float]:
        """d x / dt of the corrected equations of motion (docs/model.md, "Plant").

        d: load torque on the pendulum shaft [N m] (None: none). Friction (viscous plus
        tanh-smoothed Coulomb) opposes omega1 on the pendulum shaft and omega_p on the rotor.
        """
        P = self.P
        theta1, omega1, theta_p, omega_p, i_d, i_a = x[0], x[1], x[2], x[3], x[4], x[5]
        r3 = self.n * theta1 - theta_p
        r3dot = self.n * omega1 - omega_p
        tau2 = self.tau2(p, r3, r3dot)
        d_ia = 0.0 if not self.anti_connected else (Va - P["R_a"] * i_a - P["K1a"] * omega1) / P["L_a"]
        if d is None and not self.friction:
            d_omega1 = (self.mgl * math.sin(theta1) - tau2 + P["K2a"] * i_a) / self.I1
            d_omega_p = (P["K2d"] * i_d + tau2 / self.n) / P["J_p"]
        else:
            torque1 = self.mgl * math.sin(theta1) - tau2 + P["K2a"] * i_a
            torque_p = P["K2d"] * i_d + tau2 / self.n
            if d is not None:
                torque1 += d
            if self.friction:
                wc = P["omega_c"]
                torque1 -= P["b1"] * omega1 + P["Tc1"] * math.tanh(omega1 / wc)
                torque_p -= P["bp"] * omega_p + P["Tcp"] * math.tanh(omega_p / wc)
            d_omega1 = torque1 / self.I1
            d_omega_p = torque_p / P["J_p"]
        return [
            omega1,
            d_omega1,
            omega_p,
            d_omega_p,
            (Vd - P["R_d"] * i_d - P["K1d"] * omega_p) / P["L_d"],
            d_ia,
        ]

    def inputs(self, st: _State, e: float, vd: float, va: float, D: float, ki: float):
        """Applied (V_d, V_a) [V] and dq/dt [rad] in discrete state st."""
        if st.sd == 0:
            Vd = min(max(vd, -self.Vd_max), self.Vd_max)  # clip only shaves event round-off
        else:
            Vd = st.sd * self.Vd_max
        if self.switched and st.pc == 1:
            Va = min(max(va, -self.Va_max), self.Va_max) if st.sa == 0 else st.sa * self.Va_max
        elif self.preload:
            Va = min(max(va, -self.Va_max), self.Va_max)  # a constant: no events
        else:
            Va = 0.0
        if self.back_calc:  # continuous across the saturation (Vd = vd inside the limits)
            dq = e + (Vd - vd) / (ki * self.G.Tt)
        elif st.sd == 0 or st.cl == _OFF:
            dq = e
        elif st.cl == _ON:
            dq = 0.0
        else:  # sliding on V_d_cmd = sd V_max_d: the q rate that keeps the command there
            dq = -D / ki
            lo, hi = (0.0, e) if e >= 0 else (e, 0.0)
            dq = min(max(dq, lo), hi)
        return Vd, Va, dq

    def field(self, t: float, z: Sequence[float], st: _State, r: float, rdot: float, d: float | None = None):
        e, der, vd, va, D, ki = self.controller_terms(z, st.pc, st.sg, r, rdot)
        Vd, Va, dq = self.inputs(st, e, vd, va, D, ki)
        return self.plant(z, st.p, Vd, Va, d) + [dq, der], Vd, Va

    # ---- discrete-state decisions --------------------------------------------------

    def _drive_at_surface(self, s: int, into: bool, e: float, D: float, ki: float) -> tuple[int, int]:
        """Drive state on the surface V_d_cmd = s V_max_d, entering (into) or leaving saturation.

        With e s > 0 the clamp makes dq/dt jump there (dq = e outside, 0 inside). If both
        sides' flows point at the surface (unsaturated: (D + ki e) s > 0; clamped: D s < 0)
        the solution slides along it (Filippov); otherwise the crossing direction decides.
        Back-calculation has no clamp: its field is continuous there, the direction decides.
        """
        if e * s > 0 and not self.back_calc:
            a, b = (D + ki * e) * s, D * s
            if a > 0 and b < 0:
                return s, _SLIDE
            return (s, _ON) if into else (0, _OFF)
        return (s, _OFF) if into else (0, _OFF)

    def init_drive(self, st: _State, z, r: float, rdot: float) -> _State:
        """Drive saturation / clamp state from the values (segment starts, mode changes)."""
        if not self.sat_d:
            return st.copy(sd=0, cl=_OFF)
        e, _, vd, _, D, ki = self.controller_terms(z, st.pc, st.sg, r, rdot)
        V = self.Vd_max
        if vd > V or vd < -V:
            s = 1 if vd > 0 else -1
            return st.copy(sd=s, cl=_ON if (e * s > 0 and not self.back_calc) else _OFF)
        if vd == V or vd == -V:
            s = 1 if vd > 0 else -1
            # On the surface exactly: saturate if the flow inside (clamped, or for
            # back-calculation the unsaturated one, dq = e there) leaves into saturation.
            into = (D + ki * e) * s > 0 if self.back_calc else D * s > 0
            sd, cl = self._drive_at_surface(s, into, e, D, ki)
            return st.copy(sd=sd, cl=cl)
        return st.copy(sd=0, cl=_OFF)

    def init_anti(self, st: _State, z, r: float) -> _State:
        if not (self.sat_a and self.switched and st.pc == 1):
            return st.copy(sa=0)
        _, _, _, va, _, _ = self.controller_terms(z, st.pc, st.sg, r, 0.0)
        V = self.Va_max
        return st.copy(sa=1 if va > V else (-1 if va < -V else 0))

    def sign_by_value(self, z, pc: int, r: float) -> int:
        """The backlash inverse's flank choice: +1 if pid_0 > 0 (in the controller's gap), else -1; 0 elsewhere."""
        if not (self.bi and pc == 1):
            return 0
        return 1 if self.pid_drive(z, r) > 0 else -1

    def init_controller(self, st: _State, z, r: float, rdot: float) -> _State:
        """Every controller discrete state from the values (segment starts after a reference jump)."""
        st = st.copy(sg=self.sign_by_value(z, st.pc, r))
        return self.init_anti(self.init_drive(st, z, r, rdot), z, r)

    def events(self, st: _State, t0: float, rfun, rrate) -> list[tuple[Callable, str]]:
        """Terminal event functions of state st, each tagged with what it means.

        Each event is written as (g, inside): g has the sign ``inside`` within the current
        state and the event fires when g leaves it (direction = -inside). An exact zero,
        and the value at the segment's start time t0, count as inside, so that a restart
        on a boundary (where round-off may put g on either side) cannot fire at once; a
        trajectory that really leaves is caught at the first step end.
        """
        specs = self._contact_specs(st.p)
        pc, sg = st.pc, st.sg
        if self.split and self.gap_hat > 0 and pc in (1, 2):
            # The controller's estimated flank r4_hat = 0 (its r3 = 0 is the plant's).
            n, gap_hat = self.n, self.gap_hat
            specs.append((lambda t, z: n * z[0] - z[2] + gap_hat, +1 if pc == 1 else -1, "cmode_r4"))
        if self.bi and pc == 1:
            specs.append((lambda t, z: self.pid_drive(z, rfun(t)), +1 if sg > 0 else -1, "bi_sign"))
        if self.sat_d:
            V = self.Vd_max

            def vd(t, z):
                return self.controller_terms(z, pc, sg, rfun(t), 0.0)[2]

            def err(t, z):
                return rfun(t) - z[0]

            if st.sd == 0:
                specs.append((lambda t, z: vd(t, z) - V, -1, "drive_enter+"))
                specs.append((lambda t, z: vd(t, z) + V, +1, "drive_enter-"))
            elif self.back_calc:
                s = st.sd
                specs.append((lambda t, z: vd(t, z) - s * V, s, "drive_exit"))
            elif st.cl in (_ON, _OFF):
                s = st.sd
                specs.append((lambda t, z: vd(t, z) - s * V, s, "drive_exit"))
                specs.append((err, s if st.cl == _ON else -s, "clamp_e"))
            else:
                s = st.sd

                def ab(t, z):
                    e, _, _, _, D, ki = self.controller_terms(z, pc, sg, rfun(t), rrate(t))
                    return (D + ki * e) * s, D * s

                specs.append((lambda t, z: ab(t, z)[0], +1, "slide_exit_unsat"))
                specs.append((lambda t, z: ab(t, z)[1], -1, "slide_exit_sat"))
        if self.sat_a and self.switched and pc == 1:
            Va = self.Va_max

            def va(t, z):
                return self.controller_terms(z, 1, sg, rfun(t), 0.0)[3]

            if st.sa == 0:
                specs.append((lambda t, z: va(t, z) - Va, -1, "anti_enter+"))
                specs.append((lambda t, z: va(t, z) + Va, +1, "anti_enter-"))
            else:
                s = st.sa
                specs.append((lambda t, z: va(t, z) - s * Va, s, "anti_exit"))
        return [(_event(g, inside, t0), tag) for g, inside, tag in specs]

    def contact_events(self, p: int, t0: float) -> list[tuple[Callable, str]]:
        """The plant's contact events alone (held voltages of the sampled controller)."""
        return [(_event(g, inside, t0), tag) for g, inside, tag in self._contact_specs(p)]

    def _contact_specs(self, p: int) -> list:
        n, gap = self.n, self.gap
        if p == 0:
            return [(lambda t, z: n * z[0] - z[2], +1, "contact_r3")]
        if p == 1:
            return [(lambda t, z: n * z[0] - z[2], -1, "contact_r3"),
                    (lambda t, z: n * z[0] - z[2] + gap, +1, "contact_r4")]
        return [(lambda t, z: n * z[0] - z[2] + gap, -1, "contact_r4")]

    def _controller_mode_change(self, old: _State, new: _State, z, r: float, rdot: float) -> _State:
        """Re-read the controller's discrete states where its mode changed and its commands jump."""
        if new.pc == old.pc:
            return new
        if self.bi:
            # The gap term k_bi d_gap enters or leaves the drive command.
            new = self.init_drive(new.copy(sg=self.sign_by_value(z, new.pc, r)), z, r, rdot)
        elif self.drive_index(new.pc) != self.drive_index(old.pc):
            new = self.init_drive(new, z, r, rdot)  # the drive command jumps (pid_0 <-> pid_2)
        if self.switched and new.pc == 1:
            new = self.init_anti(new, z, r)  # V_a jumps from 0 to pid_1
        else:
            new = new.copy(sa=0)
        return new

    def after_event(self, st: _State, tag: str, z, r: float, rdot: float) -> _State:
        """The discrete state after event ``tag`` fired at state z (by crossing direction)."""
        if tag.startswith("contact"):
            if st.p == 0:
                p_new = 1 if self.gap > 0 else 2
            elif st.p == 2:
                p_new = 1 if self.gap > 0 else 0
            else:
                p_new = 0 if tag == "contact_r3" else 2
            # The controller's mode: r3 = 0 bounds it as it bounds the plant's; r4 = 0
            # (B > 0) is the plant's alone when the controller assumes another backlash.
            if tag == "contact_r3" or self.gap == 0.0:
                pc_new = 0 if st.p != 0 else (1 if self.gap_hat > 0 else 2)
            else:
                pc_new = st.pc if self.split else p_new
            return self._controller_mode_change(st, st.copy(p=p_new, pc=pc_new), z, r, rdot)
        if tag == "cmode_r4":
            return self._controller_mode_change(st, st.copy(pc=2 if st.pc == 1 else 1), z, r, rdot)
        if tag == "bi_sign":  # the PID command changed sign in the gap: the gap term jumps
            return self.init_drive(st.copy(sg=-st.sg), z, r, rdot)
        if tag in ("drive_enter+", "drive_enter-", "drive_exit", "slide_exit_unsat", "slide_exit_sat", "clamp_e"):
            e, _, _, _, D, ki = self.controller_terms(z, st.pc, st.sg, r, rdot)
            if tag == "drive_enter+":
                sd, cl = self._drive_at_surface(+1, True, e, D, ki)
            elif tag == "drive_enter-":
                sd, cl = self._drive_at_surface(-1, True, e, D, ki)
            elif tag == "drive_exit":
                sd, cl = self._drive_at_surface(st.sd, False, e, D, ki)
            elif tag == "slide_exit_unsat":
                sd, cl = 0, _OFF
            elif tag == "slide_exit_sat":
                sd, cl = st.sd, _ON
            else:  # e crossed 0 while saturated: dq/dt is continuous there (e = 0)
                sd, cl = st.sd, (_OFF if st.cl == _ON else _ON)
            return st.copy(sd=sd, cl=cl)
        if tag == "anti_enter+":
            return st.copy(sa=1)
        if tag == "anti_enter-":
            return st.copy(sa=-1)
        if tag == "anti_exit":
            return st.copy(sa=0)
        raise AssertionError(tag)


def _event(g: Callable[[float, Any], float], inside: int, t0: float) -> Callable[[float, Any], float]:
    tiny = inside * 1e-300

    def ev(t, z):
        if t == t0:
            return tiny
        v = g(t, z)
        return v if v != 0.0 else tiny

    ev.terminal = True
    ev.direction = -inside
    return ev


# --------------------------------------------------------------------------------------
# Public helpers
# --------------------------------------------------------------------------------------


def contact_mode_np(theta1: Any, theta_p: Any, params: Any) -> np.ndarray:
    """Contact mode of Algorithm 1 (docs/model.md), by value, in numpy.

    Args:
        theta1: (...) pendulum angle [rad].
        theta_p: (...) drive pinion angle [rad].
        params: a ``Params`` or a dict of the symbols (uses r1, r2, B).

    Returns:
        (...) int array: 0 positive contact (r3 >= 0), 2 negative contact (r4 <= 0 and
        r3 < 0), 1 backlash gap otherwise. With B = 0: 0 for r3 >= 0, else 2.
    """
    P = _params_dict(params)
    n, gap = P["r1"] / P["r2"], P["B"] / P["r2"]
    r3 = n * np.asarray(theta1, dtype=float) - np.asarray(theta_p, dtype=float)
    return np.where(r3 >= 0, 0, np.where(r3 + gap <= 0, 2, 1)).astype(int)


def energy(params: Any, x: Any) -> np.ndarray:
    """Stored energy E [J] of the plant state (docs/model.md, "Energy").

    E = 1/2 I1 omega1^2 + 1/2 J_p omega_p^2 + m g l cos(theta1) + spring energy
    (1/2 (Kbar/n) r3^2 in p = 0, 1/2 (Kbar/n) r4^2 in p = 2, 0 in the gap)
    + 1/2 L_d i_d^2 + 1/2 L_a i_a^2.

    Args:
        params: a ``Params`` or a dict of the symbols (SI).
        x: (..., 6) plant states [theta1 rad, omega1 rad/s, theta_p rad, omega_p rad/s,
            i_d A, i_a A].

    Returns:
        (...) energy [J]. With V_d = V_a = 0 and K1 = K2 it does not increase; with C = 0
        and R = 0 it is conserved.
    """
    P = _params_dict(params)
    x = np.asarray(x, dtype=float)
    if x.shape[-1] != 6:
        raise ValueError(f"x must have shape (..., 6), got {x.shape}")
    th1, w1, thp, wp, i_d, i_a = np.moveaxis(x, -1, 0)
    n, gap = P["r1"] / P["r2"], P["B"] / P["r2"]
    Kbar = P["K"] * P["r1"] * P["r2"]
    I1 = P["m"] * P["l"] ** 2 + P["J_B"] + P["J_s"]
    r3 = n * th1 - thp
    r4 = r3 + gap
    defl = np.where(r3 >= 0, r3, np.where(r4 <= 0, r4, 0.0))
    return (
        0.5 * I1 * w1**2
        + 0.5 * P["J_p"] * wp**2
        + P["m"] * P["g"] * P["l"] * np.cos(th1)
        + 0.5 * (Kbar / n) * defl**2
        + 0.5 * P["L_d"] * i_d**2
        + 0.5 * P["L_a"] * i_a**2
    )


def _check_names(controller: str, contact_law: str, anti_windup: str = "clamp") -> None:
    if controller not in _CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose one of {_CONTROLLERS}")
    if contact_law not in _CONTACT_LAWS:
        raise ValueError(f"unknown contact_law {contact_law!r}; choose one of {_CONTACT_LAWS}")
    if anti_windup not in _ANTI_WINDUP:
        raise ValueError(f"unknown anti_windup {anti_windup!r}; choose one of {_ANTI_WINDUP}")


def _check_model(P: Mapping[str, float], G: _Gains, controller: str, anti_windup: str) -> None:
    """The combinations the equations need: back-calculation divides by the drive's ki,
    the preload by K2a."""
    if anti_windup == "back_calculation":
        modes = (0, 2) if controller == "switched" else (0,)
        for k in modes:
            if G.ki[k] == 0.0:
                raise ValueError(f"gains.ki[{k}] must be nonzero for anti_windup='back_calculation' (the integral "
                                 f"is driven back at (V_d - V_d_cmd) / (ki Tt)), got 0")
    if controller == "preload" and P["K2a"] <= 0:
        raise ValueError(f"params.K2a must be > 0 for the preload controller (V_a = R_a preload / K2a), got {P['K2a']}")


def closed_loop_rhs(
    t: float,
    z: Any,
    params_dict: Any,
    gains: Any,
    mode: int,
    ref_value: float,
    *,
    controller: str = "switched",
    contact_law: str = "linear",
    anti_windup: str = "clamp",
    disturbance: float = 0.0,
    controller_mode: int | None = None,
) -> np.ndarray:
    """The continuous closed-loop vector field dz/dt for a fixed contact mode (numpy).

    This is docs/model.md's field with the saturation and the clamp read from the state
    (``clip`` of the commands; dq = 0 when |V_d_cmd| > V_max_d and e V_d_cmd > 0). The
    integrator itself holds these as discrete states between located events and, where
    the clamp would chatter, uses its Filippov sliding value (see ``simulate_scipy``);
    the two agree everywhere off those boundaries.

    Args:
        t: time [s] (unused: the field is autonomous given ``ref_value``).
        z: (8,) state [theta1 rad, omega1 rad/s, theta_p rad, omega_p rad/s, i_d A,
            i_a A, q rad s, xf rad].
        params_dict: a ``Params`` or a dict of the symbols (SI).
        gains: kp, ki, kd (3,) per mode [V/rad, V/(rad s), V s/rad], N [rad/s] and the
            optional Tt, B_hat, preload, k_bi (``simulate_scipy``).
        mode: contact mode p in {0, 1, 2}, held fixed (it selects the mesh torque and, unless
            ``controller_mode`` is given, the gains; it is not re-evaluated from z).
        ref_value: reference r(t) [rad].
        controller: "switched", "drive_only", "preload" or "backlash_inverse".
        contact_law: "linear" or "no_pull".
        anti_windup: "clamp" or "back_calculation".
        disturbance: load torque on the pendulum shaft [N m].
        controller_mode: the controller's mode (default ``mode``); the backlash inverse's
            flank choice is read from the sign of pid_0 at z.

    Returns:
        (8,) dz/dt.
    """
    _check_names(controller, contact_law, anti_windup)
    pc = mode if controller_mode is None else controller_mode
    if mode not in (0, 1, 2) or pc not in (0, 1, 2):
        raise ValueError(f"mode and controller_mode must be 0, 1 or 2, got {mode} and {controller_mode}")
    P, G = _params_dict(params_dict), _gains(gains)
    _check_model(P, G, controller, anti_windup)
    model = _Model(P, G, controller, contact_law, anti_windup)
    z = [float(v) for v in np.asarray(z, dtype=float).ravel()]
    if len(z) != 8:
        raise ValueError(f"z must have 8 entries, got {len(z)}")
    r = float(ref_value)
    st = _State(p=mode, pc=pc, sg=model.sign_by_value(z, pc, r))
    e, der, vd, va, D, ki = model.controller_terms(z, st.pc, st.sg, r, 0.0)
    Vd, Va, dq = model.inputs(st, e, vd, va, D, ki)
    if not model.back_calc:
        clamped = model.sat_d and abs(vd) > model.Vd_max and e * vd > 0
        dq = 0.0 if clamped else e
    d = float(disturbance)
    return np.asarray(model.plant(z, mode, Vd, Va, d if d != 0.0 else None) + [dq, der])


# --------------------------------------------------------------------------------------
# The integrator
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScipyTrajectory:
    """Trajectory of ``simulate_scipy``, sampled on the output grid (right-continuous).

    Attributes:
        t: (T,) output times [s].
        x: (T, 6) plant state [rad, rad/s, rad, rad/s, A, A].
        q: (T,) integral of the error [rad s].
        xf: (T,) derivative-filter state [rad].
        mode: (T,) int contact mode p of the plant (the event-tracked discrete state).
        controller_mode: (T,) int mode the controller acts on: for the continuous
            controller equal to ``mode`` unless ``gains.B_hat`` differs from B (then
            Algorithm 1 with B_hat, event-tracked), the sampled mode p_k for
            ``controller_period``.
        u: (T, 2) applied voltages (V_d, V_a) [V], after saturation.
        ref: (T,) reference r(t) [rad] (for the sampled controller, the sample r_k).
        n_events: number of contact-mode switches located.
        switch_times: (n_events,) times of those switches [s].
        switch_modes: (n_events,) contact mode entered at each switch.
        switch_states: (n_events, 8) closed-loop state z at each switch (on the
            boundary: r3 = 0 or r4 = 0 to event-location accuracy).
        n_discrete_events: all located discrete events (contact, saturation, clamp).
        event_log: ((t [s], tag, p, sd, clamp, pc), ...) for every located discrete
            event, in order, with the discrete state entered: p contact mode, sd drive
            saturation (-1, 0, +1), clamp "off" / "on" / "slide", pc the controller's
            mode. Tags: contact_r3, contact_r4, cmode_r4 (the controller's r4_hat = 0),
            bi_sign (backlash inverse), drive_enter+, drive_enter-, drive_exit, clamp_e,
            slide_exit_unsat, slide_exit_sat, anti_enter+, anti_enter-, anti_exit.
        n_segments: number of solve_ivp segments.
        nfev: total right-hand-side evaluations.
    """

    t: np.ndarray
    x: np.ndarray
    q: np.ndarray
    xf: np.ndarray
    mode: np.ndarray
    controller_mode: np.ndarray
    u: np.ndarray
    ref: np.ndarray
    n_events: int
    switch_times: np.ndarray
    switch_modes: np.ndarray
    switch_states: np.ndarray
    n_discrete_events: int
    event_log: tuple
    n_segments: int
    nfev: int


class _Recorder:
    """Output buffers; ``t`` are the (snapped) times the outputs are assigned and read at."""

    def __init__(self, t_eval: np.ndarray):
        self.t = t_eval
        T = len(t_eval)
        self.z = np.zeros((T, 8))
        self.mode = np.zeros(T, dtype=int)
        self.cmode = np.zeros(T, dtype=int)
        self.u = np.zeros((T, 2))
        self.ref = np.zeros(T)
        self.i = 0

    def take(self, t_hi: float, inclusive: bool) -> np.ndarray:
        """Indices of the pending output times below t_hi (or up to it, if inclusive)."""
        j = int(np.searchsorted(self.t, t_hi, side="right" if inclusive else "left"))
        idx = np.arange(self.i, max(j, self.i))
        self.i = max(j, self.i)
        return idx


def _snap(t: np.ndarray, grid: np.ndarray, tol: float) -> np.ndarray:
    """t with every entry within tol of a grid point moved onto it (grid sorted)."""
    if len(grid) == 0:
        return t
    j = np.clip(np.searchsorted(grid, t), 1, len(grid) - 1) if len(grid) > 1 else np.zeros(len(t), dtype=int)
    lo, hi = grid[np.maximum(j - 1, 0)], grid[j]
    near = np.where(np.abs(t - lo) <= np.abs(hi - t), lo, hi)
    return np.where(np.abs(t - near) <= tol, near, t)


def _validate_times(t_final: float, t_eval: Any) -> tuple[float, np.ndarray]:
    t_final = float(t_final)
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be finite and > 0 [s], got {t_final}")
    if t_eval is None:
        n = max(1, int(math.ceil(t_final / DEFAULT_OUTPUT_DT - 1e-9)))
        t_eval = np.linspace(0.0, t_final, n + 1)
    else:
        t_eval = np.asarray(t_eval, dtype=float).ravel()
        if t_eval.size == 0:
            raise ValueError("t_eval is empty")
        if (np.diff(t_eval) < 0).any() or t_eval[0] < 0 or t_eval[-1] > t_final:
            raise ValueError("t_eval must be non-decreasing and within [0, t_final]")
    return t_final, t_eval


def _disturbance_schedule(disturbance: Any, t_final: float) -> _RefSchedule | None:
    """The load torque [N m] as a schedule between its jumps (None: no disturbance)."""
    if disturbance is None:
        return None
    if np.ndim(disturbance) == 0 and not hasattr(disturbance, "numpy_value"):
        try:
            level = float(disturbance)
        except (TypeError, ValueError):
            raise ValueError(f"disturbance must be a jaxsim signal [N m] or a number, got "
                             f"{type(disturbance).__name__}") from None
        if not math.isfinite(level):
            raise ValueError(f"disturbance must be finite [N m], got {level}")
        return _RefSchedule(level, None, t_final)
    if not (hasattr(disturbance, "numpy_value") and hasattr(disturbance, "jump_times")):
        raise ValueError("disturbance must be a jaxsim signal [N m] (step, steps, square_wave, sine, samples, "
                         f"random_disturbance) or a number, got {type(disturbance).__name__}")
    # One signal: a batch of disturbances (leaves with leading batch axes) has no single value.
    try:
        v0 = np.asarray(disturbance.numpy_value(0.0), dtype=float)
        jumps = np.asarray(disturbance.jump_times(t_final), dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"disturbance must be one unbatched signal (the reference integrates one run): "
                         f"{err}") from None
    if v0.ndim != 0 or jumps.ndim > 1:
        raise ValueError("disturbance must be one unbatched signal (the reference integrates one run)")
    sched = _RefSchedule(disturbance, None, t_final)
    probe = sched.levels if sched.pc else [sched.fn(t) for t in np.linspace(0.0, t_final, 17)]
    if not np.isfinite(probe).all():
        raise ValueError("disturbance contains NaN or inf")
    return sched


def _check_sensor(sensor: Any) -> None:
    """Only a perfect sensor (no noise, no quantisation: the same as none) is accepted."""
    if sensor is None:
        return
    fields = ("noise_theta1", "noise_theta_p", "counts_theta1", "counts_theta_p")
    try:
        perfect = all(np.all(np.asarray(getattr(sensor, k), dtype=float) == 0) for k in fields)
    except (AttributeError, TypeError, ValueError):
        perfect = False
    if not perfect:
        raise ValueError(
            "sensor: the scipy reference has no sensor model (noise drawn per integration step and encoder "
            "quantisation are not an event-located ODE); pass sensor=None, or a perfect jaxsim.Sensor()"
        )


def simulate_scipy(
    params: Any,
    gains: Any,
    reference: Any,
    *,
    t_final: float,
    t_eval: Any = None,
    controller: str = "switched",
    contact_law: str = "linear",
    controller_period: float | None = None,
    x0: Any = None,
    disturbance: Any = None,
    anti_windup: str = "clamp",
    sensor: Any = None,
    method: str = "LSODA",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_step: float = np.inf,
    jumps: Sequence[float] | None = None,
    max_events: int = 1_000_000,
    zeno_count: int = 100,
    zeno_window: float = 1e-6,
) -> ScipyTrajectory:
    """Integrate the closed loop of docs/model.md adaptively, locating every switch.

    The integration is piecewise. Within a ``solve_ivp`` segment the discrete states are
    constant: the plant's contact mode p, the controller's mode (a state of its own only
    when ``gains.B_hat`` differs from B), the drive saturation (unsaturated / +V_max_d /
    -V_max_d), the anti-windup clamp (off / on / sliding), the anti-drive saturation and
    the backlash inverse's flank choice. Terminal events end a segment where one of them
    changes:

    * contact: r3 = 0 (leaving or entering p = 0) and r4 = 0 (p = 2, when B > 0). The
      new mode follows from the crossing direction: r3 falling through 0 in p = 0 enters
      the gap (or p = 2 if B = 0), r3 rising through 0 in the gap enters p = 0, and so
      on. The inequalities are never re-evaluated at the boundary point, so round-off
      there cannot make the mode stick or flip back.
    * the controller's mode, when B_hat != B: its r3 = 0 is the plant's (both modes are
      0 exactly when r3 >= 0), and r4_hat = r3 + B_hat / r2 = 0 is its own event
      (``cmode_r4``); the plant's r4 = 0 then leaves the controller's mode alone.
    * backlash inverse: the drive's gap term k_bi d_gap jumps where the PID command
      pid_0 changes sign inside the controller's gap (``bi_sign``) and where the
      controller's mode enters or leaves the gap; both are located.
    * saturation: V_d_cmd = +-V_max_d, and V_a_cmd = +-V_max_a while the anti-drive is
      active (the controller's gap, switched). Saturation is only a kink, but locating it
      keeps each segment's field smooth, so the tolerances hold across it. The preload's
      constant anti-drive command is clipped once.
    * anti-windup (``"clamp"``): e = 0 while the drive is saturated (clamp on / off;
      dq/dt is continuous there since dq = e -> 0). ``"back_calculation"`` has no clamp
      state: dq/dt = e + (V_d - V_d_cmd) / (ki Tt) is continuous across the limit, whose
      entry and exit are the only drive events.
    * Filippov sliding of the clamp: where the drive command reaches +-V_max_d with
      e V_d_cmd > 0, dq/dt jumps from e to 0. If the flows on both sides point at the
      surface (the unclamped integrator pushes the command out, the clamped one lets it
      fall back), the clamping law has no classical solution and a fixed-step solver
      chatters along the surface. Here the solution slides: V_d = +-V_max_d and q grows
      at the rate that holds V_d_cmd on the surface (a value between 0 and e), until
      that rate reaches 0 (then clamped and saturated) or e (then unsaturated). These
      exits are events too.

    Segments also end at the reference's jumps (the reference is held at its
    right-continuous value within each interval, so no solver stage sees the next
    level), at the jumps of a piecewise-constant disturbance (held the same way; a
    smooth one is read at every solver time) and, for a sampled controller, at every
    sample instant t_k = k Ts: there the controller's mode p_k (Algorithm 1 with B_hat,
    from the sampled state), e_k, the commands and the anti-windup are computed and held
    (zero-order hold), and q, xf advance by forward Euler (q by Ts times the clamped or
    back-calculated rate at t_k); between samples q and xf are constant. The plant's own
    contact mode is still event-tracked continuously. Friction is smooth (tanh Coulomb
    law) and needs no events. The "no-pull" law has max/min kinks inside a contact mode
    (the torque stays continuous); they are not located: with a continuous field the
    adaptive error control keeps the local error within tolerance at the cost of a few
    rejected steps.

    Guards: more than ``zeno_count`` discrete events within ``zeno_window`` seconds of
    simulated time raise ``ZenoError`` (chattering that no sliding rule resolves), as do
    more than ``max_events`` events in all; a failed ``solve_ivp`` raises RuntimeError.
    A segment shorter than ~1e-14 s (an event at a boundary) is bridged by one Euler step.

    Args:
        params: a ``Params`` (anything with ``.to_dict()``) or a dict keyed by the
            symbols g [m/s^2], m [kg], l [m], J_B, J_s, J_p [kg m^2], r1, r2 [m], K [N/m],
            C [N s/m], B [m], R_d [ohm], L_d [H], K1d [V s/rad], K2d [N m/A], R_a [ohm],
            L_a [H], K1a [V s/rad], K2a [N m/A], V_max_d, V_max_a [V] (inf: no limit),
            and optionally the friction b1, bp [N m s/rad], Tc1, Tcp [N m] (default 0)
            and omega_c [rad/s] (default 0.01): the pendulum shaft feels
            -(b1 omega1 + Tc1 tanh(omega1 / omega_c)), the rotor the same with bp, Tcp,
            omega_p.
        gains: kp [V/rad], ki [V/(rad s)], kd [V s/rad], each (3,) per mode 0/1/2, N
            [rad/s] (default 100), and optionally Tt [s] (back-calculation, default
            0.63), B_hat [m] (the controller's backlash; NaN, the default: the plant's
            B), preload [N m] (default 0.04), k_bi [V/rad] (default 240): attributes
            (``Gains``) or a dict.
        reference: an object with ``numpy_value(t)`` [rad] and ``jump_times(t_final)``
            [s] (``jaxsim`` references), a plain callable r(t) [rad] (give its jump
            times with ``jumps``), or a constant [rad].
        t_final: horizon [s], > 0.
        t_eval: output times [s] in [0, t_final], non-decreasing. Default: every
            ``DEFAULT_OUTPUT_DT`` = 1 ms from 0 to t_final inclusive (a uniform grid of
            ceil(t_final / 1 ms) intervals). Outputs are right-continuous; an output
            time within round-off of a reference jump (1e-12 t_final) or a sample
            instant (1e-9 Ts) is read at that instant.
        controller: "switched" (Algorithm 2), "drive_only" (V_d = pid_0 in every mode,
            anti-drive open-circuit: i_a stays 0), "preload" (V_d = pid_0; the anti-drive
            circuit driven at the constant R_a preload / K2a, clipped to +-V_max_a) or
            "backlash_inverse" (V_d = pid_0 + k_bi d_gap in the controller's gap, d_gap =
            r4_hat if pid_0 > 0 else r3; anti-drive open-circuit).
        contact_law: "linear" (default) or "no_pull" (docs/model.md).
        controller_period: sample period Ts [s] of a zero-order-hold controller, or None
            for the continuous controller. Each sample restarts the solver (fine for
            short horizons; about one solve_ivp call per sample).
        x0: (6,) initial plant state [rad, rad/s, rad, rad/s, A, A]; default zeros.
            q(0) = xf(0) = 0. The initial contact mode is Algorithm 1 at x0.
        disturbance: load torque on the pendulum shaft [N m], added with the sign of the
            gravity torque m g l sin(theta1): one (unbatched) jaxsim signal (``step``,
            ``steps``, ``square_wave``, ``sine``, ``samples``, ``random_disturbance``), a
            constant, or None.
        anti_windup: "clamp" (default) or "back_calculation" (dq/dt = e + (V_d -
            V_d_cmd) / (ki Tt), with the active drive mode's ki, which must be nonzero).
        sensor: None, or a perfect ``jaxsim.Sensor()`` (the same); noise or quantisation
            is refused (see the module docstring).
        method: ``solve_ivp`` method ("LSODA", "Radau", "BDF", "DOP853", ...).
        rtol: relative tolerance [-].
        atol: absolute tolerance (same for every state, in its unit).
        max_step: largest solver step [s].
        jumps: extra reference jump times [s] (needed for a plain callable reference).
        max_events: cap on the number of located discrete events.
        zeno_count: Zeno guard: this many events ...
        zeno_window: ... within this many seconds [s] raise ``ZenoError``.

    Returns:
        A ``ScipyTrajectory``.

    Raises:
        ValueError: unknown controller / contact_law / anti_windup, t_final <= 0, bad
            shapes or parameters (naming the field), controller_period <= 0, i_a(0) != 0
            with an open-circuit anti-drive, ki = 0 with back-calculation, a batched
            disturbance, a noisy or quantising sensor.
        ZenoError: accumulating discrete events.
        RuntimeError: a solver failure or too many events.
    """
    _check_names(controller, contact_law, anti_windup)
    _check_sensor(sensor)
    t_final, t_eval = _validate_times(t_final, t_eval)
    P, G = _params_dict(params), _gains(gains)
    _check_model(P, G, controller, anti_windup)
    model = _Model(P, G, controller, contact_law, anti_windup)
    x0 = np.zeros(6) if x0 is None else np.asarray(x0, dtype=float).ravel()
    if x0.shape != (6,) or not np.isfinite(x0).all():
        raise ValueError(f"x0 must be 6 finite numbers, got {x0}")
    if controller not in _ANTI_DRIVE_CONTROLLERS and x0[5] != 0:
        raise ValueError(f"{controller}: the anti-drive is open-circuit, so i_a(0) = x0[5] must be 0")
    ref = _RefSchedule(reference, jumps, t_final)
    dist = _disturbance_schedule(disturbance, t_final)
    if controller_period is not None:
        Ts = float(controller_period)
        if not (math.isfinite(Ts) and Ts > 0):
            raise ValueError(f"controller_period must be finite and > 0 [s], got {Ts}")
    else:
        Ts = None

    # Output times within round-off of a reference jump or a sample instant are read at it
    # (right-continuous), so a grid computed as linspace and one computed as k dt agree.
    if Ts is None:
        t_read = _snap(t_eval, ref.edges, 1e-12 * max(1.0, t_final))
    else:
        n_samples = int(math.ceil(t_final / Ts - 1e-9))
        t_read = _snap(t_eval, np.arange(n_samples + 1) * Ts, 1e-9 * Ts)
    t_read = np.minimum(t_read, t_final)
    runner = _Runner(model, ref, t_final, t_read, method, rtol, atol, max_step, max_events, zeno_count, zeno_window,
                     dist=dist)
    z0 = np.concatenate([x0, [0.0, 0.0]])
    if Ts is None:
        runner.run_continuous(z0)
    else:
        runner.run_sampled(z0, Ts)
    rec = runner.rec
    return ScipyTrajectory(
        t=t_eval,
        x=rec.z[:, :6].copy(),
        q=rec.z[:, 6].copy(),
        xf=rec.z[:, 7].copy(),
        mode=rec.mode,
        controller_mode=rec.cmode,
        u=rec.u,
        ref=rec.ref,
        n_events=len(runner.switch_times),
        switch_times=np.asarray(runner.switch_times, dtype=float),
        switch_modes=np.asarray(runner.switch_modes, dtype=int),
        switch_states=np.asarray(runner.switch_states, dtype=float).reshape(-1, 8),
        n_discrete_events=runner.n_discrete,
        event_log=tuple(runner.log),
        n_segments=runner.n_segments,
        nfev=runner.nfev,
    )


class _Runner:
    def __init__(self, model, ref, t_final, t_eval, method, rtol, atol, max_step, max_events, zeno_count, zeno_window,
                 dist=None):
        self.m = model
        self.ref = ref
        self.dist = dist
        self.t_final = t_final
        self.rec = _Recorder(t_eval)
        self.kw = dict(method=method, rtol=rtol, atol=atol, max_step=max_step, dense_output=True)
        self.max_events = max_events
        self.recent = collections.deque(maxlen=max(2, int(zeno_count)))
        self.zeno_window = float(zeno_window)
        self.switch_times: list[float] = []
        self.switch_modes: list[int] = []
        self.switch_states: list[np.ndarray] = []
        self.n_discrete = 0
        self.log: list[tuple[float, str]] = []
        self.n_segments = 0
        self.nfev = 0

    def _note_event(self, t: float, tag: str, st_new: _State, st_old: _State, z) -> None:
        self.n_discrete += 1
        if st_new.p != st_old.p:
            self.switch_times.append(t)
            self.switch_modes.append(st_new.p)
            self.switch_states.append(np.array(z, dtype=float))
        if self.n_discrete > self.max_events:
            raise RuntimeError(f"more than max_events={self.max_events} discrete events by t = {t:.9g} s")
        self.recent.append((t, tag))
        self.log.append((t, tag, st_new.p, st_new.sd, ("off", "on", "slide")[st_new.cl], st_new.pc))
        if len(self.recent) == self.recent.maxlen and t - self.recent[0][0] < self.zeno_window:
            tags = collections.Counter(tag for _, tag in self.recent)
            raise ZenoError(
                f"{len(self.recent)} discrete events within {t - self.recent[0][0]:.3g} s (< zeno_window = "
                f"{self.zeno_window:g} s) at t = {t:.12g} s: chattering / Zeno behaviour ({dict(tags)}); "
                "loosen zeno_count / zeno_window if this is intended"
            )

    def _segment(self, st: _State, t0: float, t1: float, z, rfun, rrate, held=None, dfun=None):
        """Integrate one segment from t0 towards t1; returns (t_end, z_end, fired_tag or None, sol)."""
        m = self.m
        self.n_segments += 1
        if held is None:
            uses_rate = st.cl == _SLIDE and st.sd != 0
            if dfun is None:
                def f(t, y):
                    return m.field(t, y, st, rfun(t), rrate(t) if uses_rate else 0.0)[0]
            else:
                def f(t, y):
                    return m.field(t, y, st, rfun(t), rrate(t) if uses_rate else 0.0, dfun(t))[0]

            events = m.events(st, t0, rfun, rrate)
        else:
            Vd, Va = held
            if dfun is None:
                def f(t, y):
                    return m.plant(y, st.p, Vd, Va) + [0.0, 0.0]
            else:
                def f(t, y):
                    return m.plant(y, st.p, Vd, Va, dfun(t)) + [0.0, 0.0]

            events = m.contact_events(st.p, t0)
        if t1 - t0 <= 64 * np.finfo(float).eps * max(1.0, abs(t1)):
            z1 = np.asarray(z, dtype=float) + (t1 - t0) * np.asarray(f(t0, z))
            self.nfev += 1
            return t1, z1, None, None
        sol = solve_ivp(f, (t0, t1), z, events=[e for e, _ in events], **self.kw)
        self.nfev += sol.nfev
        if sol.status == -1:
            raise RuntimeError(f"solve_ivp failed on [{t0:.12g}, {t1:.12g}] s in mode {st}: {sol.message}")
        tag = None
        if sol.status == 1:
            first = min((te[0], k) for k, te in enumerate(sol.t_events) if len(te))
            tag = events[first[1]][1]
        return float(sol.t[-1]), sol.y[:, -1].copy(), tag, sol

    def _record(self, t0, t_end, z_end, sol, st, rfun, rrate, cmode=None, held=None, ref_value=None):
        rec = self.rec
        idx = rec.take(t_end, inclusive=t_end >= self.t_final)
        if len(idx) == 0:
            return
        ts = rec.t[idx]
        Z = sol.sol(ts).T if sol is not None else np.tile(z_end, (len(idx), 1))
        if sol is not None:
            Z[ts >= t_end] = z_end  # the located end point itself (dense output ~ equal)
        for j, (k, t) in enumerate(zip(idx, ts)):
            z = Z[j]
            if held is None:
                r = rfun(t)
                _, Vd, Va = self.m.field(t, z, st, r, rrate(t) if st.cl == _SLIDE else 0.0)
            else:
                r = ref_value
                Vd, Va = held
            rec.z[k] = z
            rec.mode[k] = st.p
            rec.cmode[k] = st.pc if cmode is None else cmode
            rec.u[k] = (Vd, Va)
            rec.ref[k] = r

    def _dfun(self, ta: float, tb: float):
        """The disturbance on [ta, tb] (within one of its intervals), or None."""
        if self.dist is None:
            return None
        return self.dist.value_fn(self.dist.interval_of(0.5 * (ta + tb)))

    def run_continuous(self, z0) -> None:
        m, ref = self.m, self.ref
        z = np.asarray(z0, dtype=float)
        st = _State(p=m.mode_by_value(z[0], z[2]), pc=m.mode_by_value(z[0], z[2], m.gap_hat))
        # Reference jumps and disturbance jumps; the latter only change the plant's
        # acceleration, so the controller's discrete states carry over them.
        edges = ref.edges if self.dist is None else np.union1d(ref.edges, self.dist.edges)
        i_prev = -1
        for ta, tb in itertools.pairwise(edges):
            ta, tb = float(ta), float(tb)
            i = ref.interval_of(0.5 * (ta + tb))
            rfun, rrate = ref.value_fn(i), ref.rate_fn(i)
            dfun = self._dfun(ta, tb)
            t = ta
            if i != i_prev:
                # The plant mode carries over; the controller's discrete states are re-read
                # from the values, since the reference jump makes the commands jump.
                st = m.init_controller(st, z, rfun(t), rrate(t))
                i_prev = i
            while True:
                t_end, z_end, tag, sol = self._segment(st, t, tb, z, rfun, rrate, dfun=dfun)
                self._record(t, t_end, z_end, sol, st, rfun, rrate)
                z = z_end
                if tag is not None:
                    new = m.after_event(st, tag, z, rfun(t_end), rrate(t_end))
                    self._note_event(t_end, tag, new, st, z)
                    st = new
                t = t_end
                if t >= tb:  # the interval's end (possibly an event right on it)
                    break

    def run_sampled(self, z0, Ts: float) -> None:
        m, ref = self.m, self.ref
        z = np.asarray(z0, dtype=float)
        st = _State(p=m.mode_by_value(z[0], z[2]))  # the plant's event-tracked contact mode
        K = max(1, int(math.ceil(self.t_final / Ts - 1e-9)))
        rfun0 = ref.value_fn(0)
        zero = lambda t: 0.0  # noqa: E731
        d_edges = np.zeros(0) if self.dist is None else self.dist.edges[1:-1]

        def sample(t_k, z):
            # Right-continuous reference: a jump within 1e-9 Ts of t_k counts as at t_k.
            i = ref.interval_of(t_k, tol=1e-9 * Ts)
            r = ref.value_fn(i)(max(t_k, float(ref.edges[i])))
            pk = m.mode_by_value(z[0], z[2], m.gap_hat)  # the controller's mode, with B_hat
            sg = m.sign_by_value(z, pk, r)
            e, der, vd, va, _, ki = m.controller_terms(z, pk, sg, r, 0.0)
            Vd = min(max(vd, -m.Vd_max), m.Vd_max)
            Va = min(max(va, -m.Va_max), m.Va_max) if ((m.switched and pk == 1) or m.preload) else 0.0
            if m.back_calc:
                dq = e + (Vd - vd) / (ki * m.G.Tt)
            else:
                clamped = m.sat_d and abs(vd) > m.Vd_max and e * vd > 0
                dq = 0.0 if clamped else e
            return pk, r, dq, der, (Vd, Va)

        for k in range(K):
            tk = k * Ts
            tk1 = min((k + 1) * Ts, self.t_final)
            if k == K - 1:
                tk1 = self.t_final
            pk, r, dq, der, held = sample(tk, z)
            # Disturbance jumps inside the sample interval split it (the voltages stay held).
            inner = d_edges[(d_edges > tk) & (d_edges < tk1)]
            cuts = [tk] + [float(c) for c in inner] + [tk1]
            for ta, tb in itertools.pairwise(cuts):
                dfun = self._dfun(ta, tb)
                t = ta
                while True:
                    t_end, z_end, tag, sol = self._segment(st, t, tb, z, rfun0, zero, held=held, dfun=dfun)
                    self._record(t, t_end, z_end, sol, st, None, None, cmode=pk, held=held, ref_value=r)
                    z = z_end
                    if tag is not None:
                        new = m.after_event(st, tag, z, 0.0, 0.0)
                        self._note_event(t_end, tag, new, st, z)
                        st = new
                    t = t_end
                    if t >= tb:
                        break
            # Forward Euler of the controller states at the sample (docs/model.md).
            z = z.copy()
            if dq != 0.0:
                z[6] += Ts * dq
            z[7] += Ts * der
        # The output at t_final, if t_final is itself a sample instant, shows sample K.
        if abs(K * Ts - self.t_final) <= 1e-9 * Ts and self.rec.t[-1] >= self.t_final:
            pk, r, _, _, held = sample(K * Ts, z)
            last = np.nonzero(self.rec.t >= self.t_final)[0]
            for j in last:
                self.rec.z[j] = z
                self.rec.cmode[j] = pk
                self.rec.u[j] = held
                self.rec.ref[j] = r
