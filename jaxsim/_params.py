"""Physical parameters and controller gains: frozen pytrees whose fields are array leaves.

Every field of :class:`Params` and :class:`Gains` is a JAX array leaf, so any of them can
be differentiated (``jax.grad``) or batched (``jax.vmap``, or simply a leading batch axis:
``simulate`` broadcasts the leaves). Nothing is validated in ``__init__`` (JAX rebuilds
pytrees with placeholder leaves under transformations); ``validate`` does it at the
public entry points, before tracing.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

# (symbol, meaning, unit, default, source). The defaults are the starting preset of the
# project's model page (docs/model.md): the paper's Tables 3 and 4 where it gives a value,
# stated assumptions elsewhere.
_PARAM_TABLE: tuple[tuple[str, str, str, float, str], ...] = (
    ("g", "gravitational acceleration", "m/s^2", 9.81, "standard"),
    ("m", "pendulum point mass", "kg", 0.09, "assumption (m l^2 = 0.09 kg m^2, fits Table 1)"),
    ("l", "pendulum length to the mass", "m", 1.0, "assumption (with m)"),
    ("J_B", "inertia of the pendulum rod / load gear", "kg m^2", 0.0, "not given; assumption"),
    ("J_s", "anti-drive rotor inertia (on the pendulum shaft)", "kg m^2", 6e-6, "Table 3"),
    ("J_p", "drive rotor + pinion inertia", "kg m^2", 6e-6, "Table 3"),
    ("r1", "pitch radius of the pendulum (load) gear", "m", 0.010, "Table 4 (10 mm)"),
    ("r2", "pitch radius of the drive pinion", "m", 0.001, "Table 4 (1 mm)"),
    ("K", "mesh stiffness along the line of action", "N/m", 1e6, "assumption (Table 4 too soft)"),
    ("C", "mesh damping along the line of action", "N s/m", 500.0, "assumption"),
    ("B", "backlash along the pitch circle", "m", 1e-4, "assumption (0.1 mm)"),
    ("R_d", "drive armature resistance", "ohm", 1.0, "Table 3"),
    ("L_d", "drive armature inductance", "H", 0.01, "Table 3"),
    ("K1d", "drive back-EMF constant", "V s/rad", 0.01, "inferred from Table 1"),
    ("K2d", "drive torque constant", "N m/A", 0.01, "inferred from Table 1"),
    ("R_a", "anti-drive armature resistance", "ohm", 4.7, "Table 3"),
    ("L_a", "anti-drive armature inductance", "H", 0.01, "Table 3"),
    ("K1a", "anti-drive back-EMF constant", "V s/rad", 0.01, "inferred from Table 1"),
    ("K2a", "anti-drive torque constant", "N m/A", 0.01, "inferred from Table 1"),
    ("V_max_d", "drive voltage limit (inf: none)", "V", 24.0, "assumption"),
    ("V_max_a", "anti-drive voltage limit (inf: none)", "V", 24.0, "assumption"),
    ("b1", "viscous friction of the pendulum shaft", "N m s/rad", 0.0, "assumption (none in the preset)"),
    ("bp", "viscous friction of the drive rotor", "N m s/rad", 0.0, "assumption (none in the preset)"),
    ("Tc1", "Coulomb friction torque of the pendulum shaft", "N m", 0.0, "assumption (none in the preset)"),
    ("Tcp", "Coulomb friction torque of the drive rotor", "N m", 0.0, "assumption (none in the preset)"),
    ("omega_c", "speed scale of the smoothed Coulomb friction Tc tanh(omega / omega_c)", "rad/s", 0.01,
     "assumption"),
)

PARAM_FIELDS: tuple[str, ...] = tuple(row[0] for row in _PARAM_TABLE)
GAIN_FIELDS: tuple[str, ...] = tuple(f"{g}{k}" for g in ("kp", "ki", "kd") for k in range(3)) + (
    "N", "Tt", "B_hat", "preload", "k_bi")
"""The controller's parameters in table form (``Gains.to_flat``): per-mode gains (mode 0
positive contact, 1 gap, 2 negative contact), the derivative filter N and the
compensation parameters Tt, B_hat, preload, k_bi."""
PARAM_UNITS: dict[str, str] = {row[0]: row[2] for row in _PARAM_TABLE}
PARAM_DOCS: dict[str, str] = {row[0]: f"{row[1]} [{row[2]}] ({row[4]})" for row in _PARAM_TABLE}

# Fields that must be > 0, and fields that must be >= 0. Voltage limits may be inf.
_POSITIVE = ("m", "l", "J_p", "r1", "r2", "L_d", "L_a", "V_max_d", "V_max_a", "omega_c")
# R = 0 (an ideal armature) is allowed: it is the lossless limit of the passivity check.
_NONNEGATIVE = ("g", "J_B", "J_s", "K", "C", "B", "R_d", "R_a", "K1d", "K2d", "K1a", "K2a", "b1", "bp", "Tc1", "Tcp")


def _default_float() -> Any:
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def _float_dtype(dtype: Any) -> Any:
    """``dtype``, or the default float for None; a ValueError for a non-floating dtype."""
    if dtype is None:
        return _default_float()
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"dtype must be a floating dtype (float32 or float64), got {np.dtype(dtype)}")
    return dtype


@functools.partial(jax.tree_util.register_dataclass, data_fields=list(PARAM_FIELDS), meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Params:
    """Physical parameters of the plant, in SI units, named by the paper's symbols.

    Attributes:
        g: gravitational acceleration [m/s^2] (standard).
        m: pendulum point mass [kg] (assumption; m l^2 = 0.09 kg m^2 fits Table 1).
        l: distance from the pivot to the mass [m] (assumption).
        J_B: inertia of the pendulum rod and load gear [kg m^2] (not given; 0).
        J_s: anti-drive rotor inertia, on the pendulum shaft [kg m^2] (Table 3).
        J_p: drive rotor and pinion inertia [kg m^2] (Table 3).
        r1: pitch radius of the pendulum (load) gear [m] (Table 4).
        r2: pitch radius of the drive pinion [m] (Table 4).
        K: mesh stiffness along the line of action [N/m] (assumption; Kbar = K r1 r2).
        C: mesh damping along the line of action [N s/m] (assumption; Cbar = C r1 r2).
        B: backlash, measured along the pitch circle [m] (assumption); B / r2 is the
            gap in motor radians.
        R_d, L_d: drive armature resistance [ohm] and inductance [H] (Table 3).
        K1d: drive back-EMF constant [V s/rad]; K2d: drive torque constant [N m/A].
        R_a, L_a: anti-drive armature resistance [ohm] and inductance [H] (Table 3).
        K1a: anti-drive back-EMF constant [V s/rad]; K2a: its torque constant [N m/A].
        V_max_d, V_max_a: voltage limits of drive and anti-drive [V]; ``inf`` for none.
        b1, bp: viscous friction of the pendulum shaft and of the drive rotor [N m s/rad].
        Tc1, Tcp: Coulomb friction torques of the pendulum shaft and of the drive rotor
            [N m], smoothed as ``Tc tanh(omega / omega_c)``.
        omega_c: speed scale of that smoothing [rad/s]. All friction is 0 in the preset.

    Every field is an array leaf (scalar for one plant; any leading batch shape for many).
    """

    g: jax.Array
    m: jax.Array
    l: jax.Array
    J_B: jax.Array
    J_s: jax.Array
    J_p: jax.Array
    r1: jax.Array
    r2: jax.Array
    K: jax.Array
    C: jax.Array
    B: jax.Array
    R_d: jax.Array
    L_d: jax.Array
    K1d: jax.Array
    K2d: jax.Array
    R_a: jax.Array
    L_a: jax.Array
    K1a: jax.Array
    K2a: jax.Array
    V_max_d: jax.Array
    V_max_a: jax.Array
    b1: jax.Array
    bp: jax.Array
    Tc1: jax.Array
    Tcp: jax.Array
    omega_c: jax.Array

    @classmethod
    def default(cls, dtype: Any = None, **overrides: Any) -> "Params":
        """The documented starting preset (docs/model.md), with optional overrides.

        Args:
            dtype: floating dtype of the leaves; default float64 if ``jax_enable_x64``
                is on, else float32.
            **overrides: field values to replace, e.g. ``B=2e-4``.
        """
        values = {row[0]: row[3] for row in _PARAM_TABLE}
        unknown = set(overrides) - set(values)
        if unknown:
            raise ValueError(f"Params has no field(s) {sorted(unknown)}; fields: {PARAM_FIELDS}")
        values.update(overrides)
        return cls.from_dict(values, dtype=dtype)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], dtype: Any = None) -> "Params":
        """Build from a flat dict keyed by the paper's symbols (all fields required)."""
        missing = [k for k in PARAM_FIELDS if k not in values]
        extra = [k for k in values if k not in PARAM_FIELDS]
        if missing or extra:
            raise ValueError(f"Params.from_dict: missing fields {missing}, unknown fields {extra}")
        dtype = _float_dtype(dtype)
        return cls(**{k: _leaf("Params", k, values[k], dtype, PARAM_UNITS[k]) for k in PARAM_FIELDS})

    def to_dict(self) -> dict[str, Any]:
        """Flat dict ``{symbol: leaf}``; scalar leaves become Python floats."""
        out = {}
        for k in PARAM_FIELDS:
            v = np.asarray(getattr(self, k))
            out[k] = float(v) if v.ndim == 0 else v
        return out

    # Derived quantities (docs/model.md, "Derived quantities").
    @property
    def n(self) -> jax.Array:
        """Gear ratio r1 / r2 [-]."""
        return self.r1 / self.r2

    @property
    def Kbar(self) -> jax.Array:
        """Mesh stiffness at the pendulum shaft, K r1 r2 [N m/rad]."""
        return self.K * self.r1 * self.r2

    @property
    def Cbar(self) -> jax.Array:
        """Mesh damping at the pendulum shaft, C r1 r2 [N m s/rad]."""
        return self.C * self.r1 * self.r2

    @property
    def gap(self) -> jax.Array:
        """Backlash in motor radians, B / r2 [rad]."""
        return self.B / self.r2

    @property
    def I1(self) -> jax.Array:
        """Inertia of the pendulum shaft, m l^2 + J_B + J_s [kg m^2] (one inertia; erratum 3)."""
        return self.m * self.l**2 + self.J_B + self.J_s

    def validate(self) -> "Params":
        """Raise ``ValueError`` naming the field if a concrete value is invalid.

        Checks NaN everywhere, > 0 for masses, lengths, radii, inductances and voltage
        limits, >= 0 for the rest (resistances included: R = 0 is the lossless limit). Traced leaves (inside jit) are skipped.
        """
        for k in PARAM_FIELDS:
            v = getattr(self, k)
            if isinstance(v, jax.core.Tracer):
                continue
            a = np.asarray(v, dtype=float)
            unit = PARAM_UNITS[k]
            if np.isnan(a).any():
                raise ValueError(f"Params.{k} is NaN ({k}: {PARAM_DOCS[k]})")
            if k in _POSITIVE and (a <= 0).any():
                raise ValueError(f"Params.{k} must be > 0 [{unit}], got {_show(a)}")
            if k in _NONNEGATIVE and (a < 0).any():
                raise ValueError(f"Params.{k} must be >= 0 [{unit}], got {_show(a)}")
            if k not in ("V_max_d", "V_max_a") and np.isinf(a).any():
                raise ValueError(f"Params.{k} must be finite [{unit}], got {_show(a)}")
        return self


