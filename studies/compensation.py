"""Study: where does each backlash-compensation scheme pay?

Maps of the three compensation schemes of ``jaxsim.CONTROLLERS`` against the drive-only
baseline, every cell a small Monte Carlo on common random numbers:

* ``switched``: the paper's Algorithm 2 (drive in contact, anti-drive in the gap);
* ``preload``: the anti-drive holds a constant bias torque against the drive;
* ``backlash_inverse``: the drive adds k_bi times the estimated distance to the flank.

Maps (x: backlash B = 0 ... 3 mm; y: the condition; panels: one per scheme and block):

1. ``authority``: anti-drive stall torque K2a V_max_a / R_a from the preset's 0.051 N m
   to the drive's 2.4 N m, raised either through the motor constant (K1a = K2a scaled,
   block "K") or through the voltage limit (V_max_a scaled, block "V");
2. ``disturbance``: band-limited random load torque (std up to 0.5 N m, 3 Hz) and a
   +-0.5 N m load step at t = 5 s;
3. ``mismatch``: the controller's backlash estimate B_hat / B = 0.5 ... 2;
4. ``sensor``: Gaussian angle noise (both angles, std up to 1e-2 rad) and 4096-count
   encoders;
5. ``reference``: the paper's step + reversal, a 1 / 0 rad square wave (reversals at 5, 10,
   15 s), a 0.2 Hz sine;
6. ``preload_level`` and ``k_bi``: the two schemes' own parameter, around the rule used.

Maps 2-5 (and 6's preload) are run twice: with the preset anti-drive and with one of the
drive's authority (K route, K1a = K2a = 0.47). Each cell: ``--samples`` (32; 16 in the
sensor map) parameter draws, every perturbed parameter uniform within +-10 % of the cell's
nominal value; the same draws, disturbance seeds and sensor seeds for every scheme, in
every cell and every map (common random numbers). Reported per cell: mean RMSE, mean
settling time after the reversal(s), P(fail) and the energy energy_d + energy_a, each
relative to drive-only on the same samples, and drive-only at B = 0 on the same row and
draws (what the backlash costs drive-only: the most any backlash compensation can win).
Gains: Gains.default() for the drive (modes 0, 2) in every scheme; the gap-mode
(anti-drive) gains of the switched scheme retuned per authority level by the project's
own design rule (pidtune on the gap-mode plant at Table 2's crossover, 60 deg);
preload = min(0.8 K2a V_max_a / R_a, 0.5 n K2d V_max_d / R_d); k_bi = 240 V/rad
(docs/compensation.md).

float64, RK4, dt = 1 ms, 20 s. Writes ``--out`` (default results/compensation/):
``<map>.csv`` (every cell), ``<map>.png`` (heatmaps of the RMSE ratio), ``tradeoff.png``
(RMSE ratio against energy ratio, every cell), ``summary.md`` (where each scheme beats
drive-only by >= 10 % RMSE and at what energy) and ``run_info.md``. The wall time is
dominated by XLA compiles (16 programs of ~5-40 s on the shared 2-core machine).

    python studies/compensation.py                 # the full study (~5 min on 2 cores, 31104 runs)
    python studies/compensation.py --quick         # tiny grid, every map (~3 min, compile-bound)
    python studies/compensation.py --quick --maps authority --schemes drive_only   # ~20 s
    python studies/compensation.py --replot        # figures and summary.md from the CSVs
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import jax

# Every number of the study is float64.
jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _report import fmt, markdown_table  # noqa: E402

import jaxsim  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DTYPE = jnp.float64
BASELINE = "drive_only"

# Scheme label -> (controller, gap-mode gains override or None). "switched_preset_gains"
# is the switched scheme with Gains.default()'s gap-mode gains whatever the authority (what
# happens without the retuning rule); it runs in the switched controller's program.
SCHEMES = {
    "switched": ("switched", None),
    "switched_preset_gains": ("switched", "preset"),
    "preload": ("preload", None),
    "backlash_inverse": ("backlash_inverse", None),
    "drive_only": ("drive_only", None),
}
SCHEME_LABELS = {"switched": "switched (Alg. 2)", "switched_preset_gains": "switched, preset gap gains",
                 "preload": "preload", "backlash_inverse": "backlash inverse", "drive_only": "drive-only (self-check)"}

# Perturbed parameters (each uniform in +-spread of its nominal value, independently), and
# the motor constants, one factor per motor (K1 = K2 in SI). B is the map axis; g, J_B,
# r1, r2 and the voltage limits are kept (the gear geometry fixes the gap B / r2).
PERTURBED = ("m", "l", "J_s", "J_p", "K", "C", "R_d", "L_d", "R_a", "L_a")
SHARED = (("K1d", "K2d"), ("K1a", "K2a"))

PRESET = jaxsim.Params.default(dtype=DTYPE).to_dict()
TAU_D = PRESET["r1"] / PRESET["r2"] * PRESET["K2d"] * PRESET["V_max_d"] / PRESET["R_d"]  # 2.4 N m
TAU_A = PRESET["K2a"] * PRESET["V_max_a"] / PRESET["R_a"]  # 0.0511 N m
MATCH = TAU_D / TAU_A  # 47: the authority factor that gives the anti-drive the drive's stall torque
K_BI_DEFAULT = float(jaxsim.Gains.default(DTYPE).k_bi)

T_FINAL, DT = 20.0, 1e-3
N_STEPS = int(round(T_FINAL / DT))
T_STEP = 5.0  # s, the load step of the disturbance map
BANDWIDTH = 3.0  # Hz, of the random load torque
REFERENCES = {
    "paper": "paper reference: 1 rad, reversal to 0 at 10 s",
    "square": "square wave 1 / 0 rad, period 10 s (reversals at 5, 10, 15 s; none at t_final)",
    "sine": "sine 0.5 - 0.5 cos(2 pi 0.2 t) rad (0.2 Hz)",
}


# ----------------------------------------------------------------------------------------
# What a lane is


@dataclasses.dataclass(frozen=True)
class Setting:
    """How one (block, row) of a map differs from the preset; every field has a unit.

    Attributes:
        route: how the anti-drive authority is raised: "K" (K1a = K2a times ``scale``) or
            "V" (V_max_a times ``scale``).
        scale: the authority factor [-]: stall torque K2a V_max_a / R_a = scale x 0.0511 N m.
        b_hat_ratio: the controller's backlash estimate B_hat / B [-].
        dist: load torque on the pendulum shaft: "none", "random" (std ``dist_level``
            [N m], BANDWIDTH Hz) or "step" (``dist_level`` [N m] from T_STEP s).
        dist_level: [N m].
        noise: std of the measurement noise on theta1 and on theta_p [rad].
        counts: encoder resolution on both shafts [counts/rev] (0: none).
        reference: a key of REFERENCES.
        preload: the preload scheme's bias torque [N m] (None: the rule, ``preload_rule``).
        k_bi: the backlash inverse's gap-closing gain [V/rad of motor angle].
    """

    route: str = "K"
    scale: float = 1.0
    b_hat_ratio: float = 1.0
    dist: str = "none"
    dist_level: float = 0.0
    noise: float = 0.0
    counts: int = 0
    reference: str = "paper"
    preload: Optional[float] = None
    k_bi: float = K_BI_DEFAULT

    @property
    def group(self) -> str:
        """The compiled program the lane runs in (besides the controller)."""
        if self.noise > 0 or self.counts > 0:
            return "sensor"
        return self.reference

    @property
    def tau_a(self) -> float:
        """Nominal anti-drive stall torque K2a V_max_a / R_a [N m]."""
        return self.scale * TAU_A


def preload_rule(tau_a: float) -> float:
    """The preload torque [N m]: 80 % of the anti-drive's stall torque (the default's rule),
    at most half the drive's stall torque (so that the drive keeps half its authority)."""
    return min(0.8 * tau_a, 0.5 * TAU_D)


