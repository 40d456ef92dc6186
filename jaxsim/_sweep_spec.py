"""Sweep definitions: which fields of ``Params`` / ``Gains`` vary, and how they are sampled.

A sweep is a table of samples, one row per closed-loop run. Its columns are built from
three kinds of dimension:

* :class:`Grid` axes (explicit values, ``linspace``, ``geomspace``) combine as a
  Cartesian product, the first axis outermost;
* :class:`Random` dimensions draw ``n`` values from a distribution (:class:`Uniform`,
  :class:`Normal`, :class:`LogNormal`; the last two optionally truncated to
  ``[low, high]``);
* :class:`Values` dimensions give ``n`` explicit values (zipped with the random draws).

Every grid point is combined with the same ``n`` draws (common random numbers), so two
grid points differ only in the grid fields. The ``controllers`` of a sweep ("switched",
"drive_only") form the outermost axis, so the two schemes see identical samples.
Sample ``i`` is ``(controller, point, draw) = divmod`` of ``i`` by ``(G n, n)``.

Values are absolute, or, with ``relative=True``, factors of the base value. A dimension
with several fields sets all of them from one value (e.g. ``("K1d", "K2d")``: one motor
constant); a :class:`Random` dimension with several fields draws each field
independently unless ``shared=True``. The gain arrays are addressed per mode (``kp0``,
``kp1``, ``kp2``, ``ki0`` ... ``kd2``) or all modes at once (``kp``, ``ki``, ``kd``), plus
the filter coefficient ``N``.

Everything here is plain numpy (no JAX tracing), so a definition is checked and sampled
completely before any compute: an invalid one raises ``ValueError`` naming the problem.
The resolved sweep is checked whatever is swept: the base parameters and gains (preset
plus overrides) and every sample row obey the fields' rules. Types are strict: a flag is
a bool, a number a real number (never a string or a bool), a count an int.

:func:`fingerprint_inputs` lists everything that fixes a sweep's numbers (the resolved
parameters, gains, reference and options, the package and JAX versions); a sweep
directory resumes only under the same inputs (``jaxsim._sweep_store``).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import hashlib
import inspect
import itertools
import json
import math
import numbers
import os
from statistics import NormalDist
from typing import Any, Mapping, Sequence, Union

import numpy as np

from ._control import ANTI_WINDUP, CONTROLLERS
from ._params import _NONNEGATIVE, _POSITIVE, GAIN_FIELDS, PARAM_FIELDS, PARAM_UNITS, Gains, Params


SCENARIO_FIELDS: tuple[str, ...] = ("disturbance_scale", "noise_theta1", "noise_theta_p", "counts_theta1",
                                     "counts_theta_p")
"""Per-run scenario fields: a factor on the ``[disturbance]`` signal (its levels,
amplitudes or std and offset), and the ``jaxsim.Sensor`` noise [rad] and encoder
resolutions [counts/rev] (0: none)."""

FIELDS: tuple[str, ...] = PARAM_FIELDS + GAIN_FIELDS + SCENARIO_FIELDS
"""Every field a sweep may vary."""

# Aliases that expand to several atomic fields set from one value.
_ALIASES = {g: tuple(f"{g}{k}" for k in range(3)) for g in ("kp", "ki", "kd")}

PHYSICAL_FIELDS: tuple[str, ...] = (
    "m", "l", "J_s", "J_p", "r1", "r2", "K", "C", "B", "R_d", "L_d", "K1d", "K2d", "R_a", "L_a", "K1a", "K2a",
)
"""The uncertain physical parameters of the Monte Carlo study: every ``Params`` field but
g (a constant), J_B (0 in the preset, so a relative spread leaves it 0) and the voltage
limits (a design choice, not a physical uncertainty)."""

REFERENCE_KINDS = ("paper", "step", "steps", "square_wave", "sine")
DISTURBANCE_KINDS = ("step", "steps", "square_wave", "sine", "random")
_METHODS = ("rk4", "heun", "euler")
_CONTACT_LAWS = ("linear", "no_pull")
_DTYPES = ("float64", "float32")
_GAIN_UNITS = {"kp": "V/rad", "ki": "V/(rad s)", "kd": "V s/rad", "N": "rad/s", "Tt": "s", "B_hat": "m",
               "preload": "N m", "k_bi": "V/rad"}
_SCALAR_GAINS = ("N", "Tt", "B_hat", "preload", "k_bi")
_SCENARIO_UNITS = {"disturbance_scale": "1", "noise_theta1": "rad", "noise_theta_p": "rad",
                   "counts_theta1": "counts/rev", "counts_theta_p": "counts/rev"}

FORMAT = "jaxsim-sweep/2"
"""Format of sweep directories and chunk files (2: chunks carry a fingerprint and a
SHA-256 checksum; the fingerprint covers the resolved inputs and the versions)."""


# --------------------------------------------------------------------------------------
# Strict values
# --------------------------------------------------------------------------------------


def _is_number(v: Any) -> bool:
    """A real number: int or float (numpy's too, 0-d arrays included), never a bool or a string."""
    if isinstance(v, (bool, np.bool_)):
        return False
    if isinstance(v, numbers.Real):
        return True
    dtype = getattr(v, "dtype", None)
    return dtype is not None and np.ndim(v) == 0 and np.dtype(dtype).kind in "iuf"


def _is_int(v: Any) -> bool:
    """An integer, never a bool (``True`` is an int to Python, not a count to a user)."""
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def _numbers_only(v: Any) -> bool:
    """A number or a (nested) sequence / array of numbers."""
    dtype = getattr(v, "dtype", None)
    if dtype is not None and np.ndim(v) > 0:
        return np.dtype(dtype).kind in "iuf"
    if isinstance(v, (list, tuple)):
        return all(_numbers_only(x) for x in v)
    return _is_number(v)


def _describe(v: Any) -> str:
    """A wrong value as an error message shows it: its (TOML) type, then the value."""
    if isinstance(v, (bool, np.bool_)):
        return f"the boolean {'true' if v else 'false'}"
    if isinstance(v, str):
        return f"the string {v!r}"
    if _is_int(v):
        return f"the integer {int(v)}"
    if _is_number(v):
        return f"the float {float(v)!r}"
    if isinstance(v, Mapping):
        return "a table"
    if isinstance(v, (list, tuple)):
        text = repr(list(v))
        return f"the list {text if len(text) <= 60 else text[:57] + '...'}"
    if v is None:
        return "nothing (None)"
    return f"{type(v).__name__} {v!r}"


def _flag(v: Any, name: str, what: str) -> bool:
    # bool("false") is True: a string must never pass for a flag.
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{what}: {name} must be true or false, got {_describe(v)}")
    return bool(v)


def _float_tuple(vals: Any, what: str) -> tuple[float, ...]:
    if isinstance(vals, (str, bytes)) or not _numbers_only(vals):
        raise ValueError(f"{what}: values must be numbers, got {_describe(vals)}")
    return tuple(float(v) for v in np.ravel(np.asarray(vals, dtype=float)))


# --------------------------------------------------------------------------------------
# Distributions
# --------------------------------------------------------------------------------------


def _open_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    """n uniforms in the open interval (0, 1): (k + 1/2) / 2^53 for k uniform in [0, 2^53)."""
    return (rng.integers(0, 2**53, size=n, dtype=np.int64).astype(np.float64) + 0.5) * 2.0**-53


_STD_NORMAL = NormalDist()
_ppf = np.vectorize(_STD_NORMAL.inv_cdf, otypes=[float])
_cdf = np.vectorize(_STD_NORMAL.cdf, otypes=[float])


def _truncated_standard_normal(u: np.ndarray, a: float, b: float) -> np.ndarray:
    """Inverse-CDF map of uniforms ``u`` to a standard normal truncated to [a, b].

    Exact (no rejection), so the draws depend only on ``u``. Sampling the lower tail by
    symmetry keeps the CDF values away from 1, where they would lose precision.
    """
    if a > 0:
        return -_truncated_standard_normal(u, -b, -a)
    lo, hi = float(_cdf(a)), float(_cdf(b))
    return _ppf(lo + (hi - lo) * u)


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Uniform on [low, high].

    Attributes:
        low, high: bounds, ``low <= high`` (absolute, or factors with ``relative=True``).
    """

    low: float
    high: float

    def check(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low <= self.high):
            raise ValueError(f"uniform: need finite low <= high, got low={self.low}, high={self.high}")

    def support(self) -> tuple[float, float]:
        return float(self.low), float(self.high)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return self.low + (self.high - self.low) * _open_unit(rng, n)


@dataclasses.dataclass(frozen=True)
class Normal:
    """Normal N(mean, std^2), optionally truncated to [low, high] (exact inverse-CDF draw).

    Attributes:
        mean, std: location and scale, ``std >= 0``.
        low, high: truncation bounds (default none).
    """

    mean: float
    std: float
    low: float = -math.inf
    high: float = math.inf

    def check(self) -> None:
        if not (math.isfinite(self.mean) and math.isfinite(self.std) and self.std >= 0):
            raise ValueError(f"normal: need a finite mean and std >= 0, got mean={self.mean}, std={self.std}")
        if not self.low < self.high:
            raise ValueError(f"normal: truncation needs low < high, got low={self.low}, high={self.high}")
        if self.std == 0 and not (self.low <= self.mean <= self.high):
            raise ValueError(f"normal: std = 0 puts all mass at mean={self.mean}, outside [{self.low}, {self.high}]")
        if self.std > 0:
            a, b = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
            if float(_cdf(min(b, 38.0))) - float(_cdf(max(a, -38.0))) < 1e-12 and a > -38 and b < 38:
                raise ValueError(f"normal: [low, high] = [{self.low}, {self.high}] holds (almost) no probability")

    def support(self) -> tuple[float, float]:
        if self.std == 0:
            return float(self.mean), float(self.mean)
        return float(self.low), float(self.high)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        u = _open_unit(rng, n)
        if self.std == 0:
            return np.full(n, float(self.mean))
        a, b = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
        x = self.mean + self.std * _truncated_standard_normal(u, a, b)
        return np.clip(x, self.low, self.high)  # guards the last ulp of the inverse CDF


@dataclasses.dataclass(frozen=True)
class LogNormal:
    """Log-normal: ``exp(N(mu, sigma^2))``, optionally truncated to [low, high] (> 0).

    ``mu`` and ``sigma`` are the mean and standard deviation of the logarithm (numpy's
    ``lognormal(mean, sigma)``); the median is ``exp(mu)``, so ``mu = 0`` with
    ``relative=True`` centres the factors on 1.

    Attributes:
        mu, sigma: of the underlying normal, ``sigma >= 0``.
        low, high: truncation bounds on the value (default 0 and inf: none).
    """

    mu: float
    sigma: float
    low: float = 0.0
    high: float = math.inf

    def check(self) -> None:
        if not (math.isfinite(self.mu) and math.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"lognormal: need a finite mu and sigma >= 0, got mu={self.mu}, sigma={self.sigma}")
        if not (0 <= self.low < self.high):
            raise ValueError(f"lognormal: truncation needs 0 <= low < high, got low={self.low}, high={self.high}")

    def support(self) -> tuple[float, float]:
        if self.sigma == 0:
            v = math.exp(self.mu)
            return v, v
        return float(self.low), float(self.high)  # the lower bound 0 itself is never drawn

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        log_low = -math.inf if self.low == 0 else math.log(self.low)
        log_high = math.log(self.high) if math.isfinite(self.high) else math.inf
        return np.exp(Normal(self.mu, self.sigma, log_low, log_high).sample(rng, n))


Distribution = Union[Uniform, Normal, LogNormal]
_DISTRIBUTIONS = {"uniform": Uniform, "normal": Normal, "lognormal": LogNormal}


def uniform(low: float, high: float) -> Uniform:
    """Uniform distribution on [low, high]."""
    return Uniform(float(low), float(high))


def normal(mean: float, std: float, low: float = -math.inf, high: float = math.inf) -> Normal:
    """Normal distribution, truncated to [low, high] if given."""
    return Normal(float(mean), float(std), float(low), float(high))


def lognormal(mu: float, sigma: float, low: float = 0.0, high: float = math.inf) -> LogNormal:
    """Log-normal ``exp(N(mu, sigma^2))``, truncated to [low, high] if given."""
    return LogNormal(float(mu), float(sigma), float(low), float(high))


# --------------------------------------------------------------------------------------
# Dimensions
# --------------------------------------------------------------------------------------


def _fields_tuple(fields: Union[str, Sequence[str]]) -> tuple[str, ...]:
    if isinstance(fields, str):
        fields = (fields,)
    if not isinstance(fields, (tuple, list)):
        raise ValueError(f"a sweep dimension's fields must be a name or a list of names, got {_describe(fields)}")
    fields = tuple(fields)
    if not fields:
        raise ValueError("a sweep dimension needs at least one field")
    for f in fields:
        if not isinstance(f, str):
            raise ValueError(f"field names must be strings, got {f!r}")
    return fields


@dataclasses.dataclass(frozen=True)
class Grid:
    """A grid axis: every value of ``values`` sets all ``fields``.

    Attributes:
        fields: field names (atomic, or an alias such as ``kp``), set together.
        values: (k,) grid values, absolute or (``relative``) factors of the base values.
        relative: multiply the base value instead of replacing it.
    """

    fields: tuple[str, ...]
    values: tuple[float, ...]
    relative: bool = False


@dataclasses.dataclass(frozen=True)
class Random:
    """A random dimension: ``n`` draws from ``dist`` for the sweep's ``n``.

    Attributes:
        fields: field names; each is drawn independently unless ``shared``.
        dist: a :class:`Uniform`, :class:`Normal` or :class:`LogNormal`.
        relative: the draws are factors of the base values.
        shared: one draw sets all fields (e.g. a motor constant K1d = K2d).
    """

    fields: tuple[str, ...]
    dist: Distribution
    relative: bool = False
    shared: bool = False


@dataclasses.dataclass(frozen=True)
class Values:
    """Explicit per-draw values, zipped with the random draws (length ``n``).

    Attributes:
        fields: field names, set together.
        values: (n,) values, absolute or (``relative``) factors.
        relative: multiply the base value.
    """

    fields: tuple[str, ...]
    values: tuple[float, ...]
    relative: bool = False


Dimension = Union[Grid, Random, Values]


def grid(fields: Union[str, Sequence[str]], values: Any, *, relative: bool = False) -> Grid:
    """A grid axis over ``values`` (numbers) for ``fields`` (set together)."""
    fields = _fields_tuple(fields)
    what = f"grid over {', '.join(fields)}"
    return Grid(fields, _float_tuple(values, what), _flag(relative, "relative", what))


def random(fields: Union[str, Sequence[str]], dist: Distribution, *, relative: bool = False,
           shared: bool = False) -> Random:
    """A random dimension: ``fields`` drawn from ``dist`` (independently unless ``shared``)."""
    fields = _fields_tuple(fields)
    what = f"random over {', '.join(fields)}"
    return Random(fields, dist, _flag(relative, "relative", what), _flag(shared, "shared", what))


def values(fields: Union[str, Sequence[str]], vals: Any, *, relative: bool = False) -> Values:
    """Explicit values (numbers, one per draw) for ``fields``."""
    fields = _fields_tuple(fields)
    what = f"values over {', '.join(fields)}"
    return Values(fields, _float_tuple(vals, what), _flag(relative, "relative", what))


# --------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A complete sweep definition: base point, dimensions, scenario and options.

    Attributes:
        dimensions: the :class:`Grid`, :class:`Random` and :class:`Values` dimensions.
        n: number of draws of the random / explicit dimensions (None: none exist).
        seed: seed of the random draws (each field's stream is keyed by the seed and the
            field name, so adding a dimension leaves the other draws unchanged).
        base: overrides of ``Params.default()`` for the fields not swept [SI].
        base_gains: overrides of ``Gains.default()``: ``kp``/``ki``/``kd`` (3,) lists and
            ``N``.
        controllers: schemes to run every sample under (outermost axis): any of
            ``jaxsim.CONTROLLERS``.
        reference: ``{"kind": one of REFERENCE_KINDS, **arguments}`` (default the paper's).
        disturbance: ``{"kind": one of DISTURBANCE_KINDS, **arguments}``: a load torque
            [N m] on the pendulum shaft (the arguments of ``jaxsim.step``, ``steps``,
            ``square_wave``, ``sine`` in N m, or ``random``: those of
            ``jaxsim.random_disturbance`` but the seed), or None. A random disturbance
            gets one seed per grid point and draw, derived from ``seed``: every
            controller sees the same disturbance (common random numbers), and a row's
            signal depends on nothing but its point and draw.
        sensor: base values of the sensor fields (``SCENARIO_FIELDS`` noise_* [rad],
            counts_* [counts/rev]); a sweep with a sensor field given or swept measures
            through ``jaxsim.Sensor``, seeded per grid point and draw like the
            disturbance.
        anti_windup: ``"clamp"`` or ``"back_calculation"`` (see ``simulate``).
        t_final, dt: horizon and fixed step [s].
        method, contact_law, controller_period, divergence_threshold: passed to
            ``simulate``.
        metrics_every: metrics are computed on every k-th step (1: the full grid).
        settling_threshold: band of the step metrics (fraction of each step, MATLAB ST).
        dtype: ``"float64"`` (needs ``jax_enable_x64``) or ``"float32"``.
        name: label for outputs.
    """

    dimensions: tuple[Dimension, ...] = ()
    n: int | None = None
    seed: int = 0
    base: Mapping[str, float] = dataclasses.field(default_factory=dict)
    base_gains: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    controllers: tuple[str, ...] = ("switched",)
    reference: Mapping[str, Any] = dataclasses.field(default_factory=lambda: {"kind": "paper"})
    disturbance: Mapping[str, Any] | None = None
    sensor: Mapping[str, float] = dataclasses.field(default_factory=dict)
    anti_windup: str = "clamp"
    t_final: float = 20.0
    dt: float = 1e-3
    method: str = "rk4"
    contact_law: str = "linear"
    controller_period: float | None = None
    divergence_threshold: float = 1e6
    metrics_every: int = 1
    settling_threshold: float = 0.02
    dtype: str = "float64"
    name: str = "sweep"

    # -- derived sizes --------------------------------------------------------------

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """Sizes of the grid axes, in order."""
        return tuple(len(d.values) for d in self.dimensions if isinstance(d, Grid))

    @property
    def n_points(self) -> int:
        """Number of grid points (1 without grid axes)."""
        return math.prod(self.grid_shape)

    @property
    def n_draws(self) -> int:
        """Draws per grid point (1 without random / explicit dimensions)."""
        return 1 if self.n is None else int(self.n)

    @property
    def n_samples(self) -> int:
        """Rows of the sweep: controllers x grid points x draws."""
        return len(self.controllers) * self.n_points * self.n_draws

    @property
    def n_steps(self) -> int:
        return round(self.t_final / self.dt)

    @property
    def n_saved(self) -> int:
        """Samples per run on the metric grid (t = 0 included)."""
        return self.n_steps // self.metrics_every + 1

    # -- serialisation ----------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (inverse of :meth:`from_dict`)."""
        dims = []
        for d in self.dimensions:
            if isinstance(d, Grid):
                dims.append({"type": "grid", "fields": list(d.fields), "values": list(d.values), "relative": d.relative})
            elif isinstance(d, Values):
                dims.append({"type": "values", "fields": list(d.fields), "values": list(d.values), "relative": d.relative})
            else:
                name = {Uniform: "uniform", Normal: "normal", LogNormal: "lognormal"}[type(d.dist)]
                dist = {k: _json_float(v) for k, v in dataclasses.asdict(d.dist).items()}
                dims.append({"type": "random", "fields": list(d.fields), "dist": name, **dist,
                             "relative": d.relative, "shared": d.shared})
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "dimensions"}
        out["base"] = {k: _json_float(v) for k, v in dict(self.base).items()}
        out["base_gains"] = {k: (np.asarray(v, dtype=float).tolist()) for k, v in dict(self.base_gains).items()}
        out["controllers"] = list(self.controllers)
        out["reference"] = {k: (np.asarray(v, dtype=float).tolist() if k != "kind" else v)
                            for k, v in dict(self.reference).items()}
        if self.disturbance is not None:
            out["disturbance"] = {k: (v if k in ("kind", "n_components") else np.asarray(v, dtype=float).tolist())
                                  for k, v in dict(self.disturbance).items()}
        out["sensor"] = {k: float(v) for k, v in dict(self.sensor).items()}
        out["divergence_threshold"] = _json_float(self.divergence_threshold)
        out["dimensions"] = dims
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Sweep":
        """Build from :meth:`to_dict` output (JSON)."""
        d = dict(d)
        dims = []
        for e in d.pop("dimensions", []):
            e = dict(e)
            kind = e.pop("type")
            if kind == "grid":
                dims.append(grid(e["fields"], e["values"], relative=e.get("relative", False)))
            elif kind == "values":
                dims.append(values(e["fields"], e["values"], relative=e.get("relative", False)))
            else:
                dist = _DISTRIBUTIONS[e.pop("dist")](**{k: float(v) for k, v in e.items()
                                                        if k not in ("fields", "relative", "shared")})
                dims.append(random(e["fields"], dist, relative=e.get("relative", False), shared=e.get("shared", False)))
        d["controllers"] = tuple(d.get("controllers", ("switched",)))
        d["base"] = {k: float(v) for k, v in d.get("base", {}).items()}
        return cls(dimensions=tuple(dims), **d)

    def fingerprint(self, trajectories_every: int | None = None) -> str:
        """SHA-256 of :func:`fingerprint_inputs` (what a resume, a merge and a chunk check)."""
        return hashlib.sha256(json.dumps(fingerprint_inputs(self, trajectories_every), sort_keys=True).encode()).hexdigest()


