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
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from statistics import NormalDist
from typing import Any, Mapping, Sequence, Union

import numpy as np

from ._params import _NONNEGATIVE, _POSITIVE, GAIN_FIELDS, PARAM_FIELDS, Gains, Params


FIELDS: tuple[str, ...] = PARAM_FIELDS + GAIN_FIELDS
"""Every field a sweep may vary."""

# Aliases that expand to several atomic fields set from one value.
_ALIASES = {g: tuple(f"{g}{k}" for k in range(3)) for g in ("kp", "ki", "kd")}

PHYSICAL_FIELDS: tuple[str, ...] = (
    "m", "l", "J_s", "J_p", "r1", "r2", "K", "C", "B", "R_d", "L_d", "K1d", "K2d", "R_a", "L_a", "K1a", "K2a",
)
"""The uncertain physical parameters of the Monte Carlo study: every ``Params`` field but
g (a constant), J_B (0 in the preset, so a relative spread leaves it 0) and the voltage
limits (a design choice, not a physical uncertainty)."""

CONTROLLERS = ("switched", "drive_only")
REFERENCE_KINDS = ("paper", "step", "steps", "square_wave", "sine")
_METHODS = ("rk4", "heun", "euler")
_CONTACT_LAWS = ("linear", "no_pull")
_DTYPES = ("float64", "float32")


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
    """A grid axis over ``values`` for ``fields`` (set together)."""
    return Grid(_fields_tuple(fields), tuple(float(v) for v in np.ravel(np.asarray(values, dtype=float))), bool(relative))


def random(fields: Union[str, Sequence[str]], dist: Distribution, *, relative: bool = False,
           shared: bool = False) -> Random:
    """A random dimension: ``fields`` drawn from ``dist`` (independently unless ``shared``)."""
    return Random(_fields_tuple(fields), dist, bool(relative), bool(shared))