@dataclasses.dataclass(frozen=True)
class Block:
    label: str
    rows: tuple  # ((row label, row value, Setting), ...)


@dataclasses.dataclass(frozen=True)
class MapSpec:
    name: str
    title: str
    ylabel: str
    schemes: tuple
    blocks: tuple
    n_samples: int


@dataclasses.dataclass(frozen=True)
class Config:
    b_mm: tuple
    n_samples: int
    n_sensor: int  # samples per cell of the sensor map (its noise draws cost ~15x a run)
    spread: float
    seed: int
    max_chunk: int
    quick: bool


FULL = Config(b_mm=(0.0, 0.1, 0.3, 1.0, 2.0, 3.0), n_samples=32, n_sensor=16, spread=0.10, seed=2025, max_chunk=2048,
              quick=False)
QUICK = Config(b_mm=(0.0, 0.1, 2.0), n_samples=2, n_sensor=2, spread=0.10, seed=2025, max_chunk=2048, quick=True)

AUTH_FRACTIONS = (TAU_A / TAU_D, 0.1, 0.25, 0.5, 1.0)  # anti-drive / drive stall torque


def authority_blocks(quick: bool) -> tuple:
    """(label, scale) of the two authorities of maps 2-6: the preset and the drive's."""
    return (("preset anti-drive (0.051 N m)", 1.0), (f"anti-drive = drive (K2a x {MATCH:.0f}, 2.4 N m)", MATCH))


def build_maps(cfg: Config) -> list:
    q = cfg.quick
    pick = (lambda rows: (rows[0], rows[-1])) if q else (lambda rows: rows)
    maps = []
    fr = pick(AUTH_FRACTIONS)
    blocks = []
    for route, what in (("K", "K1a = K2a scaled"), ("V", "V_max_a scaled")):
        rows = tuple((f"{f * TAU_D:.3g} N m" + (" (preset)" if k == 0 else " (= drive)" if f == 1.0 else ""),
                      f * TAU_D, Setting(route=route, scale=f * MATCH if k else 1.0)) for k, f in enumerate(fr))
        blocks.append(Block(f"{route} route: {what}", rows))
    maps.append(MapSpec("authority", "Anti-drive authority x backlash (paper reference)",
                        "anti-drive stall torque [N m]",
                        ("switched", "switched_preset_gains", "preload", "backlash_inverse"), tuple(blocks),
                        cfg.n_samples))

    def per_authority(rows_of):
        return tuple(Block(label, rows_of(scale)) for label, scale in authority_blocks(q))

    dist_rows = pick((("none", 0.0, dict(dist="none")),
                      ("random, std 0.1 N m", 0.1, dict(dist="random", dist_level=0.1)),
                      ("random, std 0.25 N m", 0.25, dict(dist="random", dist_level=0.25)),
                      ("random, std 0.5 N m", 0.5, dict(dist="random", dist_level=0.5)),
                      ("step +0.5 N m at 5 s", 0.5, dict(dist="step", dist_level=0.5)),
                      ("step -0.5 N m at 5 s", -0.5, dict(dist="step", dist_level=-0.5))))
    maps.append(MapSpec("disturbance", f"Load torque on the pendulum shaft x backlash (random: {BANDWIDTH:g} Hz band)",
                        "load torque [N m]", ("switched", "preload", "backlash_inverse"),
                        per_authority(lambda s: tuple((lab, v, Setting(scale=s, **kw)) for lab, v, kw in dist_rows)),
                        cfg.n_samples))
    ratios = pick((0.5, 0.75, 1.0, 1.5, 2.0))
    maps.append(MapSpec("mismatch", "Backlash estimate B_hat / B x backlash", "B_hat / B [-]",
                        ("switched", "backlash_inverse"),
                        per_authority(lambda s: tuple((f"{r:g}", r, Setting(scale=s, b_hat_ratio=r)) for r in ratios)),
                        cfg.n_samples))
    # Quick keeps a noisy row and the encoder, so that the sensor program is exercised.
    sensor_rows = (("none", 0.0, dict()),
                   ("noise 1e-3 rad", 1e-3, dict(noise=1e-3)),
                   ("noise 1e-2 rad", 1e-2, dict(noise=1e-2)),
                   ("encoders 4096 counts/rev", 2 * math.pi / 4096, dict(counts=4096)))
    sensor_rows = sensor_rows[2:] if q else sensor_rows
    maps.append(MapSpec("sensor", "Measurement noise (theta1 and theta_p) and encoders x backlash",
                        "sensor (noise std on theta1 and theta_p)", ("switched", "preload", "backlash_inverse"),
                        per_authority(lambda s: tuple((lab, v, Setting(scale=s, **kw)) for lab, v, kw in sensor_rows)),
                        cfg.n_sensor))
    refs = tuple(REFERENCES)  # all three in quick too: each is its own compiled program
    maps.append(MapSpec("reference", "Reference type x backlash", "reference", ("switched", "preload", "backlash_inverse"),
                        per_authority(lambda s: tuple((r, k, Setting(scale=s, reference=r)) for k, r in enumerate(refs))),
                        cfg.n_samples))
    blocks = []
    for label, scale in authority_blocks(q):
        tau = scale * TAU_A
        levels = pick(sorted({round(x, 4) for x in (0.2 * tau, 0.4 * tau, preload_rule(tau), min(tau, 0.75 * TAU_D))}))
        rows = tuple((f"{p:.3g} N m" + (" (rule)" if abs(p - preload_rule(tau)) < 1e-9 else ""), p,
                      Setting(scale=scale, preload=p)) for p in levels)
        blocks.append(Block(label, rows))
    maps.append(MapSpec("preload_level", "Preload torque x backlash (the preload scheme's own parameter)",
                        "preload torque [N m]", ("preload",), tuple(blocks), cfg.n_samples))
    kb = pick((60.0, K_BI_DEFAULT, 960.0))
    maps.append(MapSpec("k_bi", "Gap-closing gain k_bi x backlash (the backlash inverse's own parameter)",
                        "k_bi [V/rad of motor angle]", ("backlash_inverse",),
                        (Block("preset (the anti-drive is not used)",
                               tuple((f"{k:g}" + (" (default)" if k == K_BI_DEFAULT else ""), k, Setting(k_bi=k))
                                     for k in kb)),), cfg.n_samples))
    return maps