def _show(a: np.ndarray) -> str:
    if a.ndim == 0:
        return repr(float(a))
    return f"array of shape {a.shape} with min {np.nanmin(a):g}"


CONTROLLER_FIELDS = ("N", "Tt", "B_hat", "preload", "k_bi")
"""The controller's parameters besides the per-mode gains (one value per run)."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=["kp", "ki", "kd"] + list(CONTROLLER_FIELDS),
                   meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Gains:
    """The controller's parameters: PID gains of the three mode controllers (Algorithm 2),
    indexed by contact mode p, and what the compensation schemes need.

    Attributes:
        kp: (..., 3) proportional gains [V/rad]; index 0 positive contact (drive),
            1 gap (anti-drive), 2 negative contact (drive).
        ki: (..., 3) integral gains [V/(rad s)].
        kd: (..., 3) derivative gains [V s/rad].
        N: (...) derivative-filter coefficient [rad/s], shared by all modes:
            D(s) = kd s / (1 + s/N).
        Tt: (...) tracking time constant of the back-calculation anti-windup [s]
            (``anti_windup="back_calculation"``): the integral is driven back at
            (V_sat - V_cmd) / Tt; default 0.63 s = sqrt(Ti Td) of the default drive gains,
            Astrom and Hagglund's rule of thumb.
        B_hat: (...) the backlash the controller assumes [m]: its mode detection (the
            switched PID) and gap estimate (the backlash inverse) use it with the measured
            angles. NaN (the default): the plant's own B.
        preload: (...) bias torque of the ``"preload"`` scheme [N m]: the anti-drive pushes
            the pendulum in +theta1 with this torque, so the drive works against it and the
            mesh stays on its positive flank; default 0.04 N m (80 % of the preset
            anti-drive's stall torque K2a V_max_a / R_a).
        k_bi: (...) gap-closing gain of the ``"backlash_inverse"`` scheme [V/rad of motor
            angle]: inside the estimated gap the drive adds k_bi times the distance to the
            flank its command points at; default 240 V/rad (24 V for the preset's 0.1 rad
            gap).

    The drive-only baseline uses index 0 in every mode.
    """

    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    N: jax.Array = 100.0
    Tt: jax.Array = 0.63
    B_hat: jax.Array = float("nan")
    preload: jax.Array = 0.04
    k_bi: jax.Array = 240.0

    @classmethod
    def default(cls, dtype: Any = None) -> "Gains":
        """Gains that stabilise ``Params.default()``; see ``DEFAULT_GAINS_SOURCE``."""
        dtype = _float_dtype(dtype)
        return cls(*(jnp.asarray(v, dtype=dtype) for v in _DEFAULT_GAINS),
                   **{k: jnp.asarray(v, dtype=dtype) for k, v in _CONTROLLER_DEFAULTS.items()})

    @classmethod
    def from_arrays(cls, kp: Any, ki: Any, kd: Any, N: Any = 100.0, dtype: Any = None, **controller: Any) -> "Gains":
        """Build from array-likes, converting to ``dtype`` (default as ``Params.default``).

        ``controller`` may give any of Tt, B_hat, preload, k_bi (defaults otherwise)."""
        dtype = _float_dtype(dtype)
        extra = set(controller) - set(CONTROLLER_FIELDS[1:])
        if extra:
            raise ValueError(f"Gains.from_arrays: unknown field(s) {sorted(extra)}; fields: {CONTROLLER_FIELDS}")
        values = {**_CONTROLLER_DEFAULTS, "N": N, **controller}
        return cls(*(_leaf("Gains", k, v, dtype, _GAIN_UNITS[k]) for k, v in (("kp", kp), ("ki", ki), ("kd", kd))),
                   **{k: _leaf("Gains", k, values[k], dtype, _GAIN_UNITS[k]) for k in CONTROLLER_FIELDS})

    def to_flat(self) -> dict[str, Any]:
        """The gains as a flat dict keyed by ``GAIN_FIELDS`` (``kp0`` ... ``kd2``, ``N``).

        The table form (sweep columns, CSV, JSON): ``kp0`` is ``kp[..., 0]``. Values are
        the (possibly batched, possibly traced) array leaves.
        """
        out = {f"{name}{k}": getattr(self, name)[..., k] for name in ("kp", "ki", "kd") for k in range(3)}
        out.update({k: getattr(self, k) for k in CONTROLLER_FIELDS})
        return out

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], dtype: Any = None, default: "Gains | None" = None) -> "Gains":
        """Inverse of :meth:`to_flat`; fields missing from ``values`` come from ``default``.

        Args:
            values: mapping with any of ``GAIN_FIELDS``; each value a scalar or a batch.
            dtype: floating dtype (default as ``Params.default``).
            default: gains for the fields not given (default ``Gains.default()``).
        """
        extra = [k for k in values if k not in GAIN_FIELDS]
        if extra:
            raise ValueError(f"Gains.from_flat: unknown field(s) {extra}; fields: {GAIN_FIELDS}")
        dtype = _float_dtype(dtype)
        base = (cls.default(dtype) if default is None else default).to_flat()
        base.update(values)
        arrays = {}
        for name in ("kp", "ki", "kd"):
            cols = [jnp.asarray(base[f"{name}{k}"], dtype) for k in range(3)]
            shape = jnp.broadcast_shapes(*(c.shape for c in cols))
            arrays[name] = jnp.stack([jnp.broadcast_to(c, shape) for c in cols], axis=-1)
        return cls(**arrays, **{k: jnp.asarray(base[k], dtype) for k in CONTROLLER_FIELDS})

    def validate(self) -> "Gains":
        """Raise ``ValueError`` if a gain array is not (..., 3) or not finite, or N <= 0."""
        for k in ("kp", "ki", "kd"):
            v = getattr(self, k)
            shape = np.shape(v)
            if len(shape) == 0 or shape[-1] != 3:
                raise ValueError(
                    f"Gains.{k} must have shape (..., 3), one gain per contact mode (0 positive, "
                    f"1 gap, 2 negative); got shape {shape}"
                )
            if not isinstance(v, jax.core.Tracer) and not np.isfinite(np.asarray(v, dtype=float)).all():
                raise ValueError(f"Gains.{k} must be finite, got NaN or inf")
        rules = {"N": ("derivative filter", "rad/s", "> 0"), "Tt": ("tracking time constant", "s", "> 0"),
                 "B_hat": ("assumed backlash", "m", ">= 0 or NaN (the plant's B)"),
                 "preload": ("preload torque", "N m", "finite"), "k_bi": ("gap-closing gain", "V/rad", ">= 0")}
        for k, (what, unit, rule) in rules.items():
            v = getattr(self, k)
            if isinstance(v, jax.core.Tracer):
                continue
            a = np.asarray(v, dtype=float)
            nan_ok = k == "B_hat"
            bad = (np.isinf(a) | (np.isnan(a) & (not nan_ok))).any()
            if rule.startswith(">"):
                with np.errstate(invalid="ignore"):
                    bad |= bool(((a <= 0) if rule.startswith("> 0") else (a < 0)).any())
            if bad:
                raise ValueError(f"Gains.{k} ({what}, {unit}) must be {rule}, got {_show(a)}")
        return self


# Default gains, one column per mode: PID with a double real zero, C(s) = k (s + z)^2 / s
# with the derivative filtered at N = 100 rad/s, tuned on the linearised mode plants of
# Params.default() (V_d -> theta1 in positive contact, V_a -> theta1 in the gap) for a 60 deg
# phase margin at Table 2's crossover frequencies, read as rad/s: 8.36 rad/s (modes 0 and 2,
# whose linearisations coincide in the corrected model) and 23.4867 rad/s (mode 1).
_DEFAULT_GAINS = (
    (25.8666941, 5790.66511, 25.8666941),  # kp [V/rad]
    (20.5591261, 8666.48307, 20.5591261),  # ki [V/(rad s)]
    (8.13611754, 967.284021, 8.13611754),  # kd [V s/rad]
)
_GAIN_UNITS = {"kp": "V/rad", "ki": "V/(rad s)", "kd": "V s/rad", "N": "rad/s", "Tt": "s", "B_hat": "m",
               "preload": "N m", "k_bi": "V/rad"}
_CONTROLLER_DEFAULTS = {"N": 100.0, "Tt": 0.63, "B_hat": float("nan"), "preload": 0.04, "k_bi": 240.0}


def _leaf(owner: str, field: str, value: Any, dtype: Any, unit: str = "") -> jax.Array:
    """``value`` as a float leaf of ``owner``, or a ValueError that names the field."""
    try:
        return jnp.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        unit = f" [{unit}]" if unit else ""
        raise ValueError(f"{owner}: {field}{unit} must be a number or an array of numbers, got {value!r}") from None


DEFAULT_GAINS_DESIGN = {
    "form": "PID2Z",
    "crossovers": (8.36, 23.4867, 8.36),  # rad/s, modes 0, 1, 2
    "phase_margins": (60.0, 60.0, 60.0),  # deg
    "N": 100.0,  # rad/s
}
"""How ``Gains.default()`` was designed: ``pidtune_modes(Params.default(), **DEFAULT_GAINS_DESIGN)``
returns it (tests/test_pidtune.py). The crossovers are the paper's Table 2 frequencies
read as rad/s (8.36 for both contact modes, whose linearisations coincide in the
corrected model; 23.4867 for the gap), each with MATLAB's default 60 deg margin."""

DEFAULT_GAINS_SOURCE = (
    "double-real-zero PID with derivative filter N = 100 rad/s, 60 deg phase margin at "
    "8.36 rad/s (modes 0, 2: drive, contact) and 23.4867 rad/s (mode 1: anti-drive, gap), "
    "on the linearised plants of Params.default()"
)