def values(fields: Union[str, Sequence[str]], vals: Any, *, relative: bool = False) -> Values:
    """Explicit values for ``fields`` (one per draw)."""
    return Values(_fields_tuple(fields), tuple(float(v) for v in np.ravel(np.asarray(vals, dtype=float))), bool(relative))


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
        controllers: schemes to run every sample under (outermost axis).
        reference: ``{"kind": one of REFERENCE_KINDS, **arguments}`` (default the paper's).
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

    def fingerprint(self) -> str:
        """SHA-256 of the canonical JSON of the definition (what resume checks)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()


def _json_float(v: Any) -> Any:
    v = float(v)
    return v if math.isfinite(v) else ("inf" if v > 0 else ("-inf" if v < 0 else "nan"))


# --------------------------------------------------------------------------------------
# Validation and sampling
# --------------------------------------------------------------------------------------


def _expand(fields: tuple[str, ...]) -> tuple[str, ...]:
    out = []
    for f in fields:
        if f in _ALIASES:
            out.extend(_ALIASES[f])
        elif f in FIELDS:
            out.append(f)
        else:
            hint = [g for g in FIELDS + tuple(_ALIASES) if g.lower() == f.lower()]
            raise ValueError(
                f"unknown sweep field {f!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; Params fields: {', '.join(PARAM_FIELDS)}; gain fields: {', '.join(GAIN_FIELDS)} "
                "or kp/ki/kd for all three modes"
            )
    return tuple(out)


def base_values(spec: Sweep) -> dict[str, float]:
    """Base value of every atomic field (Params preset + overrides, Gains default + overrides)."""
    unknown = set(spec.base) - set(PARAM_FIELDS)
    if unknown:
        raise ValueError(f"[base]: unknown Params field(s) {sorted(unknown)}; fields: {', '.join(PARAM_FIELDS)}")
    unknown = set(spec.base_gains) - {"kp", "ki", "kd", "N"}
    if unknown:
        raise ValueError(f"[gains]: unknown gain field(s) {sorted(unknown)}; use kp, ki, kd (3 values each) and N")
    with _host64():
        p = Params.default(dtype=np.float64).to_dict()
        g = Gains.default(dtype=np.float64)
    p.update({k: float(v) for k, v in spec.base.items()})
    out = {k: float(v) for k, v in p.items()}
    for name in ("kp", "ki", "kd"):
        arr = np.asarray(spec.base_gains.get(name, np.asarray(getattr(g, name))), dtype=float)
        if arr.shape != (3,):
            raise ValueError(f"[gains]: {name} needs 3 values (modes 0, 1, 2), got shape {arr.shape}")
        for k in range(3):
            out[f"{name}{k}"] = float(arr[k])
    out["N"] = float(spec.base_gains.get("N", np.asarray(g.N)))
    return out


def _field_rule(field: str) -> str | None:
    if field in _POSITIVE or field == "N":
        return "> 0"
    if field in _NONNEGATIVE:
        return ">= 0"
    return None


def _check_support(field: str, lo: float, hi: float, what: str, lo_open: bool = False) -> None:
    """Check that every value in [lo, hi] (or (lo, hi] with ``lo_open``) is allowed for ``field``."""
    rule = _field_rule(field)
    ok = {"> 0": lo > 0 or (lo_open and lo >= 0), ">= 0": lo >= 0, None: True}[rule]
    if not ok:
        hint = " (truncate the distribution with low, or use lognormal)" if not math.isfinite(lo) else ""
        raise ValueError(f"{what}: {field} must be {rule}, but the values range over [{lo:g}, {hi:g}]{hint}")


def validate(spec: Sweep) -> None:
    """Check a definition completely, without any compute; raise ``ValueError`` if invalid.

    Checks: known fields, each field in one dimension only, non-empty grids, finite values,
    distribution parameters, that every value a dimension can produce respects the
    field's sign rule (masses, lengths, radii, inductances, voltage limits and N > 0;
    stiffness, damping, backlash, resistances, motor constants >= 0), ``n`` consistent
    with the random / explicit dimensions, and the scenario options.
    """
    if not isinstance(spec, Sweep):
        raise ValueError(f"expected a jaxsim.sweep.Sweep, got {type(spec).__name__}")
    base = base_values(spec)
    seen: dict[str, int] = {}
    has_draws = False
    for i, d in enumerate(spec.dimensions):
        what = f"dimension {i} ({type(d).__name__.lower()} over {', '.join(d.fields)})"
        if not isinstance(d, (Grid, Random, Values)):
            raise ValueError(f"dimension {i}: expected grid, random or values, got {type(d).__name__}")
        atoms = _expand(d.fields)
        for f in atoms:
            if f in seen:
                raise ValueError(f"{what}: field {f} is already swept by dimension {seen[f]}")
            seen[f] = i
            if d.relative and base[f] == 0:
                raise ValueError(f"{what}: relative values of {f} multiply its base value 0, so they are all 0; "
                                 "give absolute values")
        if isinstance(d, (Grid, Values)):
            vals = np.asarray(d.values, dtype=float)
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
    if has_draws and spec.n is None:
        n_vals = {len(d.values) for d in spec.dimensions if isinstance(d, Values)}
        raise ValueError("random / explicit dimensions need the number of draws n"
                         + (f" (the explicit values have {sorted(n_vals)})" if n_vals else ""))
    if spec.n is not None:
        if not (isinstance(spec.n, (int, np.integer)) and not isinstance(spec.n, bool) and spec.n >= 1):
            raise ValueError(f"n must be an integer >= 1, got {spec.n!r}")
        if not has_draws:
            raise ValueError(f"n = {spec.n} given, but no random or explicit (values) dimension uses it")
    if not spec.controllers or any(c not in CONTROLLERS for c in spec.controllers):
        raise ValueError(f"controllers must be a non-empty list of {CONTROLLERS}, got {list(spec.controllers)}")
    if len(set(spec.controllers)) != len(spec.controllers):
        raise ValueError(f"controllers listed twice: {list(spec.controllers)}")
    if spec.method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {spec.method!r}")
    if spec.contact_law not in _CONTACT_LAWS:
        raise ValueError(f"contact_law must be one of {_CONTACT_LAWS}, got {spec.contact_law!r}")
    if spec.dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {_DTYPES}, got {spec.dtype!r}")
    if not (math.isfinite(spec.dt) and spec.dt > 0 and math.isfinite(spec.t_final) and spec.t_final > 0):
        raise ValueError(f"dt and t_final must be finite and > 0, got dt={spec.dt}, t_final={spec.t_final}")
    n_steps = round(spec.t_final / spec.dt)
    if n_steps < 1 or abs(n_steps * spec.dt - spec.t_final) > 1e-9 * max(1.0, spec.t_final):
        raise ValueError(f"t_final = {spec.t_final} s is not a whole number of steps dt = {spec.dt} s")
    if not (isinstance(spec.metrics_every, (int, np.integer)) and spec.metrics_every >= 1
            and n_steps % spec.metrics_every == 0):
        raise ValueError(f"metrics_every must be an int >= 1 dividing the {n_steps} steps, got {spec.metrics_every!r}")
    if not 0 < spec.settling_threshold < 1:
        raise ValueError(f"settling_threshold must be in (0, 1), got {spec.settling_threshold}")
    if not float(spec.divergence_threshold) > 0:
        raise ValueError(f"divergence_threshold must be > 0, got {spec.divergence_threshold}")
    kind = dict(spec.reference).get("kind")
    if kind not in REFERENCE_KINDS:
        raise ValueError(f"reference kind must be one of {REFERENCE_KINDS}, got {kind!r}")
    make_reference(spec.reference, dtype=np.float64)  # argument errors surface here


def _host64():
    """Host-side values (presets, references) in exact float64, whatever ``jax_enable_x64`` says.

    A definition must sample the same numbers whether or not 64-bit JAX is on when it is
    read (the CLI reads the TOML before it configures JAX).
    """
    import jax

    return jax.enable_x64(True)


def make_reference(ref: Mapping[str, Any], dtype: Any = None):
    """The jaxsim reference object for a ``{"kind": ..., **arguments}`` mapping.

    With ``dtype=numpy.float64`` the object is built in exact float64 for host-side use
    (segment times), whether or not ``jax_enable_x64`` is on.
    """
    if dtype is np.float64:
        with _host64():
            return make_reference(ref, dtype="float64")
    from . import _signals as R

    args = {k: v for k, v in dict(ref).items() if k != "kind"}
    make = {"paper": R.paper_reference, "step": R.step, "steps": R.steps, "square_wave": R.square_wave,
            "sine": R.sine}[ref["kind"]]
    try:
        return make(**args, dtype=dtype)
    except TypeError as err:
        raise ValueError(f"reference {ref['kind']!r}: {err}") from None


def _stream(seed: int, field: str) -> np.random.Generator:
    """The random stream of one field: keyed by the seed and the field's name."""
    key = int.from_bytes(hashlib.sha256(field.encode()).digest()[:8], "little")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), key])))