# ----------------------------------------------------------------------------------------
# Inputs of a list of lanes


@dataclasses.dataclass(frozen=True)
class Lane:
    """One run: a setting, a backlash [m], a sample index (its parameter draw and seeds), and
    whether the switched scheme's gap gains are the preset's ("preset") or retuned."""

    setting: Setting
    B: float
    sample: int
    gap_gains: str = "retuned"


class Draws:
    """The common random numbers: parameter factors, disturbance and sensor seeds per sample."""

    def __init__(self, cfg: Config, n: int):
        rng = np.random.default_rng(cfg.seed)
        names = list(PERTURBED) + [pair[0] for pair in SHARED]
        f = rng.uniform(1 - cfg.spread, 1 + cfg.spread, size=(n, len(names)))
        self.factors = {k: f[:, i] for i, k in enumerate(names)}
        for a, b in SHARED:
            self.factors[b] = self.factors[a]
        self.dist_seeds = cfg.seed * 1000 + np.arange(n)
        self.sensor_seeds = cfg.seed * 1000 + 500 + np.arange(n)
        # Unit-std random load torques per sample, held over each step at its midpoint (the
        # rule simulate applies to a staircase), so they run as ``samples`` in the same
        # compiled program as steps and no load (32 sines per RK stage would cost ~30x).
        sig = jaxsim.random_disturbance(1.0, BANDWIDTH, seed=self.dist_seeds, dtype=DTYPE)
        a, fr, ph = (np.asarray(v) for v in (sig.amplitudes, sig.frequencies, sig.phases))
        t = (np.arange(N_STEPS) + 0.5) * DT
        self.unit_random = np.stack([np.sum(a[j, :, None] * np.sin(2 * np.pi * fr[j, :, None] * t + ph[j, :, None]),
                                            axis=0) for j in range(n)])


_RETUNED: dict = {}


def gap_gains(route: str, scale: float) -> tuple:
    """The switched scheme's gap-mode (kp, ki, kd) at an authority: pidtune on the nominal
    gap-mode plant (V_a -> theta1) with Gains.default()'s design (Table 2's 23.4867 rad/s,
    60 deg, double-zero PID, N = 100 rad/s). The V route leaves that plant unchanged."""
    key = (route, float(scale))
    if key not in _RETUNED:
        design = jaxsim.DEFAULT_GAINS_DESIGN
        params = jaxsim.Params.default(dtype=DTYPE, **authority_overrides(route, scale))
        pid, _ = jaxsim.pidtune(jaxsim.mode_plant(params, 1), design["crossovers"][1], design["phase_margins"][1],
                                design["form"], N=design["N"])
        _RETUNED[key] = (float(pid.kp), float(pid.ki), float(pid.kd))
    return _RETUNED[key]


def authority_overrides(route: str, scale: float) -> dict:
    if route == "K":
        return {"K1a": PRESET["K1a"] * scale, "K2a": PRESET["K2a"] * scale}
    if route == "V":
        return {"V_max_a": PRESET["V_max_a"] * scale}
    raise ValueError(f"route must be 'K' or 'V', got {route!r}")


def reference_of(name: str):
    if name == "paper":
        return jaxsim.paper_reference(dtype=DTYPE)
    if name == "square":
        # The staircase of square_wave(0.5, 10.0, 0.5) on [0, 20) s, written as steps so that
        # no jump falls on t_final: square_wave's 4th reversal at t = 20 s is the last
        # sample, whose reference (1 rad) evaluate would take as the last segment's target,
        # so every run would count as not settled.
        return jaxsim.steps((0.0, 5.0, 10.0, 15.0), (1.0, 0.0, 1.0, 0.0), dtype=DTYPE)
    if name == "sine":
        return jaxsim.sine(0.5, 0.2, 0.5, -0.5 * math.pi, dtype=DTYPE)
    raise ValueError(name)