def _json_float(v: Any) -> Any:
    v = float(v)
    return v if math.isfinite(v) else ("inf" if v > 0 else ("-inf" if v < 0 else "nan"))


# --------------------------------------------------------------------------------------
# Validation and sampling
# --------------------------------------------------------------------------------------


def _suggest(name: str, choices: Sequence[str]) -> str:
    close = [c for c in choices if c.lower() == str(name).lower()] or difflib.get_close_matches(str(name), choices, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _expand(fields: tuple[str, ...]) -> tuple[str, ...]:
    out = []
    for f in fields:
        if f in _ALIASES:
            out.extend(_ALIASES[f])
        elif f in FIELDS:
            out.append(f)
        else:
            raise ValueError(
                f"unknown sweep field {f!r}" + _suggest(f, FIELDS + tuple(_ALIASES))
                + f"; Params fields: {', '.join(PARAM_FIELDS)}; gain fields: {', '.join(GAIN_FIELDS)} "
                "or kp/ki/kd for all three modes"
            )
    return tuple(out)


def _check_number_table(table: str, values: Mapping[str, Any], fields: Sequence[str], units: Mapping[str, str],
                        what: str) -> None:
    """Every key of the TOML table ``[table]`` one of ``fields``, every value a number."""
    for k, v in values.items():
        if k not in fields:
            raise ValueError(f"[{table}]: unknown {what} {k!r}{_suggest(k, fields)}; fields: {', '.join(fields)}")
        if not _is_number(v):
            raise ValueError(f"[{table}] {k} must be a number [{units[k]}], got {_describe(v)}")


def base_values(spec: Sweep) -> dict[str, float]:
    """Base value of every atomic field (Params preset + overrides, Gains default + overrides).

    Checks the overrides' names and types (numbers; ``kp``/``ki``/``kd`` three numbers
    each), not their values: :func:`validate` does that.
    """
    if not isinstance(spec.base, Mapping):
        raise ValueError(f"[base] must be a table of Params overrides, got {_describe(spec.base)}")
    if not isinstance(spec.base_gains, Mapping):
        raise ValueError(f"[gains] must be a table (kp, ki, kd, N, Tt, B_hat, preload, k_bi), got "
                         f"{_describe(spec.base_gains)}")
    if not isinstance(spec.sensor, Mapping):
        raise ValueError(f"[sensor] must be a table of sensor fields, got {_describe(spec.sensor)}")
    _check_number_table("sensor", spec.sensor, SCENARIO_FIELDS[1:], _SCENARIO_UNITS, "sensor field")
    _check_number_table("base", spec.base, PARAM_FIELDS, PARAM_UNITS, "Params field")
    for k, v in spec.base_gains.items():
        if k not in _GAIN_UNITS:
            raise ValueError(f"[gains]: unknown gain field {k!r}{_suggest(k, tuple(_GAIN_UNITS))}; "
                             f"use kp, ki, kd (3 values each: modes 0, 1, 2) and {', '.join(_SCALAR_GAINS)}")
        if k in _SCALAR_GAINS and not _is_number(v):
            raise ValueError(f"[gains] {k} must be a number [{_GAIN_UNITS[k]}], got {_describe(v)}")
        if k not in _SCALAR_GAINS and (isinstance(v, (str, bytes)) or not _numbers_only(v) or np.shape(v) != (3,)):
            raise ValueError(f"[gains] {k} must be 3 numbers [{_GAIN_UNITS[k]}] (modes 0, 1, 2), got {_describe(v)}")
    with _host64():
        p = Params.default(dtype=np.float64).to_dict()
        g = Gains.default(dtype=np.float64)
    p.update({k: float(v) for k, v in spec.base.items()})
    out = {k: float(v) for k, v in p.items()}
    for name in ("kp", "ki", "kd"):
        arr = np.asarray(spec.base_gains.get(name, np.asarray(getattr(g, name))), dtype=float)
        for k in range(3):
            out[f"{name}{k}"] = float(arr[k])
    for k in _SCALAR_GAINS:
        out[k] = float(spec.base_gains.get(k, np.asarray(getattr(g, k))))
    out["disturbance_scale"] = 1.0
    out.update((k, float(spec.sensor.get(k, 0.0))) for k in SCENARIO_FIELDS[1:])
    return out


def _field_rule(field: str) -> str | None:
    if field in _POSITIVE or field in ("N", "Tt"):
        return "> 0"
    if field in _NONNEGATIVE or field in ("B_hat", "k_bi") or field in SCENARIO_FIELDS[1:]:
        return ">= 0"
    return None


def _unit(field: str) -> str:
    if field in PARAM_UNITS:
        return PARAM_UNITS[field]
    if field in _SCENARIO_UNITS:
        return _SCENARIO_UNITS[field]
    return _GAIN_UNITS[field if field in _SCALAR_GAINS else field[:2]]


def _bad_values(field: str, a: np.ndarray) -> np.ndarray:
    """Mask of the values of ``field`` its rule forbids (NaN always but for B_hat, where it
    means the plant's B; inf except voltage limits; fractional encoder counts)."""
    a = np.asarray(a, dtype=float)
    rule = _field_rule(field)
    if field == "B_hat":
        a = np.where(np.isnan(a), 0.0, a)
    bad = np.isnan(a)
    if field.startswith("counts_"):
        with np.errstate(invalid="ignore"):
            bad |= a != np.round(a)
    if rule == "> 0":
        bad |= ~(a > 0)
    elif rule == ">= 0":
        bad |= ~(a >= 0)
    if field not in ("V_max_d", "V_max_a"):  # inf is "no limit" for a voltage limit only
        bad |= np.isinf(a)
    return bad


def _value_problem(field: str, v: float) -> str:
    """What is wrong with one value ``v`` of ``field`` (one that :func:`_bad_values` flags)."""
    unit = _unit(field)
    if math.isnan(v):
        return f"is NaN [{unit}]"
    rule = _field_rule(field)
    if rule == "> 0" and not v > 0 or rule == ">= 0" and not v >= 0:
        return f"must be {rule} [{unit}], got {v!r}"
    if field.startswith("counts_") and math.isfinite(v):
        return f"must be a whole number [{unit}], got {v!r}"
    return f"must be finite [{unit}], got {v!r}"


def _check_base(base: Mapping[str, float]) -> None:
    """The resolved base point: every Params field and gain obeys its rule, swept or not."""
    for f in PARAM_FIELDS:
        if _bad_values(f, base[f]):
            raise ValueError(f"[base] {f} {_value_problem(f, base[f])}")
    for name in ("kp", "ki", "kd"):
        for k in range(3):
            v = base[f"{name}{k}"]
            if _bad_values(f"{name}{k}", v):
                raise ValueError(f"[gains] {name} (mode {k}) {_value_problem(f'{name}{k}', v)}")
    for k in _SCALAR_GAINS:
        if _bad_values(k, base[k]):
            raise ValueError(f"[gains] {k} {_value_problem(k, base[k])}")
    for k in SCENARIO_FIELDS[1:]:
        if _bad_values(k, base[k]):
            raise ValueError(f"[sensor] {k} {_value_problem(k, base[k])}")


def _check_support(field: str, lo: float, hi: float, what: str, lo_open: bool = False) -> None:
    """Check that every value in [lo, hi] (or (lo, hi] with ``lo_open``) is allowed for ``field``."""
    rule = _field_rule(field)
    ok = {"> 0": lo > 0 or (lo_open and lo >= 0), ">= 0": lo >= 0, None: True}[rule]
    if not ok:
        hint = " (truncate the distribution with low, or use lognormal)" if not math.isfinite(lo) else ""
        raise ValueError(f"{what}: {field} must be {rule}, but the values range over [{lo:g}, {hi:g}]{hint}")


def _dimension_labels(spec: Sweep, labels: Sequence[str] | None) -> list[str]:
    """How errors name each dimension: the TOML entry (``[[random]] #2``) or its index."""
    if labels is not None:
        return list(labels)
    out = []
    for i, d in enumerate(spec.dimensions):
        fields = getattr(d, "fields", ())
        fields = ", ".join(fields) if isinstance(fields, tuple) else repr(fields)
        out.append(f"dimension {i} ({type(d).__name__.lower()} over {fields})")
    return out


def _check_number_option(name: str, v: Any, *, positive: bool = False) -> None:
    if not _is_number(v):
        raise ValueError(f"[simulation] {name} must be a number, got {_describe(v)}")
    if math.isnan(float(v)):
        raise ValueError(f"[simulation] {name} is NaN")
    if positive and not float(v) > 0:
        raise ValueError(f"[simulation] {name} must be > 0, got {v!r}")


def validate(spec: Sweep, _labels: Sequence[str] | None = None) -> None:
    """Check a definition completely, without any compute; raise ``ValueError`` if invalid.

    Checks: types (numbers, ints, bools, strings where each belongs), known fields, the
    resolved base point (every ``Params`` field and gain of the preset plus ``base`` /
    ``base_gains``, swept or not: NaN, signs, finiteness), each field in one dimension
    only, non-empty grids, finite values, distribution parameters, that every value a
    dimension can produce respects the field's sign rule (masses, lengths, radii,
    inductances, voltage limits and N > 0; stiffness, damping, backlash, resistances,
    motor constants >= 0), ``n`` consistent with the random / explicit dimensions, the
    reference (its kind and arguments) and the scenario options. The sample rows
    themselves are checked by :func:`sample_table`.
    """
    if not isinstance(spec, Sweep):
        raise ValueError(f"expected a jaxsim.sweep.Sweep, got {type(spec).__name__}")
    if not isinstance(spec.name, str):
        raise ValueError(f"name must be a string, got {_describe(spec.name)}")
    if not isinstance(spec.dimensions, (tuple, list)):
        raise ValueError(f"dimensions must be a tuple of grid / random / values dimensions, got "
                         f"{_describe(spec.dimensions)}")
    base = base_values(spec)
    _check_base(base)
    labels = _dimension_labels(spec, _labels)
    seen: dict[str, str] = {}
    has_draws = False
    for i, d in enumerate(spec.dimensions):
        what = labels[i]
        if not isinstance(d, (Grid, Random, Values)):
            raise ValueError(f"{what}: expected grid, random or values, got {type(d).__name__}")
        try:
            atoms = _expand(_fields_tuple(d.fields))
        except ValueError as err:
            raise ValueError(f"{what}: {err}") from None
        _flag(d.relative, "relative", what)
        if isinstance(d, Random):
            _flag(d.shared, "shared", what)
        for f in atoms:
            if f in seen:
                raise ValueError(f"{what}: field {f} is already swept by {seen[f]}")
            seen[f] = what
            if d.relative and base[f] == 0:
                raise ValueError(f"{what}: relative values of {f} multiply its base value 0, so they are all 0; "
                                 "give absolute values")
        if isinstance(d, (Grid, Values)):
            vals = np.asarray(_float_tuple(d.values, what), dtype=float)
            if vals.size == 0:
                raise ValueError(f"{what}: empty list of values")
            if np.isnan(vals).any():
                raise ValueError(f"{what}: values contain NaN")
            if isinstance(d, Values):
                has_draws = True
                if spec.n is not None and vals.size != spec.n:
                    raise ValueError(f"{what}: {vals.size} values but n = {spec.n}")
            lo, hi = float(vals.min()), float(vals.max())
        else:
            has_draws = True
            if not isinstance(d.dist, (Uniform, Normal, LogNormal)):
                raise ValueError(f"{what}: unknown distribution {d.dist!r}")
            for k, v in dataclasses.asdict(d.dist).items():
                if not _is_number(v):
                    raise ValueError(f"{what}: {k} must be a number, got {_describe(v)}")
            try:
                d.dist.check()
            except ValueError as err:
                raise ValueError(f"{what}: {err}") from None
            lo, hi = d.dist.support()
        for f in atoms:
            scale = base[f] if d.relative else 1.0
            flo, fhi = (lo * scale, hi * scale) if scale >= 0 else (hi * scale, lo * scale)
            _check_support(f, flo, fhi, what, lo_open=isinstance(getattr(d, "dist", None), LogNormal))
            if isinstance(d, (Grid, Values)) and f not in ("V_max_d", "V_max_a") and not (
                    math.isfinite(flo) and math.isfinite(fhi)):
                raise ValueError(f"{what}: {f} must be finite, got values in [{flo:g}, {fhi:g}]")
    if spec.n is not None and not (_is_int(spec.n) and spec.n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {_describe(spec.n)}")
    if has_draws and spec.n is None:
        n_vals = {len(d.values) for d in spec.dimensions if isinstance(d, Values)}
        raise ValueError("random / explicit dimensions need the number of draws n"
                         + (f" (the explicit values have {sorted(n_vals)})" if n_vals else ""))
    if spec.n is not None and not has_draws:
        raise ValueError(f"n = {spec.n} given, but no random or explicit (values) dimension uses it")
    if not (_is_int(spec.seed) and spec.seed >= 0):
        raise ValueError(f"seed must be an integer >= 0, got {_describe(spec.seed)}")
    if isinstance(spec.controllers, str) or not isinstance(spec.controllers, (tuple, list)):
        raise ValueError(f"controllers must be a list of {CONTROLLERS}, got {_describe(spec.controllers)}")
    if not spec.controllers or any(c not in CONTROLLERS for c in spec.controllers):
        raise ValueError(f"controllers must be a non-empty list of {CONTROLLERS}, got {list(spec.controllers)}")
    if len(set(spec.controllers)) != len(spec.controllers):
        raise ValueError(f"controllers listed twice: {list(spec.controllers)}")
    if spec.method not in _METHODS:
        raise ValueError(f"[simulation] method must be one of {_METHODS}, got {spec.method!r}")
    if spec.contact_law not in _CONTACT_LAWS:
        raise ValueError(f"[simulation] contact_law must be one of {_CONTACT_LAWS}, got {spec.contact_law!r}")
    if spec.dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {_DTYPES}, got {spec.dtype!r}")
    for name in ("t_final", "dt", "divergence_threshold", "settling_threshold"):
        _check_number_option(name, getattr(spec, name), positive=name != "settling_threshold")
    if not (math.isfinite(spec.dt) and math.isfinite(spec.t_final)):
        raise ValueError(f"dt and t_final must be finite and > 0, got dt={spec.dt}, t_final={spec.t_final}")
    n_steps = round(spec.t_final / spec.dt)
    if n_steps < 1 or abs(n_steps * spec.dt - spec.t_final) > 1e-9 * max(1.0, spec.t_final):
        raise ValueError(f"t_final = {spec.t_final} s is not a whole number of steps dt = {spec.dt} s")
    if not (_is_int(spec.metrics_every) and spec.metrics_every >= 1 and n_steps % spec.metrics_every == 0):
        raise ValueError(f"[simulation] metrics_every must be an integer >= 1 dividing the {n_steps} steps, "
                         f"got {_describe(spec.metrics_every)}")
    if not 0 < spec.settling_threshold < 1:
        raise ValueError(f"[simulation] settling_threshold must be in (0, 1), got {spec.settling_threshold}")
    if spec.controller_period is not None:
        _check_number_option("controller_period", spec.controller_period, positive=True)
        if not math.isfinite(spec.controller_period):
            raise ValueError(f"[simulation] controller_period must be finite [s], got {spec.controller_period!r}")
        k = round(spec.controller_period / spec.dt)
        if k < 1 or abs(k * spec.dt - spec.controller_period) > 1e-9 * spec.controller_period:
            raise ValueError(f"[simulation] controller_period = {spec.controller_period} s must be a whole number "
                             f"(>= 1) of steps dt = {spec.dt} s")
    resolved_reference(spec.reference)
    make_reference(spec.reference, dtype=np.float64)  # value errors (negative times, ...) surface here
    if spec.anti_windup not in ANTI_WINDUP:
        raise ValueError(f"[simulation] anti_windup must be one of {ANTI_WINDUP}, got {_describe(spec.anti_windup)}")
    if spec.disturbance is not None:
        resolved_disturbance(spec.disturbance)
        make_disturbance(spec, np.zeros(1, np.int64), np.zeros(1, np.int64), dtype=np.float64)
    elif "disturbance_scale" in seen:
        raise ValueError(f"{seen['disturbance_scale']}: disturbance_scale scales the [disturbance] signal, "
                         "but the sweep has none")
    # A swept controller field that no run reads would give rows that differ in name only.
    readers = {"Tt": (spec.anti_windup == "back_calculation", 'anti_windup = "back_calculation" in [simulation]'),
               "preload": ("preload" in spec.controllers, 'the "preload" controller in controllers'),
               "k_bi": ("backlash_inverse" in spec.controllers, 'the "backlash_inverse" controller in controllers')}
    for field, (read, needs) in readers.items():
        if field in seen and not read:
            raise ValueError(f"{seen[field]}: {field} is swept, but no run of this sweep reads it (it needs {needs})")


def _host64():
    """Host-side values (presets, references) in exact float64, whatever ``jax_enable_x64`` says.

    A definition must sample the same numbers whether or not 64-bit JAX is on when it is
    read (the CLI reads the TOML before it configures JAX).
    """
    import jax

    return jax.enable_x64(True)


def _reference_maker(kind: str):
    from . import _signals as R

    return {"paper": R.paper_reference, "step": R.step, "steps": R.steps, "square_wave": R.square_wave,
            "sine": R.sine}[kind]


def resolved_reference(ref: Mapping[str, Any]) -> dict[str, Any]:
    """The reference with every argument, defaults filled in (JSON types).

    Args:
        ref: ``{"kind": one of REFERENCE_KINDS, **arguments}``; arguments are numbers or
            lists of numbers (times [s], levels [rad], frequencies [Hz], ...).

    Returns:
        ``{"kind": ..., argument: value, ...}`` for every argument of the signal's
        function (what fixes r(t); a changed default changes it).
    """
    if not isinstance(ref, Mapping):
        raise ValueError(f"[reference] must be a table with a kind, got {_describe(ref)}")
    kind = ref.get("kind")
    if kind not in REFERENCE_KINDS:
        raise ValueError(f"[reference] kind: the reference kind must be one of {REFERENCE_KINDS}, "
                         f"got {_describe(kind)}")
    params = {k: p for k, p in inspect.signature(_reference_maker(kind)).parameters.items() if k != "dtype"}
    out: dict[str, Any] = {"kind": kind}
    for k, v in ref.items():
        if k == "kind":
            continue
        if k not in params:
            raise ValueError(f"[reference] unknown key {k!r} for kind {kind!r}{_suggest(k, tuple(params))}; "
                             f"its arguments: {', '.join(params)}")
        if isinstance(v, (str, bytes)) or not _numbers_only(v):
            raise ValueError(f"[reference] {k} must be a number or a list of numbers, got {_describe(v)}")
    for k, p in params.items():
        if k in ref:
            out[k] = np.asarray(ref[k], dtype=float).tolist()
        elif p.default is inspect.Parameter.empty:
            raise ValueError(f"[reference] kind {kind!r} needs {k}")
        else:
            out[k] = np.asarray(p.default, dtype=float).tolist()
    return out


def _disturbance_maker(kind: str):
    from . import _signals as R

    return {"step": R.step, "steps": R.steps, "square_wave": R.square_wave, "sine": R.sine,
            "random": R.random_disturbance}[kind]


# The arguments of each disturbance kind that scale with ``disturbance_scale``.
_SCALED = {"step": ("level", "initial"), "steps": ("values",), "square_wave": ("amplitude", "offset"),
           "sine": ("amplitude", "offset"), "random": ("std", "offset")}


def resolved_disturbance(dist: Mapping[str, Any]) -> dict[str, Any]:
    """The disturbance with every argument, defaults filled in (JSON types); see
    :func:`resolved_reference`. A random disturbance's seed is not an argument: it is
    derived per row from the sweep's seed."""
    if not isinstance(dist, Mapping):
        raise ValueError(f"[disturbance] must be a table with a kind, got {_describe(dist)}")
    kind = dist.get("kind")
    if kind not in DISTURBANCE_KINDS:
        raise ValueError(f"[disturbance] kind must be one of {DISTURBANCE_KINDS}, got {_describe(kind)}")
    params = {k: p for k, p in inspect.signature(_disturbance_maker(kind)).parameters.items()
              if k not in ("dtype", "seed")}
    out: dict[str, Any] = {"kind": kind}
    for k, v in dist.items():
        if k == "kind":
            continue
        if k not in params:
            raise ValueError(f"[disturbance] unknown key {k!r} for kind {kind!r}{_suggest(k, tuple(params))}; "
                             f"its arguments: {', '.join(params)}")
        if k == "n_components":
            if not (_is_int(v) and v >= 1):
                raise ValueError(f"[disturbance] n_components must be an integer >= 1, got {_describe(v)}")
        elif isinstance(v, (str, bytes)) or not _numbers_only(v):
            raise ValueError(f"[disturbance] {k} must be a number or a list of numbers, got {_describe(v)}")
    for k, p in params.items():
        if k in dist:
            out[k] = int(dist[k]) if k == "n_components" else np.asarray(dist[k], dtype=float).tolist()
        elif p.default is inspect.Parameter.empty:
            raise ValueError(f"[disturbance] kind {kind!r} needs {k}")
        else:
            out[k] = p.default if k == "n_components" else np.asarray(p.default, dtype=float).tolist()
    return out


def row_seeds(spec: Sweep, stream: str, point: np.ndarray, draw: np.ndarray) -> np.ndarray:
    """uint32 seeds of the rows at grid ``point`` and ``draw``: one per (point, draw), the
    same for every controller, derived from the sweep's seed and the stream's name."""
    base = int(_stream(spec.seed, stream).integers(2**32))
    index = np.asarray(point, np.int64) * spec.n_draws + np.asarray(draw, np.int64)
    return ((base + index) % 2**32).astype(np.uint32)


def make_disturbance(spec: Sweep, point: np.ndarray, draw: np.ndarray, scale: Any = None, dtype: Any = None):
    """The disturbance signal of rows (``point``, ``draw``), batched over them when it
    varies per row (random seeds, ``disturbance_scale``), or None without one."""
    if spec.disturbance is None:
        return None
    if dtype is np.float64:
        with _host64():
            return make_disturbance(spec, point, draw, scale, dtype="float64")
    resolved = resolved_disturbance(spec.disturbance)
    kind = resolved.pop("kind")
    if scale is not None:
        scale = np.asarray(scale, dtype=float)
        for k in _SCALED[kind]:
            v = np.asarray(resolved[k], dtype=float)
            resolved[k] = v * (scale[:, None] if v.ndim else scale)
    if kind == "random":
        resolved["seed"] = row_seeds(spec, "disturbance", point, draw)
    try:
        return _disturbance_maker(kind)(**resolved, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise ValueError(f"[disturbance] kind {kind!r}: {err}") from None


def sensor_active(spec: Sweep) -> bool:
    """Whether the sweep measures through a ``jaxsim.Sensor`` (a sensor field given or swept)."""
    swept = {f for d in spec.dimensions for f in _expand(_fields_tuple(d.fields))}
    return bool(spec.sensor) or any(f in swept for f in SCENARIO_FIELDS[1:])


def make_reference(ref: Mapping[str, Any], dtype: Any = None):
    """The jaxsim reference object for a ``{"kind": ..., **arguments}`` mapping.

    With ``dtype=numpy.float64`` the object is built in exact float64 for host-side use
    (segment times), whether or not ``jax_enable_x64`` is on.
    """
    if dtype is np.float64:
        with _host64():
            return make_reference(ref, dtype="float64")
    args = {k: v for k, v in dict(ref).items() if k != "kind"}
    try:
        return _reference_maker(ref["kind"])(**args, dtype=dtype)
    except TypeError as err:
        raise ValueError(f"[reference] kind {ref['kind']!r}: {err}") from None


@functools.lru_cache(maxsize=None)
def source_digests() -> tuple[tuple[str, str], ...]:
    """(file name, SHA-256 in 12 hex digits) of each of the package's own source files.

    Part of a sweep's fingerprint: an editable install keeps its version number while its
    code changes, so a resume after an edit of the model is refused, naming the files that
    changed. Read once per process (the code a process runs is the code it imported).
    """
    root = os.path.dirname(os.path.abspath(__file__))
    out = []
    for name in sorted(os.listdir(root)):
        if name.endswith(".py"):
            with open(os.path.join(root, name), "rb") as fh:
                out.append((name, hashlib.sha256(fh.read()).hexdigest()[:12]))
    return tuple(out)


def fingerprint_inputs(spec: Sweep, trajectories_every: int | None = None) -> dict[str, Any]:
    """Everything that fixes a sweep's stored numbers, flat and labelled.

    A sweep directory stores this and resumes only under equal inputs, so one result
    never mixes two models: the definition (name, controllers, n, seed, dimensions), the
    resolved base point (every ``Params`` field and gain, preset plus overrides: a changed
    preset counts), the resolved reference, the simulation options and dtype,
    ``trajectories_every`` (the stored arrays' shapes), the jaxsim and JAX versions and
    a digest of each of jaxsim's source files (:func:`source_digests`). The labels read
    as the changes are reported (``base m``, ``package version``, ``source _plant.py``).

    Returns:
        dict label -> JSON value, in a stable order.
    """
    import jax

    import jaxsim

    validate(spec)
    out: dict[str, Any] = {"format": FORMAT, "package version": str(jaxsim.__version__),
                           "jax version": str(jax.__version__), "name": spec.name,
                           "controllers": list(spec.controllers), "n": spec.n, "seed": int(spec.seed)}
    for i, d in enumerate(spec.to_dict()["dimensions"]):
        out[f"dimension {i}"] = d
    out.update((f"base {k}", _json_float(v)) for k, v in base_values(spec).items())
    out.update((f"reference {k}", v) for k, v in resolved_reference(spec.reference).items())
    if spec.disturbance is not None:
        out.update((f"disturbance {k}", v) for k, v in resolved_disturbance(spec.disturbance).items())
    out["sensor"] = sensor_active(spec)
    for k in ("t_final", "dt", "method", "contact_law", "controller_period", "divergence_threshold",
              "metrics_every", "settling_threshold", "anti_windup"):
        v = getattr(spec, k)
        out[f"simulation {k}"] = _json_float(v) if _is_number(v) and not _is_int(v) else v
    out["dtype"] = spec.dtype
    out["trajectories_every"] = None if trajectories_every is None else int(trajectories_every)
    out.update((f"source {name}", digest) for name, digest in source_digests())
    return json.loads(json.dumps(out))  # the stored form (lists, not tuples), so equal means equal


def _stream(seed: int, field: str) -> np.random.Generator:
    """The random stream of one field: keyed by the seed and the field's name."""
    key = int.from_bytes(hashlib.sha256(field.encode()).digest()[:8], "little")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), key])))