def sample_table(spec: Sweep) -> dict[str, np.ndarray]:
    """All sample rows of a sweep, in run order (validated first).

    Returns:
        dict of (n_samples,) columns: ``sample`` (int64 row index), ``controller`` (str),
        ``point`` (grid point, int64), ``draw`` (draw index, int64), and one float64
        column per swept atomic field, with absolute values [SI].
    """
    validate(spec)
    base = base_values(spec)
    n_c, n_g, n_d = len(spec.controllers), spec.n_points, spec.n_draws
    total = n_c * n_g * n_d
    cols: dict[str, np.ndarray] = {}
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
    for d in spec.dimensions:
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
    # The concrete values must form valid parameters (catches anything the range checks
    # above let through, e.g. a NaN); Params.validate names the field.
    p_over = {k: v for k, v in cols.items() if k in PARAM_FIELDS}
    if p_over:
        full = dict(base)
        full.update(p_over)
        try:
            with _host64():
                Params.from_dict({k: full[k] for k in PARAM_FIELDS}, dtype=np.float64).validate()
        except ValueError as err:
            raise ValueError(f"sampled parameters are invalid: {err}") from None
    if "N" in cols and not (cols["N"] > 0).all():
        raise ValueError("sampled derivative-filter coefficients N must be > 0")
    return cols


def swept_fields(spec: Sweep) -> tuple[str, ...]:
    """The atomic fields a sweep varies, in canonical order."""
    atoms = {f for d in spec.dimensions for f in _expand(d.fields)}
    return tuple(f for f in FIELDS if f in atoms)


# --------------------------------------------------------------------------------------
# TOML
# --------------------------------------------------------------------------------------

_TOP_KEYS = {"name", "controllers", "n", "seed", "dtype", "simulation", "reference", "base", "gains", "grid",
             "random", "values"}
_SIM_KEYS = {"t_final", "dt", "method", "contact_law", "controller_period", "divergence_threshold",
             "metrics_every", "settling_threshold"}