def lane_inputs(lanes: Sequence[Lane], group: str, draws: Draws) -> dict:
    """The batched inputs of ``lanes`` (all of one group): params, gains, disturbance, sensor,
    reference. Depends on the lanes only, never on the scheme: the common random numbers."""
    n = len(lanes)
    vals = {k: np.full(n, v, float) for k, v in PRESET.items()}
    kp = np.tile(np.asarray(jaxsim.Gains.default(DTYPE).kp), (n, 1))
    ki = np.tile(np.asarray(jaxsim.Gains.default(DTYPE).ki), (n, 1))
    kd = np.tile(np.asarray(jaxsim.Gains.default(DTYPE).kd), (n, 1))
    b_hat, preload, k_bi = np.zeros(n), np.zeros(n), np.zeros(n)
    for i, ln in enumerate(lanes):
        s = ln.setting
        vals["B"][i] = ln.B
        for k, v in authority_overrides(s.route, s.scale).items():
            vals[k][i] = v
        for k, f in draws.factors.items():
            vals[k][i] *= f[ln.sample]
        if ln.gap_gains == "retuned":
            kp[i, 1], ki[i, 1], kd[i, 1] = gap_gains(s.route, s.scale)
        b_hat[i] = s.b_hat_ratio * ln.B
        preload[i] = preload_rule(s.tau_a) if s.preload is None else s.preload
        k_bi[i] = s.k_bi
    params = jaxsim.Params.default(dtype=DTYPE, **vals)
    gains = jaxsim.Gains.from_arrays(kp, ki, kd, 100.0, dtype=DTYPE, B_hat=b_hat, preload=preload, k_bi=k_bi)
    out = {"params": params, "gains": gains, "disturbance": None, "sensor": None,
           "reference": reference_of("paper" if group == "sensor" else group)}
    if group == "paper":
        d = np.zeros((n, N_STEPS))
        k_step = int(round(T_STEP / DT))
        for i, ln in enumerate(lanes):
            s = ln.setting
            if s.dist == "random":
                d[i] = s.dist_level * draws.unit_random[ln.sample]
            elif s.dist == "step":
                d[i, k_step:] = s.dist_level
        out["disturbance"] = jaxsim.samples(d, DT, dtype=DTYPE)
    elif group == "sensor":
        out["sensor"] = jaxsim.Sensor(noise_theta1=np.array([ln.setting.noise for ln in lanes]),
                                      noise_theta_p=np.array([ln.setting.noise for ln in lanes]),
                                      counts_theta1=np.array([float(ln.setting.counts) for ln in lanes]),
                                      counts_theta_p=np.array([float(ln.setting.counts) for ln in lanes]),
                                      seed=draws.sensor_seeds[[ln.sample for ln in lanes]].astype(np.uint32))
    return out


def settling_keys(group: str) -> tuple:
    """The settling metric of a reference: after its reversal(s) (mean over them); none for a sine."""
    ref = reference_of("paper" if group == "sensor" else group)
    starts = jaxsim.reference_segments(ref, T_FINAL)
    return tuple(f"seg{k}_settling_time" for k in range(1, len(starts)))


METRICS = ("rmse", "energy_d", "energy_a", "failed", "lost", "diverged", "gap_entries", "time_in_gap")


def run_lanes(lanes: list, group: str, controller: str, draws: Draws, max_chunk: int) -> dict:
    """Evaluate ``lanes`` under ``controller``: dict of (len(lanes),) metric arrays (settling
    already reduced to one number per run). Chunks of one size, so one compile."""
    n = len(lanes)
    n_chunks = max(1, math.ceil(n / max_chunk))
    size = math.ceil(n / n_chunks)
    keys = settling_keys(group)
    parts = []
    for c in range(n_chunks):
        chunk = lanes[c * size:(c + 1) * size]
        chunk = chunk + [chunk[-1]] * (size - len(chunk))  # pad: same shape, same program
        inp = lane_inputs(chunk, group, draws)
        out = jaxsim.evaluate(inp["params"], inp["gains"], inp["reference"], metrics=list(METRICS) + list(keys),
                              controller=controller, disturbance=inp["disturbance"], sensor=inp["sensor"],
                              t_final=T_FINAL, dt=DT)
        out = {k: np.asarray(v) for k, v in out.items()}
        settle = np.mean(np.stack([out.pop(k) for k in keys]), axis=0) if keys else np.full(size, np.nan)
        out["settling"] = settle
        out["energy"] = out["energy_d"] + out["energy_a"]
        parts.append(out)
    return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}


# ----------------------------------------------------------------------------------------
# The cells


def map_lanes(spec: MapSpec, cfg: Config, scheme: str):
    """(key, Lane) for every run of a map under ``scheme``; key = (block, row, B index, sample)."""
    for bi, block in enumerate(spec.blocks):
        for ri, (_, _, setting) in enumerate(block.rows):
            for xi, b in enumerate(cfg.b_mm):
                for j in range(spec.n_samples):
                    gg = "preset" if SCHEMES[scheme][1] == "preset" else "retuned"
                    yield (bi, ri, xi, j), Lane(setting, b * 1e-3, j, gg)


def cell_stats(s: dict, b: dict) -> dict:
    """A cell's numbers, the scheme ``s`` against the baseline ``b`` (per-sample arrays)."""
    out = {"n": len(s["rmse"]), "p_fail_scheme": float(np.mean(s["failed"])),
           "p_fail_drive_only": float(np.mean(b["failed"])),
           "lost_scheme": int(np.sum(s["lost"])), "lost_drive_only": int(np.sum(b["lost"])),
           "diverged_scheme": int(np.sum(s["diverged"])), "diverged_drive_only": int(np.sum(b["diverged"]))}
    for key in ("rmse", "settling", "energy"):
        ok = np.isfinite(s[key]) & np.isfinite(b[key])
        ms, mb = (float(np.mean(s[key][ok])), float(np.mean(b[key][ok]))) if ok.any() else (math.nan, math.nan)
        out[f"{key}_scheme"], out[f"{key}_drive_only"] = ms, mb
        out[f"{key}_ratio"] = ms / mb if mb > 0 else (1.0 if ms == mb else math.nan)
        out[f"{key}_paired_n"] = int(ok.sum())
    ok = np.isfinite(s["rmse"]) & np.isfinite(b["rmse"])
    out["rmse_wins"] = float(np.mean(s["rmse"][ok] < b["rmse"][ok])) if ok.any() else math.nan
    for key in ("gap_entries", "time_in_gap"):
        out[f"{key}_scheme"], out[f"{key}_drive_only"] = float(np.mean(s[key])), float(np.mean(b[key]))
    return out