def sample_table(spec: Sweep, _labels: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """All sample rows of a sweep, in run order (the definition and every row validated).

    Returns:
        dict of (n_samples,) columns: ``sample`` (int64 row index), ``controller`` (str),
        ``point`` (grid point, int64), ``draw`` (draw index, int64), and one float64
        column per swept atomic field, with absolute values [SI].

    Raises:
        ValueError: an invalid definition, or a row whose value breaks its field's rule
            (named by sample, controller, grid point and draw, and the dimension that
            set it).
    """
    validate(spec, _labels)
    labels = _dimension_labels(spec, _labels)
    base = base_values(spec)
    n_c, n_g, n_d = len(spec.controllers), spec.n_points, spec.n_draws
    total = n_c * n_g * n_d
    cols: dict[str, np.ndarray] = {}
    source: dict[str, str] = {}  # field -> the dimension that sets it (for row errors)
    # Grid axes: Cartesian product, first axis outermost.
    grids = [d for d in spec.dimensions if isinstance(d, Grid)]
    if grids:
        idx = np.array(list(itertools.product(*(range(len(d.values)) for d in grids))), dtype=np.int64)
    else:
        idx = np.zeros((1, 0), dtype=np.int64)
    point_cols: dict[str, np.ndarray] = {}
    for j, d in enumerate(grids):
        v = np.asarray(d.values, dtype=float)[idx[:, j]]
        for f in _expand(d.fields):
            point_cols[f] = v * base[f] if d.relative else v.copy()
    draw_cols: dict[str, np.ndarray] = {}
    for i, d in enumerate(spec.dimensions):
        source.update((f, labels[i]) for f in _expand(d.fields))
        if isinstance(d, Values):
            v = np.asarray(d.values, dtype=float)
            for f in _expand(d.fields):
                draw_cols[f] = v * base[f] if d.relative else v.copy()
        elif isinstance(d, Random):
            atoms = _expand(d.fields)
            if d.shared:
                v = d.dist.sample(_stream(spec.seed, "+".join(atoms)), n_d)
                for f in atoms:
                    draw_cols[f] = v * base[f] if d.relative else v.copy()
            else:
                for f in atoms:
                    v = d.dist.sample(_stream(spec.seed, f), n_d)
                    draw_cols[f] = v * base[f] if d.relative else v
    i = np.arange(total, dtype=np.int64)
    c, rest = np.divmod(i, n_g * n_d)
    point, draw = np.divmod(rest, n_d)
    cols["sample"] = i
    cols["controller"] = np.asarray(spec.controllers)[c]
    cols["point"] = point
    cols["draw"] = draw
    for f in FIELDS:  # canonical column order
        if f in point_cols:
            cols[f] = point_cols[f][point]
        elif f in draw_cols:
            cols[f] = draw_cols[f][draw]
    # Every row is a full run: the base (checked in validate) with the swept values in
    # place, so checking each swept column checks every row's Params and Gains. It
    # catches what the range checks let through (an underflow to 0, a NaN).
    for f in FIELDS:
        if f in cols:
            bad = np.flatnonzero(_bad_values(f, cols[f]))
            if bad.size:
                k = int(bad[0])
                raise ValueError(f"sample {k} ({cols['controller'][k]}, grid point {point[k]}, draw {draw[k]}; "
                                 f"{bad.size} bad row(s) in all): {f} {_value_problem(f, float(cols[f][k]))} "
                                 f"(set by {source[f]})")
    return cols


def swept_fields(spec: Sweep) -> tuple[str, ...]:
    """The atomic fields a sweep varies, in canonical order."""
    atoms = {f for d in spec.dimensions for f in _expand(d.fields)}
    return tuple(f for f in FIELDS if f in atoms)


# --------------------------------------------------------------------------------------
# TOML
# --------------------------------------------------------------------------------------

_TOP_KEYS = ("name", "controllers", "n", "seed", "dtype", "simulation", "reference", "disturbance", "sensor",
             "base", "gains", "grid", "random", "values")
_SIM_KEYS = ("t_final", "dt", "method", "contact_law", "controller_period", "divergence_threshold",
             "metrics_every", "settling_threshold", "anti_windup")
_MISSING = object()


class _Table:
    """One TOML table being read: typed getters whose errors name the key and the table.

    TOML has types, so they are kept: a flag must be a boolean (``"false"`` is a string,
    and Python's ``bool("false")`` is True), a number an integer or float (not a string,
    not a boolean), a count an integer (``16.0`` is refused), a list a list.
    """

    def __init__(self, value: Any, where: str):
        if not isinstance(value, Mapping):
            raise ValueError(f"{where} must be a table, got {_describe(value)}")
        self.data = dict(value)
        self.where = where

    def _key(self, key: str) -> str:
        return f"{self.where} {key}"

    def unknown(self, allowed: Sequence[str], note: str = "") -> None:
        extra = [k for k in self.data if k not in allowed]
        if extra:
            raise ValueError(f"{self.where}: unknown key(s) {extra}{_suggest(extra[0], tuple(allowed))}{note}; "
                             f"allowed: {', '.join(allowed)}")

    def get(self, key: str, default: Any = _MISSING) -> Any:
        if key not in self.data:
            if default is _MISSING:
                raise ValueError(f"{self._key(key)} is missing")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = _MISSING) -> Any:
        v = self.get(key, default)
        if key in self.data and not _is_number(v):
            raise ValueError(f"{self._key(key)} must be a number, got {_describe(v)}")
        return float(v) if key in self.data else v

    def integer(self, key: str, default: Any = _MISSING) -> Any:
        v = self.get(key, default)
        if key in self.data and not _is_int(v):
            raise ValueError(f"{self._key(key)} must be an integer, got {_describe(v)}")
        return v

    def flag(self, key: str, default: bool = False) -> bool:
        v = self.get(key, default)
        if not isinstance(v, bool):
            raise ValueError(f"{self._key(key)} must be true or false, got {_describe(v)}")
        return v

    def string(self, key: str, default: Any = _MISSING) -> Any:
        v = self.get(key, default)
        if key in self.data and not isinstance(v, str):
            raise ValueError(f"{self._key(key)} must be a string, got {_describe(v)}")
        return v

    def strings(self, key: str, default: Any = _MISSING) -> Any:
        v = self.get(key, default)
        if key in self.data and not (isinstance(v, list) and v and all(isinstance(x, str) for x in v)):
            raise ValueError(f"{self._key(key)} must be a non-empty list of strings, got {_describe(v)}")
        return v

    def numbers(self, key: str, default: Any = _MISSING) -> Any:
        v = self.get(key, default)
        if key not in self.data:
            return v
        if not isinstance(v, list):
            raise ValueError(f"{self._key(key)} must be a list of numbers, got {_describe(v)}")
        for k, x in enumerate(v):
            if not _is_number(x):
                raise ValueError(f"{self._key(key)}[{k}] must be a number, got {_describe(x)}")
        return [float(x) for x in v]

    def tables(self, key: str) -> list["_Table"]:
        """An array of tables (``[[grid]]``), each named ``[[grid]] #1``, ``#2``, ..."""
        v = self.get(key, [])
        if not (isinstance(v, list) and all(isinstance(e, Mapping) for e in v)):
            raise ValueError(f"{key} must be an array of tables ([[{key}]] entries), got {_describe(v)}")
        return [_Table(e, f"[[{key}]] #{i + 1}") for i, e in enumerate(v)]

    def fields(self) -> tuple[str, ...]:
        if ("field" in self.data) == ("fields" in self.data):
            raise ValueError(f"{self.where}: give field = \"NAME\" or fields = [\"NAME\", ...]")
        if "field" in self.data:
            return (self.string("field"),)
        return tuple(self.strings("fields"))