def from_toml_dict(doc: Mapping[str, Any]) -> Sweep:
    """Build a :class:`Sweep` from a parsed TOML document (see ``studies/configs``).

    Layout::

        name = "backlash"; controllers = ["switched", "drive_only"]; n = 4096; seed = 0
        [simulation]  t_final, dt, method, contact_law, controller_period, metrics_every, ...
        [reference]   kind = "paper" (or step, steps, square_wave, sine) + its arguments
        [base]        Params overrides;   [gains]  kp / ki / kd = [3 values], N
        [[grid]]      fields (or field), values | linspace = [a, b, k] | geomspace = [a, b, k], relative
        [[random]]    fields, dist = uniform | normal | lognormal, its parameters, relative, shared
        [[values]]    fields, values, relative
    """
    unknown = set(doc) - _TOP_KEYS
    if unknown:
        raise ValueError(f"sweep TOML: unknown key(s) {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}")
    sim = dict(doc.get("simulation", {}))
    bad = set(sim) - _SIM_KEYS
    if bad:
        raise ValueError(f"sweep TOML [simulation]: unknown key(s) {sorted(bad)}; allowed: {sorted(_SIM_KEYS)}")
    dims: list[Dimension] = []
    for i, e in enumerate(doc.get("grid", [])):
        e = dict(e)
        fields = _toml_fields(e, f"[[grid]] {i}")
        given = [k for k in ("values", "linspace", "geomspace") if k in e]
        if len(given) != 1:
            raise ValueError(f"[[grid]] {i}: give exactly one of values, linspace = [a, b, k], geomspace = [a, b, k]")
        if given[0] == "values":
            vals = np.asarray(e.pop("values"), dtype=float)
        else:
            spec3 = e.pop(given[0])
            if len(spec3) != 3 or int(spec3[2]) != spec3[2] or spec3[2] < 1:
                raise ValueError(f"[[grid]] {i}: {given[0]} needs [start, stop, count >= 1], got {spec3}")
            if given[0] == "geomspace" and not (spec3[0] > 0 and spec3[1] > 0):
                raise ValueError(f"[[grid]] {i}: geomspace needs start, stop > 0, got {spec3}")
            fn = np.linspace if given[0] == "linspace" else np.geomspace
            vals = fn(float(spec3[0]), float(spec3[1]), int(spec3[2]))
        _no_extra(e, {"relative"}, f"[[grid]] {i}")
        dims.append(grid(fields, vals, relative=e.get("relative", False)))
    for i, e in enumerate(doc.get("random", [])):
        e = dict(e)
        fields = _toml_fields(e, f"[[random]] {i}")
        name = e.pop("dist", None)
        if name not in _DISTRIBUTIONS:
            raise ValueError(f"[[random]] {i}: dist must be one of {sorted(_DISTRIBUTIONS)}, got {name!r}")
        cls = _DISTRIBUTIONS[name]
        names = [f.name for f in dataclasses.fields(cls)]
        args = {k: e.pop(k) for k in list(e) if k in names}
        _no_extra(e, {"relative", "shared"}, f"[[random]] {i} ({name}: parameters {names})")
        try:
            dist = cls(**{k: float(v) for k, v in args.items()})
        except TypeError as err:
            raise ValueError(f"[[random]] {i}: {name} needs {names}: {err}") from None
        dims.append(random(fields, dist, relative=e.get("relative", False), shared=e.get("shared", False)))
    for i, e in enumerate(doc.get("values", [])):
        e = dict(e)
        fields = _toml_fields(e, f"[[values]] {i}")
        if "values" not in e:
            raise ValueError(f"[[values]] {i}: needs values = [...]")
        vals = e.pop("values")
        _no_extra(e, {"relative"}, f"[[values]] {i}")
        dims.append(values(fields, vals, relative=e.get("relative", False)))
    ref = dict(doc.get("reference", {"kind": "paper"}))
    ref.setdefault("kind", "paper")
    spec = Sweep(
        dimensions=tuple(dims),
        n=doc.get("n"),
        seed=int(doc.get("seed", 0)),
        base={k: float(v) for k, v in dict(doc.get("base", {})).items()},
        base_gains=dict(doc.get("gains", {})),
        controllers=tuple(doc.get("controllers", ("switched",))),
        reference=ref,
        dtype=str(doc.get("dtype", "float64")),
        name=str(doc.get("name", "sweep")),
        **{k: (float(v) if k not in ("method", "contact_law", "metrics_every") else v) for k, v in sim.items()},
    )
    validate(spec)
    return spec


def _toml_fields(e: dict, where: str) -> tuple[str, ...]:
    if ("field" in e) == ("fields" in e):
        raise ValueError(f"{where}: give field = \"NAME\" or fields = [\"NAME\", ...]")
    return _fields_tuple(e.pop("field") if "field" in e else e.pop("fields"))


def _no_extra(e: dict, allowed: set, where: str) -> None:
    extra = set(e) - allowed
    if extra:
        raise ValueError(f"{where}: unknown key(s) {sorted(extra)}")


def load_toml(path: str) -> Sweep:
    """Read and validate a sweep definition from a TOML file."""
    import tomllib

    with open(path, "rb") as fh:
        try:
            doc = tomllib.load(fh)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{path}: invalid TOML: {err}") from None
    return from_toml_dict(doc)


# --------------------------------------------------------------------------------------
# Segments and chunk plan
# --------------------------------------------------------------------------------------


def segment_starts(spec: Sweep) -> tuple[float, ...]:
    """Start times [s] of the constant pieces of the sweep's reference (() if not a staircase)."""
    from ._summary import reference_segments

    return reference_segments(make_reference(spec.reference, dtype=np.float64), spec.t_final)



def chunk_plan(spec: Sweep, chunk_size: int) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` sample ranges; no chunk straddles two controllers."""
    per_c = spec.n_points * spec.n_draws
    plan = []
    for c in range(len(spec.controllers)):
        lo, hi = c * per_c, (c + 1) * per_c
        plan.extend((s, min(s + chunk_size, hi)) for s in range(lo, hi, chunk_size))
    return plan