CSV_COLUMNS = ("map", "block", "row", "row_value", "B_mm", "scheme", "n", "rmse_scheme", "rmse_drive_only",
               "rmse_ratio", "rmse_wins", "settling_scheme", "settling_drive_only", "settling_ratio",
               "settling_paired_n", "p_fail_scheme", "p_fail_drive_only", "energy_scheme", "energy_drive_only",
               "energy_ratio", "gap_entries_scheme", "gap_entries_drive_only", "time_in_gap_scheme",
               "time_in_gap_drive_only", "lost_scheme", "lost_drive_only", "diverged_scheme", "diverged_drive_only",
               "rmse_drive_only_B0", "backlash_penalty", "rmse_vs_backlash_free")


def add_backlash_free(cells: list) -> None:
    """Per cell, drive-only's RMSE at B = 0 on the same row and samples (``rmse_drive_only_B0``),
    what backlash costs drive-only (``backlash_penalty`` = drive-only(B) / drive-only(0)) and
    the scheme against the backlash-free drive-only loop (``rmse_vs_backlash_free``): a
    scheme below 1 there tracks better than drive-only would with no backlash at all, so its
    gain is not backlash compensation. NaN where the grid has no B = 0."""
    zero = {(c["block"], c["row"], c["scheme"]): c["rmse_drive_only"] for c in cells if c["B_mm"] == 0.0}
    for c in cells:
        r0 = zero.get((c["block"], c["row"], c["scheme"]), math.nan)
        c["rmse_drive_only_B0"] = r0
        ok = np.isfinite(r0) and r0 > 0
        c["backlash_penalty"] = c["rmse_drive_only"] / r0 if ok else math.nan
        c["rmse_vs_backlash_free"] = c["rmse_scheme"] / r0 if ok else math.nan


def write_csv(path: Path, cells: list) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for c in cells:
            w.writerow([c[k] if isinstance(c[k], str) else fmt(c[k], 10) for k in CSV_COLUMNS])