def _from_toml(doc: Mapping[str, Any]) -> tuple[Sweep, list[str]]:
    """The :class:`Sweep` of a parsed TOML document and the TOML name of each dimension."""
    top = _Table(doc, "top-level")
    top.unknown(_TOP_KEYS)
    sim = _Table(top.get("simulation", {}), "[simulation]")
    sim.unknown(_SIM_KEYS)
    options: dict[str, Any] = {}
    for k in ("t_final", "dt", "controller_period", "divergence_threshold", "settling_threshold"):
        if k in sim.data:
            options[k] = sim.number(k)
    for k in ("method", "contact_law", "anti_windup"):
        if k in sim.data:
            options[k] = sim.string(k)
    if "metrics_every" in sim.data:
        options["metrics_every"] = sim.integer("metrics_every")
    dims: list[Dimension] = []
    labels: list[str] = []
    for e in top.tables("grid"):
        fields = e.fields()
        given = [k for k in ("values", "linspace", "geomspace") if k in e.data]
        if len(given) != 1:
            raise ValueError(f"{e.where}: give exactly one of values, linspace = [a, b, k], geomspace = [a, b, k]")
        if given[0] == "values":
            vals = e.numbers("values")
        else:
            spec3 = e.get(given[0])
            if not (isinstance(spec3, list) and len(spec3) == 3 and _is_number(spec3[0]) and _is_number(spec3[1])
                    and _is_int(spec3[2]) and spec3[2] >= 1):
                raise ValueError(f"{e.where} {given[0]} must be [start, stop, count] (two numbers and an "
                                 f"integer count >= 1), got {_describe(spec3)}")
            if given[0] == "geomspace" and not (spec3[0] > 0 and spec3[1] > 0):
                raise ValueError(f"{e.where} geomspace needs start, stop > 0, got {spec3}")
            fn = np.linspace if given[0] == "linspace" else np.geomspace
            vals = fn(float(spec3[0]), float(spec3[1]), int(spec3[2]))
        e.unknown(("field", "fields", given[0], "relative"))
        dims.append(grid(fields, vals, relative=e.flag("relative")))
        labels.append(e.where)
    for e in top.tables("random"):
        fields = e.fields()
        name = e.string("dist", None)
        if name not in _DISTRIBUTIONS:
            raise ValueError(f"{e.where}: dist must be one of {sorted(_DISTRIBUTIONS)}, got {_describe(name)}")
        cls = _DISTRIBUTIONS[name]
        names = [f.name for f in dataclasses.fields(cls)]
        e.unknown(("field", "fields", "dist", *names, "relative", "shared"), f" ({name}: parameters {names})")
        args = {k: e.number(k) for k in names if k in e.data}
        try:
            dist = cls(**args)
        except TypeError:
            need = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
            raise ValueError(f"{e.where}: {name} needs {need}, got {sorted(args)}") from None
        dims.append(random(fields, dist, relative=e.flag("relative"), shared=e.flag("shared")))
        labels.append(e.where)
    for e in top.tables("values"):
        fields = e.fields()
        vals = e.numbers("values", None)
        if vals is None:
            raise ValueError(f"{e.where}: needs values = [...]")
        e.unknown(("field", "fields", "values", "relative"))
        dims.append(values(fields, vals, relative=e.flag("relative")))
        labels.append(e.where)
    ref = _Table(top.get("reference", {"kind": "paper"}), "[reference]")
    reference = {"kind": ref.string("kind", "paper")}
    for k, v in ref.data.items():
        if k == "kind":
            continue
        if isinstance(v, list):
            reference[k] = ref.numbers(k)
        elif _is_number(v):
            reference[k] = float(v)
        else:
            raise ValueError(f"[reference] {k} must be a number or a list of numbers, got {_describe(v)}")
    disturbance = None
    if "disturbance" in top.data:
        dist = _Table(top.get("disturbance"), "[disturbance]")
        disturbance = {"kind": dist.string("kind")}
        for k, v in dist.data.items():
            if k == "kind":
                continue
            if k == "n_components":
                disturbance[k] = dist.integer(k)
            elif isinstance(v, list):
                disturbance[k] = dist.numbers(k)
            else:
                disturbance[k] = dist.number(k)
    sensor = _Table(top.get("sensor", {}), "[sensor]").data
    # base_values checks these tables' names and types (with units), for TOML and Python alike.
    base_params = _Table(top.get("base", {}), "[base]").data
    base_gains = _Table(top.get("gains", {}), "[gains]").data
    spec = Sweep(
        dimensions=tuple(dims),
        n=top.integer("n", None),
        seed=top.integer("seed", 0),
        base=base_params,
        base_gains=base_gains,
        controllers=tuple(top.strings("controllers", ["switched"])),
        reference=reference,
        disturbance=disturbance,
        sensor=sensor,
        dtype=top.string("dtype", "float64"),
        name=top.string("name", "sweep"),
        **options,
    )
    return spec, labels