def read_csv(path: Path) -> list:
    """The cells of a ``<map>.csv`` (numbers as floats)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    num = [k for k in CSV_COLUMNS if k not in ("map", "block", "row", "scheme")]
    return [{k: (float(v) if k in num else v) for k, v in r.items()} for r in rows]


# ----------------------------------------------------------------------------------------
# Figures and the summary


def plot_map(spec: MapSpec, cfg: Config, cells: list, schemes: Sequence[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nb, ns = len(spec.blocks), len(schemes)
    rows_max = max(len(b.rows) for b in spec.blocks)
    fig, axes = plt.subplots(nb, ns, figsize=(max(4.1 * ns + 1.8, 8.0), 0.42 * rows_max * nb + 1.5 * nb + 0.6), squeeze=False,
                             constrained_layout=True)
    by = {(c["block"], c["row"], c["B_mm"], c["scheme"]): c for c in cells}
    im = None
    for bi, block in enumerate(spec.blocks):
        for si, scheme in enumerate(schemes):
            ax = axes[bi, si]
            grid = np.full((len(block.rows), len(cfg.b_mm)), np.nan)
            worse_fail = np.zeros(grid.shape, bool)
            for ri, (label, _, _) in enumerate(block.rows):
                for xi, b in enumerate(cfg.b_mm):
                    c = by[(block.label, label, float(b), scheme)]
                    grid[ri, xi] = c["rmse_ratio"]
                    worse_fail[ri, xi] = c["p_fail_scheme"] > c["p_fail_drive_only"]
            im = ax.imshow(np.log2(grid), origin="lower", aspect="auto", cmap="RdBu_r", vmin=-1.0, vmax=1.0)
            for (ri, xi), v in np.ndenumerate(grid):
                txt = "NaN" if not np.isfinite(v) else f"{v:.3f}" if v < 10 else f"{v:.0f}"
                strong = np.isfinite(v) and abs(math.log2(v)) > 0.6
                ax.text(xi, ri, txt + ("\n!fail" if worse_fail[ri, xi] else ""), ha="center", va="center",
                        fontsize=6.5, color="white" if strong else "black",
                        fontweight="bold" if np.isfinite(v) and v <= 0.9 and not worse_fail[ri, xi] else "normal")
            ax.set_xticks(range(len(cfg.b_mm)), [f"{b:g}" for b in cfg.b_mm], fontsize=8)
            ax.set_yticks(range(len(block.rows)), [r[0] for r in block.rows], fontsize=7)
            ax.set_xlabel("backlash B [mm]", fontsize=8)
            if si == 0:
                ax.set_ylabel(spec.ylabel, fontsize=7)
            same = scheme == "switched_preset_gains" and block.label.startswith("V route")
            ax.set_title(f"{SCHEME_LABELS[scheme]}\n{block.label}"
                         + ("\n(= retuned: V_max_a leaves the gap-mode plant unchanged)" if same else ""), fontsize=8)
    ticks = [0.5, 0.71, 0.9, 1.0, 1.1, 1.41, 2.0]
    cb = fig.colorbar(im, ax=axes, shrink=0.9, ticks=np.log2(ticks))
    cb.ax.set_yticklabels([f"{t:g}" for t in ticks], fontsize=8)
    cb.set_label("mean RMSE, scheme / drive-only (same draws)", fontsize=8)
    fig.suptitle(f"{spec.title}\nblue: the scheme tracks better than drive-only (bold: >= 10 % better without "
                 "failing more often)\n'!fail': it fails more often than drive-only", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def where_text(cells: list, block: Block) -> str:
    """The winning cells of one block, compactly: 'row: B = 1, 2 mm; ...'."""
    parts = []
    for label, _, _ in block.rows:
        bs = [c["B_mm"] for c in cells if c["row"] == label]
        if bs:
            parts.append(f"{label}: B = {', '.join(f'{b:g}' for b in sorted(bs))} mm")
    return "; ".join(parts)


def summary_rows(spec: MapSpec, cells: list, schemes: Sequence[str]) -> list:
    rows = []
    for block in spec.blocks:
        for scheme in schemes:
            cs = [c for c in cells if c["block"] == block.label and c["scheme"] == scheme]
            win = [c for c in cs if is_win(c)]
            lose = [c for c in cs if c["rmse_ratio"] >= 1.1 or c["p_fail_scheme"] > c["p_fail_drive_only"]]
            finite = [c for c in cs if np.isfinite(c["rmse_ratio"])]
            best = min(finite, key=lambda c: c["rmse_ratio"]) if finite else None
            er = np.array([c["energy_ratio"] for c in win])
            rows.append([
                spec.name, block.label, SCHEME_LABELS[scheme], f"{len(win)} / {len(cs)}",
                where_text(win, block) if win else "nowhere",
                "" if best is None else f"{best['rmse_ratio']:.3f} ({best['row']}, B = {best['B_mm']:g} mm)",
                "" if not win else f"{np.median(er):.2f} [{er.min():.2f}, {er.max():.2f}]",
                f"{len(lose)}",
                f"{np.mean([c['p_fail_scheme'] for c in cs]):.3f} / {np.mean([c['p_fail_drive_only'] for c in cs]):.3f}",
            ])
    return rows


def is_win(c: dict) -> bool:
    """>= 10 % lower mean RMSE than drive-only on the same draws, and no more failures."""
    return c["rmse_ratio"] <= 0.9 and c["p_fail_scheme"] <= c["p_fail_drive_only"]


def headline_rows(cells: list, schemes: Sequence[str]) -> list:
    """One row per scheme over every map: how many cells it wins, where, the energy there,
    its best and worst cell, and how many of its wins beat even the backlash-free drive-only."""
    rows = []
    for scheme in schemes:
        cs = [c for c in cells if c["scheme"] == scheme]
        if not cs:
            continue
        win = [c for c in cs if is_win(c)]
        finite = [c for c in cs if np.isfinite(c["rmse_ratio"])]
        best = min(finite, key=lambda c: c["rmse_ratio"]) if finite else None
        worst = max(finite, key=lambda c: c["rmse_ratio"]) if finite else None
        by_map = {}
        for c in win:
            by_map.setdefault(c["map"], []).append(c)
        where = "; ".join(f"{m}: {len(v)}, B {min(c['B_mm'] for c in v):g}-{max(c['B_mm'] for c in v):g} mm"
                          for m, v in by_map.items()) or "nowhere"
        er = np.array([c["energy_ratio"] for c in win])
        gr = np.array([c["gap_entries_scheme"] / max(c["gap_entries_drive_only"], 1.0) for c in win])
        below = [c for c in win if np.isfinite(c["rmse_vs_backlash_free"]) and c["rmse_vs_backlash_free"] < 1.0]
        st = np.array([c["settling_ratio"] for c in cs if np.isfinite(c["settling_ratio"])])
        cell = lambda c: f"{c['rmse_ratio']:.4g} ({c['map']}, {c['block'].split(' (')[0]}, {c['row']}, B = {c['B_mm']:g} mm)"
        rows.append([
            SCHEME_LABELS[scheme], f"{len(win)} / {len(cs)}", where,
            f"{np.median(er):.2f} [{er.min():.2f}, {er.max():.2f}]" if win else "-",
            f"{np.median(gr):.0f}x" if win else "-",
            f"{len(below)} / {len(win)}" if win else "-",
            "" if best is None else cell(best), "" if worst is None else cell(worst),
            f"{np.median(st):.3f} [{st.min():.3f}, {st.max():.3f}]" if len(st) else "-",
            f"{sum(1 for c in cs if c['p_fail_scheme'] > c['p_fail_drive_only'])}",
        ])
    return rows


def penalty_rows(cells: list) -> list:
    """Per map and block: the most backlash costs drive-only, drive-only(B) / drive-only(0)
    on the same row and draws. A scheme that only removed the backlash's effect could not
    lower drive-only's RMSE by more than 1 - 1 / penalty."""
    rows, seen = [], {}
    for c in cells:
        if np.isfinite(c["backlash_penalty"]):
            k = (c["map"], c["block"])
            if k not in seen or c["backlash_penalty"] > seen[k]["backlash_penalty"]:
                seen[k] = c
    for (m, b), c in seen.items():
        rows.append([m, b, f"{c['backlash_penalty']:.4f}", f"{c['row']}, B = {c['B_mm']:g} mm",
                     f"{100 * (1 - 1 / c['backlash_penalty']):.2f} %"])
    return rows


PENALTY_HEADER = ("map", "block", "largest drive-only RMSE(B) / RMSE(B = 0)", "at (row, backlash)",
                  "most a perfect backlash compensation could gain")


HEADLINE_HEADER = ("scheme", "cells >= 10 % better", "where (map: cells, backlash range)",
                   "energy ratio there: median [range]", "gap entries there vs drive-only (median)",
                   "wins also below drive-only at B = 0", "best RMSE ratio (cell)", "worst RMSE ratio (cell)",
                   "settling ratio: median [range]", "cells failing more often")