def from_toml_dict(doc: Mapping[str, Any], source: str | None = None) -> Sweep:
    """Build a :class:`Sweep` from a parsed TOML document (see ``studies/configs``).

    Layout::

        name = "backlash"; controllers = ["switched", "drive_only"]; n = 4096; seed = 0
        [simulation]  t_final, dt, method, contact_law, controller_period, metrics_every, ...
        [reference]   kind = "paper" (or step, steps, square_wave, sine) + its arguments
        [base]        Params overrides;   [gains]  kp / ki / kd = [3 values], N
        [[grid]]      fields (or field), values | linspace = [a, b, k] | geomspace = [a, b, k], relative
        [[random]]    fields, dist = uniform | normal | lognormal, its parameters, relative, shared
        [[values]]    fields, values, relative

    The definition, the resolved base point and every sample row are checked here, so a
    loaded sweep is one that runs.

    Args:
        doc: the parsed document.
        source: the file it came from; every error message then starts with it.

    Raises:
        ValueError: naming the table (``[simulation]``, ``[[random]] #2``, ...), the key
            and, with ``source``, the file.
    """
    try:
        spec, labels = _from_toml(doc)
        sample_table(spec, labels)
    except ValueError as err:
        if source is None:
            raise
        raise ValueError(f"{source}: {err}") from None
    return spec