def plot_tradeoff(cells: list, schemes: Sequence[str], path: Path) -> None:
    """Every cell of every map: RMSE ratio against energy ratio, one colour per scheme."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.2), constrained_layout=True)
    colors = {"switched": "tab:blue", "switched_preset_gains": "tab:cyan", "preload": "tab:red",
              "backlash_inverse": "tab:green", "drive_only": "k"}
    for scheme in schemes:
        cs = [c for c in cells if c["scheme"] == scheme and np.isfinite(c["rmse_ratio"])
              and np.isfinite(c["energy_ratio"])]
        if not cs:
            continue
        x = np.array([c["energy_ratio"] for c in cs])
        y = np.array([c["rmse_ratio"] for c in cs])
        ax.scatter(x, y, s=14, alpha=0.6, color=colors.get(scheme, "grey"), label=f"{SCHEME_LABELS[scheme]} ({len(cs)})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import FixedLocator, NullLocator

    lo, hi = ax.get_ylim()
    yt = [t for t in (0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1.0, 1.2, 1.5, 2, 3, 5, 7, 10, 20) if lo <= t <= hi]
    ax.yaxis.set_major_locator(FixedLocator(yt))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.set_yticklabels([f"{t:g}" for t in yt])
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(0.9, color="k", lw=0.8, ls="--")
    ax.axvline(1.0, color="k", lw=0.8)
    ax.text(ax.get_xlim()[0] * 1.05, 0.88, "10 % better", fontsize=8, va="top")
    ax.set_xlabel("energy (drive + anti-drive), scheme / drive-only [-]")
    ax.set_ylabel("mean RMSE, scheme / drive-only [-]")
    ax.set_title("Every cell of every map: below the dashed line = >= 10 % better tracking\n"
                 "right of the vertical line = more energy than drive-only", fontsize=9)
    ax.legend(fontsize=8, loc="best")
    ax.grid(True, which="both", alpha=0.2)
    fig.savefig(path, dpi=90)
    plt.close(fig)


SUMMARY_HEADER = ("map", "block", "scheme", "cells >= 10 % better", "where (row: backlash)",
                  "best RMSE ratio (cell)", "energy ratio where better: median [range]",
                  "cells >= 10 % worse or failing more", "mean P(fail) scheme / drive-only")


def machine_info() -> dict:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "devices": ", ".join(str(d) for d in jax.devices()),
            "python": platform.python_version(), "jax": jax.__version__, "jaxsim": jaxsim.__version__,
            "platform": platform.platform()}


# ----------------------------------------------------------------------------------------


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "results" / "compensation", help="tables and figures")
    p.add_argument("--quick", action="store_true", help="tiny grid (3 backlash values, 2 rows per block, 2 samples)")
    p.add_argument("--maps", default=None, help="comma-separated subset of the maps (default: all)")
    p.add_argument("--schemes", default=None,
                   help="comma-separated subset of the compared schemes; 'drive_only' adds drive-only as a scheme "
                        "against itself, a check of the common random numbers (its ratios must be exactly 1)")
    p.add_argument("--samples", type=int, default=None, help="samples per cell (default 32; 16 in the sensor map; 2 with --quick)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--replot", action="store_true",
                   help="redraw the figures and summary.md from the <map>.csv already in --out (no simulation)")
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    cfg = QUICK if args.quick else FULL
    if args.samples:
        cfg = dataclasses.replace(cfg, n_samples=args.samples, n_sensor=args.samples)
    maps = build_maps(cfg)
    if args.maps:
        want = args.maps.split(",")
        unknown = set(want) - {m.name for m in maps}
        if unknown:
            p.error(f"unknown map(s) {sorted(unknown)}; maps: {[m.name for m in maps]}")
        maps = [m for m in maps if m.name in want]
    chosen = None if args.schemes is None else args.schemes.split(",")
    if chosen is not None and set(chosen) - set(SCHEMES):
        p.error(f"unknown scheme(s) {sorted(set(chosen) - set(SCHEMES))}; schemes: {list(SCHEMES)}")

    def schemes_of(spec):
        if chosen is None:
            return list(spec.schemes)
        return [s for s in spec.schemes if s in chosen] + (["drive_only"] if "drive_only" in chosen else [])

    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    args.out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        cells_by_map = {spec.name: read_csv(args.out / f"{spec.name}.csv") for spec in maps}
        old = args.out / "summary.md"
        runs = [ln for ln in old.read_text().splitlines() if ln.startswith("Run: ")] if old.exists() else []
        suffix = " Figures and tables redrawn from its CSVs."
        run_line = (runs[0].split(suffix)[0] if runs else "Run: recorded in run_info.md.") + suffix
        text = write_reports(maps, cfg, cells_by_map, schemes_of, args.out, run_line)
        say(text)
        return 0
    draws = Draws(cfg, max(m.n_samples for m in maps))

    # Every distinct run, per (group, role, controller): the baseline's lanes and the
    # schemes' lanes are built and evaluated separately, on the same inputs by construction.
    calls: dict = {}
    for spec in maps:
        for role, scheme in [("baseline", BASELINE)] + [("scheme", s) for s in schemes_of(spec)]:
            for _, lane in map_lanes(spec, cfg, scheme):
                key = (lane.setting.group, role, SCHEMES[scheme][0])
                calls.setdefault(key, {}).setdefault(lane, None)
    order = sorted(calls, key=lambda k: (["paper", "square", "sine", "sensor"].index(k[0]), k[1], k[2]))
    results: dict = {}
    timings = []
    say(f"compensation study: {len(maps)} maps, {sum(len(v) for v in calls.values())} runs in {len(order)} "
        f"evaluate programs (float64, RK4, dt = {DT * 1e3:g} ms, {T_FINAL:g} s)")
    for k, key in enumerate(order):
        group, role, controller = key
        lanes = list(calls[key])
        t0 = time.perf_counter()
        res = run_lanes(lanes, group, controller, draws, cfg.max_chunk)
        for i, lane in enumerate(lanes):
            results[(key, lane)] = {m: v[i] for m, v in res.items()}
        dt_call = time.perf_counter() - t0
        timings.append((group, role, controller, len(lanes), dt_call))
        served = [m.name for m in maps if any(ln.setting.group == group for _, ln in map_lanes(m, cfg, BASELINE))]
        say(f"[{k + 1}/{len(order)}] {group:6s} {role:8s} {controller:16s} {len(lanes):5d} runs "
            f"{dt_call:6.1f} s (maps: {', '.join(served)}; total {time.perf_counter() - t_start:.0f} s)")

    cells_by_map = {}
    for spec in maps:
        schemes = schemes_of(spec)
        cells = []
        for scheme in schemes:
            per = {}
            for key, lane in map_lanes(spec, cfg, scheme):
                ck = (lane.setting.group, "scheme", SCHEMES[scheme][0])
                bk = (lane.setting.group, "baseline", BASELINE)
                base_lane = dataclasses.replace(lane, gap_gains="retuned")
                per.setdefault(key[:3], ([], []))
                per[key[:3]][0].append(results[(ck, lane)])
                per[key[:3]][1].append(results[(bk, base_lane)])
            for (bi, ri, xi), (s_list, b_list) in per.items():
                s = {m: np.array([r[m] for r in s_list]) for m in s_list[0]}
                b = {m: np.array([r[m] for r in b_list]) for m in b_list[0]}
                block = spec.blocks[bi]
                label, value, _ = block.rows[ri]
                cells.append({"map": spec.name, "block": block.label, "row": label, "row_value": value,
                              "B_mm": float(cfg.b_mm[xi]), "scheme": scheme, **cell_stats(s, b)})
        add_backlash_free(cells)
        cells_by_map[spec.name] = cells
        write_csv(args.out / f"{spec.name}.csv", cells)
        n_win = sum(1 for c in cells if is_win(c))
        say(f"map {spec.name}: {len(cells)} cells, {n_win} with a scheme >= 10 % better; wrote {spec.name}.csv "
            f"(total {time.perf_counter() - t_start:.0f} s)")

    wall = time.perf_counter() - t_start
    info = machine_info()
    run_lines = [
        "# Run record of studies/compensation.py", "",
        "* command: `" + f"python studies/compensation.py {' '.join(argv if argv is not None else sys.argv[1:])}".rstrip()
        + "`",
        f"* mode: {'QUICK (tiny grid: a smoke test, not results)' if cfg.quick else 'full'}",
        f"* wall time: {wall:.0f} s ({wall / 60:.1f} min), of which evaluate calls "
        f"{sum(t[-1] for t in timings):.0f} s (XLA compiles included)",
        f"* machine: {info['cpu']}, {info['cores']} cores (shared), JAX devices: {info['devices']}; {info['platform']}",
        f"* load average (1, 5, 15 min) at the start {', '.join(f'{x:.1f}' for x in load_start)}, at the end "
        f"{', '.join(f'{x:.1f}' for x in os.getloadavg())} (other users of the machine slow every number here)",
        f"* software: Python {info['python']}, JAX {info['jax']}, jaxsim {info['jaxsim']}",
        f"* numerics: float64 (jax_enable_x64), RK4, dt = {DT * 1e3:g} ms, t_final = {T_FINAL:g} s, "
        "metrics streamed by jaxsim.evaluate",
        f"* grid: B = {', '.join(f'{b:g}' for b in cfg.b_mm)} mm; {cfg.n_samples} samples per cell "
        f"({cfg.n_sensor} in the sensor map); parameters uniform within +-{100 * cfg.spread:g} % "
        f"({', '.join(PERTURBED)}, K1d = K2d, K1a = K2a); seed {cfg.seed}",
        f"* runs: {sum(len(v) for v in calls.values())} in {len(order)} compiled programs", "",
        markdown_table(("group", "role", "controller", "runs", "seconds (compile + run)"),
                       [[g, r, c, n, f"{t:.1f}"] for g, r, c, n, t in timings]),
        "",
    ]
    (args.out / "run_info.md").write_text("\n".join(run_lines))
    run_line = (f"Run: {'quick' if cfg.quick else 'full'} grid, {sum(len(v) for v in calls.values())} runs, wall "
                f"time {wall:.0f} s on {info['cpu']} ({info['cores']} cores, shared), float64, RK4, dt = "
                f"{DT * 1e3:g} ms (run_info.md).")
    text = write_reports(maps, cfg, cells_by_map, schemes_of, args.out, run_line)
    say(text)
    say(f"total wall time {time.perf_counter() - t_start:.1f} s")
    return 0


def write_reports(maps: Sequence[MapSpec], cfg: Config, cells_by_map: dict, schemes_of, out: Path,
                  run_line: str) -> str:
    """The heatmaps, ``tradeoff.png`` and ``summary.md`` from the cells of every map; returns
    the summary's text."""
    summary, all_cells = [], []
    for spec in maps:
        cells, schemes = cells_by_map[spec.name], schemes_of(spec)
        add_backlash_free(cells)
        all_cells += cells
        plot_map(spec, cfg, cells, schemes, out / f"{spec.name}.png")
        summary += summary_rows(spec, cells, schemes)
    all_schemes = [s for s in SCHEMES if any(c["scheme"] == s for c in all_cells)]
    if all_cells:
        plot_tradeoff(all_cells, all_schemes, out / "tradeoff.png")
    lines = [
        "# Where does each backlash-compensation scheme pay? (summary)", "",
        ("**QUICK RUN: a smoke test on a tiny grid, not results.**\n\n" if cfg.quick else "")
        + "Each cell: mean over the same parameter draws, disturbance and noise seeds (common random numbers) of "
        "the scheme and of drive-only. 'Better' = mean RMSE ratio scheme / drive-only <= 0.9 with no more "
        "failures than drive-only; 'worse' = ratio >= 1.1 or more failures. Energy = energy_d + energy_a "
        "(|V i| integrated), as a ratio to drive-only. The maps, their rows and the rules (gains, preload, k_bi) "
        "are in docs/compensation.md; every cell is in `<map>.csv`, the heatmaps in `<map>.png`, RMSE against "
        "energy for every cell in `tradeoff.png`.", "",
        "## Per scheme, over every map", "",
        "'Wins also below drive-only at B = 0': winning cells where the scheme's RMSE is lower than drive-only's "
        "with no backlash (same row and draws); there the gain is extra loop gain, not backlash compensation. "
        "Settling: mean settling time (2 % band) after the reversal(s), scheme / drive-only, over the cells of "
        "the step references where both settle.", "",
        markdown_table(HEADLINE_HEADER, headline_rows(all_cells, all_schemes)), "",
        "## What backlash costs drive-only", "",
        "The room any backlash compensation has: drive-only's RMSE with the backlash over drive-only's RMSE "
        "without it (B = 0), same row and draws, the largest over the map's backlash values.", "",
        markdown_table(PENALTY_HEADER, penalty_rows(all_cells)), "",
        "## Per map, block and scheme", "",
        markdown_table(SUMMARY_HEADER, summary), "",
        run_line, "",
    ]
    text = "\n".join(lines)
    (out / "summary.md").write_text(text)
    return text


if __name__ == "__main__":
    sys.exit(main())