def load_toml(path: str) -> Sweep:
    """Read and validate a sweep definition from a TOML file.

    Raises:
        OSError: the file cannot be read (missing, a folder, no permission).
        ValueError: invalid TOML or an invalid definition; the message starts with ``path``.
    """
    import tomllib

    with open(path, "rb") as fh:
        try:
            doc = tomllib.load(fh)
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: invalid TOML: {err}") from None
    return from_toml_dict(doc, source=path)


# --------------------------------------------------------------------------------------
# Segments and chunk plan
# --------------------------------------------------------------------------------------


def segment_starts(spec: Sweep) -> tuple[float, ...]:
    """Start times [s] of the constant pieces of the sweep's reference (() if not a staircase)."""
    from ._summary import reference_segments

    return reference_segments(make_reference(spec.reference, dtype=np.float64), spec.t_final)



def check_run_options(spec: Sweep, *, chunk_size: Any = None, trajectories_every: Any = None,
                      max_chunks: Any = None, memory_budget: Any = 1, lanes: int = 16) -> None:
    """Check a run's options against its sweep, before any compute; ``ValueError`` if invalid.

    Args:
        spec: the (valid) sweep.
        chunk_size: None or a positive multiple of ``lanes`` [samples].
        trajectories_every: None or an int >= 1, a multiple of ``spec.metrics_every``
            dividing the ``spec.n_steps`` steps [steps].
        max_chunks: None or an int >= 1.
        memory_budget: a finite number > 0 [bytes].
        lanes: the per-device batch multiple (``jaxsim.sweep.LANES``).
    """
    if trajectories_every is not None and not (
            _is_int(trajectories_every) and trajectories_every >= 1 and trajectories_every % spec.metrics_every == 0
            and spec.n_steps % trajectories_every == 0):
        raise ValueError(f"trajectories_every must be a multiple of metrics_every ({spec.metrics_every}) "
                         f"dividing the {spec.n_steps} steps, got {_describe(trajectories_every)}")
    if chunk_size is not None and not (_is_int(chunk_size) and chunk_size >= lanes and chunk_size % lanes == 0):
        raise ValueError(f"chunk_size must be a positive multiple of {lanes}, got {_describe(chunk_size)}")
    if max_chunks is not None and not (_is_int(max_chunks) and max_chunks >= 1):
        raise ValueError(f"max_chunks must be an integer >= 1 (None: every chunk), got {_describe(max_chunks)}")
    if not (_is_number(memory_budget) and math.isfinite(memory_budget) and memory_budget > 0):
        raise ValueError(f"memory_budget must be a finite number > 0 [bytes], got {_describe(memory_budget)}")


def chunk_plan(spec: Sweep, chunk_size: int) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` sample ranges; no chunk straddles two controllers."""
    per_c = spec.n_points * spec.n_draws
    plan = []
    for c in range(len(spec.controllers)):
        lo, hi = c * per_c, (c + 1) * per_c
        plan.extend((s, min(s + chunk_size, hi)) for s in range(lo, hi, chunk_size))
    return plan


