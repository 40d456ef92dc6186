"""Reproduce the paper's study on the default preset: Tables 1, 2, 5 and Figures 6-10.

    python studies/reproduce_paper.py --out out/reproduce

does, in float64, in about 30 s on two CPU cores, on jaxsim's public API only:

1. tunes the three mode controllers with the open ``pidtune`` on the linearised mode
   plants of ``Params.default()`` and prints Table 1 (gains) and Table 2 (requested and
   achieved crossover and phase margin, closed-loop stability) analogues next to the
   paper's; re-tunes the paper's own gap-mode plant as a check of the tuner against
   Table 1;
2. simulates the switched drive / anti-drive PID and the drive-only PID on the paper's
   reference (1 rad, reversal to 0 rad at t = 10 s; 20 s, RK4, dt = 1 ms);
3. writes the Table 5 analogue (per-segment step metrics, RMSE) with the paper's numbers
   beside it, and the anti-drive / drive energy ratio against the paper's "power ratio
   3.4";
4. writes Figures 6-10 analogues (PNG) and a plain-text account of what matches the
   paper and what does not.

The paper's numbers come from "Tracking Control and Backlash Compensation in an Inverted
Pendulum with Switched-Mode PID Controllers" (Tables 1, 2, 5 and Sections 3, 4); they
belong to its own sign-flipped model with unstated parameters (docs/model.md), so they
are shown for comparison, never used.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from typing import Any, Optional, Sequence

import jax

# Every number of the study is float64 (the paper used MATLAB's doubles).
jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _report import Steps, write_table  # noqa: E402

import jaxsim  # noqa: E402

# The paper's tables, as printed. Table 2's frequency column is labelled Hz but pidtune
# reports rad/s; its phase margins are achieved values (Section 3 states an 80 deg target).
PAPER_TABLE1 = {0: (-74.87, -34.67, -40.41), 1: (5149.0, 6388.0, 1037.0), 2: (-1680.0, -2510.0, -283.0)}
PAPER_TABLE2 = {0: (8.36, 60.0), 1: (23.4867, 75.082), 2: (46.2814, 70.706)}
# Table 5 and Section 4 (RMSE): (drive / anti-drive, drive only).
PAPER_TABLE5 = {
    "peak_time": (1.037, 1.162),
    "overshoot": (68.7, 323.5),
    "settling_time": (2.199, 4.6),
    "rmse": (0.28, 0.3591),
}
PAPER_POWER_RATIO = 3.4  # Section 3: "power ratio of the anti-drive to the drive"

MODE_LABELS = ("0: positive contact (drive, V_d)", "1: gap (anti-drive, V_a)", "2: negative contact (drive, V_d)")
SEGMENTS = ("0-10 s: step 0 -> 1 rad", "10-20 s: reversal 1 -> 0 rad")


# --------------------------------------------------------------------------------------
# Tables 1 and 2: tuning
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class TuningResult:
    gains: Any  # jaxsim.Gains
    infos: list
    equals_default: bool
    max_rel_diff_default: float
    paper_gap_gains: Any  # jaxsim.PID of the paper's own gap plant
    paper_gap_info: Any
    paper_targets: list  # [(mode, gains or None, info or None, error str or None)]


def tune_paper_modes(params) -> TuningResult:
    """Tune the mode controllers, the paper-gap-plant check, and the paper's literal targets."""
    from jaxsim import Gains, mode_plant, pidtune, pidtune_modes

    gains, infos = pidtune_modes(params)  # the design of Gains.default(): Table 2's crossovers, 60 deg
    default = Gains.default(dtype=np.asarray(params.m).dtype)
    rel = max(
        float(np.max(np.abs(np.asarray(getattr(gains, k)) - np.asarray(getattr(default, k)))
                     / np.abs(np.asarray(getattr(default, k)))))
        for k in ("kp", "ki", "kd", "N")
    )
    # The paper's own gap-mode plant: Table 3's anti-drive data, K1a = K2a = 0.01, and a
    # 1 kg mass at 0.3 m (docs/model.md); MATLAB's unfiltered "PID" type at Table 2's
    # mode-1 crossover and achieved margin.
    paper_gap = dataclasses.replace(params, m=params.m * 0 + 1.0, l=params.l * 0 + 0.3)
    g_gap, i_gap = pidtune(mode_plant(paper_gap, 1), PAPER_TABLE2[1][0], PAPER_TABLE2[1][1], "PID2Z", N=None)
    # Table 2's literal (crossover, margin) pairs on this project's plants.
    literal = []
    for k in range(3):
        try:
            # MATLAB's "PID" type, as the paper's: unfiltered.
            g_k, i_k = pidtune(mode_plant(params, k), PAPER_TABLE2[k][0], PAPER_TABLE2[k][1], "PID2Z", N=None)
            literal.append((k, g_k, i_k, None))
        except ValueError as err:
            literal.append((k, None, None, str(err)))
    return TuningResult(gains, infos, rel < 1e-6, rel, g_gap, i_gap, literal)


def table1_rows(tr: TuningResult):
    rows = []
    for k in range(3):
        kp, ki, kd = (float(np.asarray(getattr(tr.gains, f))[k]) for f in ("kp", "ki", "kd"))
        pk = PAPER_TABLE1[k]
        rows.append([MODE_LABELS[k], kp, ki, kd, float(tr.gains.N), kp * kp / (4 * ki * kd), pk[0], pk[1], pk[2]])
    return rows


TABLE1_HEADER = ["mode", "Kp [V/rad]", "Ki [V/(rad s)]", "Kd [V s/rad]", "N [rad/s]", "Kp^2/(4 Ki Kd)",
                 "paper Kp", "paper Ki", "paper Kd"]


def table2_rows(tr: TuningResult):
    rows = []
    for k, info in enumerate(tr.infos):
        m = info.margins
        rows.append([
            MODE_LABELS[k], info.requested_crossover, info.crossover, info.requested_phase_margin,
            info.phase_margin, len(m.gain_crossovers), _gm_text(m), m.sensitivity_peak, info.stable,
            float(np.max(info.closed_loop_poles.real)), PAPER_TABLE2[k][0], PAPER_TABLE2[k][1],
        ])
    return rows


TABLE2_HEADER = ["mode", "requested wc [rad/s]", "achieved wc [rad/s]", "requested PM [deg]", "achieved PM [deg]",
                 "gain crossovers", "gain margins (x)", "Ms", "closed-loop stable", "max Re(pole) [1/s]",
                 "paper wc (printed 'Hz', pidtune: rad/s)", "paper PM [deg]"]


def _gm_text(m) -> str:
    return ", ".join(f"{g:.3g}" for g in m.gain_margins) or "inf"


# --------------------------------------------------------------------------------------
# Simulation and Table 5
# --------------------------------------------------------------------------------------


def simulate_both(params, gains, t_final: float, dt: float, t_reverse: float):
    """Switched and drive-only runs on the paper's reference.

    Returns:
        ``{controller: run}`` with numpy copies of the trajectory's ``t``, ``x``, ``mode``,
        ``u``, ``ref``, ``diverged`` and ``metrics``: ``jaxsim.summarize`` of the run, whose
        per-segment step metrics are MATLAB ``stepinfo`` (R2021a+) on [0, t_reverse) and
        [t_reverse, t_final] with yinit = the output at the segment's first sample, yfinal =
        the segment's reference level, times from the segment start.
    """
    dtype = np.asarray(params.m).dtype
    ref = jaxsim.paper_reference(t_reverse=t_reverse, dtype=dtype)
    out = {}
    for controller in ("switched", "drive_only"):
        traj = jaxsim.simulate(params, gains, ref, t_final=t_final, dt=dt, controller=controller)
        run = {k: np.asarray(getattr(traj, k)) for k in ("t", "x", "mode", "u", "ref", "diverged")}
        metrics = jaxsim.summarize(traj, jaxsim.reference_segments(ref, t_final))
        run["metrics"] = {k: np.asarray(v).item() for k, v in metrics.items()}
        out[controller] = run
    return out


def segment_metrics(run):
    """The two segments' step metrics of a run: ``[{stepinfo field: value}, ...]``."""
    m = run["metrics"]
    return [{f: m[f"seg{k}_{f}"] for f in jaxsim.STEP_FIELDS} for k in range(2)]


def peak_powers(run):
    """Peak electrical powers max |V i| [W] of drive and anti-drive."""
    u, x = run["u"], run["x"]
    return float(np.max(np.abs(u[:, 0] * x[:, 4]))), float(np.max(np.abs(u[:, 1] * x[:, 5])))


def gap_episodes(run, dt: float):
    """Durations of the gap episodes: median, longest, its start, and whether the run ends in the gap."""
    mode, t = run["mode"], run["t"]
    gap = np.concatenate([[False], mode == 1, [False]])
    starts = np.flatnonzero(~gap[:-1] & gap[1:])  # first sample of each gap episode
    ends = np.flatnonzero(gap[:-1] & ~gap[1:])  # one past its last sample
    durations = (ends - starts) * dt
    longest = int(np.argmax(durations)) if durations.size else None
    return {
        "gap_median": float(np.median(durations)) if durations.size else math.nan,
        "gap_longest": float(durations[longest]) if durations.size else math.nan,
        "gap_longest_start": float(t[starts[longest]]) if durations.size else math.nan,
        "ends_in_gap": bool(mode[-1] == 1),
    }


def table5_rows(sw_seg, do_seg, rmse_sw, rmse_do):
    defs = {
        "peak_time": ("peak time [s]", "MATLAB PeakTime: sample time of max |y - yinit|, from segment start"),
        "overshoot": ("overshoot [%]", "MATLAB Overshoot: 100 max((y - yinit)/(yfinal - yinit) - 1)"),
        "settling_time": ("settling time [s]", "MATLAB SettlingTime (R2021a+): 2 % of |yfinal - yinit|"),
        "transient_time": ("transient time [s]", "MATLAB TransientTime = pre-R2021a SettlingTime: 2 % of peak error"),
        "rise_time": ("rise time [s]", "MATLAB RiseTime: 10 % -> 90 %"),
    }
    rows = []
    for key, (name, definition) in defs.items():
        paper = PAPER_TABLE5.get(key, (None, None))
        for s in range(2):
            note = "" if paper[0] is None else " (segment not stated)"
            rows.append([name, SEGMENTS[s], definition, sw_seg[s][key], do_seg[s][key],
                         None if paper[0] is None else f"{paper[0]:g}{note}",
                         None if paper[1] is None else f"{paper[1]:g}{note}"])
    rows.append(["RMSE [rad]", "0-20 s, all samples", "paper Section 4: sqrt(mean((y - ref)^2)) over the 1 ms samples",
                 rmse_sw, rmse_do, f"{PAPER_TABLE5['rmse'][0]:g}", f"{PAPER_TABLE5['rmse'][1]:g}"])
    return rows


TABLE5_HEADER = ["metric", "segment", "definition", "drive / anti-drive (switched)", "drive only",
                 "paper: drive / anti-drive", "paper: drive only"]


# --------------------------------------------------------------------------------------
# The paper's printed equations (opt-in, for comparison only)
# --------------------------------------------------------------------------------------


def paper_printed_rhs(x, u, p, params):
    """The paper's printed mode equations (Section 2, f(x, u, p) for p = 0, 1, 2), literally.

    Unlike the corrected model (docs/model.md) they add +tau2 / (m l^2 + J_B) to the
    pendulum and -tau2 / (n J_p) to the pinion (erratum 1), drop gravity in the gap
    (erratum 2), and divide gravity by l, the anti-drive torque by m l^2 + J_s (erratum 3).
    Their state equations already use the velocity for the back-EMF. For comparison only:
    the study never simulates the paper's figures with it.

    Args:
        x: (6,) state; u: (2,) voltages [V]; p: contact mode (0, 1, 2); params: ``Params``.

    Returns:
        (6,) derivative.
    """
    import jax.numpy as jnp

    x1, x2, x3, x4, x5, x6 = x
    n = params.r1 / params.r2
    kbar, cbar = params.K * params.r1 * params.r2, params.C * params.r1 * params.r2
    r3, r3dot = n * x1 - x3, n * x2 - x4
    tau = jnp.select([p == 0, p == 2], [kbar * r3 + cbar * r3dot, kbar * (r3 + params.B / params.r2) + cbar * r3dot],
                     jnp.zeros_like(r3))
    contact = (p == 0) | (p == 2)
    ml2 = params.m * params.l ** 2
    dx2 = (jnp.where(contact, params.g * jnp.sin(x1) / params.l, 0.0) + tau / (ml2 + params.J_B)
           + params.K2a * x6 / (ml2 + params.J_s))
    dx4 = -tau / (n * params.J_p) + params.K2d * x5 / params.J_p
    dx5 = (-x5 * params.R_d - params.K1d * x4) / params.L_d + u[0] / params.L_d
    dx6 = (-x6 * params.R_a - params.K1a * x2) / params.L_a + u[1] / params.L_a
    return jnp.stack([x2, dx2, x4, dx4, dx5, dx6])


def printed_model_check(params, horizon: float = 0.02, deflection: float = 1e-6):
    """What the printed equations do: contact-mode eigenvalues and passive energy growth.

    Linearises both models in positive contact (``jax.jacfwd``) and integrates both with
    zero voltages for ``horizon`` seconds from a mesh deflection r3 = ``deflection`` rad
    (RK4, 10 us steps, contact mode held at 0), measuring the physical energy
    (``jaxsim.energy``).

    Returns:
        dict with the largest real part of each model's eigenvalues [1/s] and the energy
        ratio E(horizon) / E(0) of each (E measured from the upright rest energy).
    """
    from jaxsim import energy, plant_rhs

    def rk4(f, y, dt):
        k1 = f(y)
        k2 = f(y + 0.5 * dt * k1)
        k3 = f(y + 0.5 * dt * k2)
        k4 = f(y + dt * k3)
        return y + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)

    x0 = jnp.zeros(6, dtype=jnp.result_type(params.m)).at[2].set(-deflection)  # r3 = n*0 - theta_p
    u0 = jnp.zeros(2, dtype=x0.dtype)
    p0 = jnp.asarray(0)
    printed = lambda x: paper_printed_rhs(x, u0, p0, params)
    corrected = lambda x: plant_rhs(x, u0, p0, params)
    out = {}
    e_rest = energy(params, jnp.zeros(6, dtype=x0.dtype))
    for name, f in (("printed", printed), ("corrected", corrected)):
        eig = np.linalg.eigvals(np.asarray(jax.jacfwd(f)(jnp.zeros(6, dtype=x0.dtype))))
        dt = 1e-5
        steps = int(round(horizon / dt))
        x = jax.lax.fori_loop(0, steps, lambda k, y: rk4(f, y, dt), x0)
        out[name] = {
            "max_real_eig": float(np.max(eig.real)),
            "energy_ratio": float((energy(params, x) - e_rest) / (energy(params, x0) - e_rest)),
        }
    return out


# --------------------------------------------------------------------------------------
# Figures 6-10
# --------------------------------------------------------------------------------------


def _first_gap_window(run, t_from: float, width: float = 0.06):
    t, mode = run["t"], run["mode"]
    idx = np.flatnonzero((mode == 1) & (t >= t_from))
    if idx.size == 0:
        return None
    t0 = t[idx[0]]
    return t0 - 0.25 * width, t0 + 0.75 * width


def make_figures(runs, out_dir: str, subtitle: str, t_reverse: float):
    """Write fig6 ... fig10 (and a difference plot) as PNG; returns the file names."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    sw, do = runs["switched"], runs["drive_only"]
    t = sw["t"]
    files = []
    zoom = _first_gap_window(sw, t_reverse)

    def save(fig, name):
        path = os.path.join(out_dir, name)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(name)

    def zoom_axis(ax, signal_t, signals, labels, ylabel, step=False):
        if zoom is None:
            ax.set_visible(False)
            return
        sel = (signal_t >= zoom[0]) & (signal_t <= zoom[1])
        for s, lab in zip(signals, labels):
            if step:
                ax.step(signal_t[sel], s[sel], where="post", label=lab, lw=1.2)
            else:
                ax.plot(signal_t[sel], s[sel], label=lab, lw=1.2)
        ax.set_xlabel("time t [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(f"zoom on the first gap crossing after the reversal ({zoom[0]:.3f}-{zoom[1]:.3f} s)", fontsize=9)
        ax.grid(alpha=0.3)

    # Figure 6: controller selection (contact mode p and which controller drives what).
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6.5), constrained_layout=True)
    a1.step(t, sw["mode"], where="post", lw=0.9, color="C0")
    a1.set_yticks([0, 1, 2], ["0: ctr0 -> drive", "1: ctr0 -> drive,\n    ctr1 -> anti-drive", "2: ctr2 -> drive"])
    a1.set_ylabel("contact mode p (Algorithm 1)")
    a1.set_xlabel("time t [s]")
    a1.set_title("Figure 6 analogue: controller selection, switched drive / anti-drive\n" + subtitle, fontsize=10)
    a1.grid(alpha=0.3)
    zoom_axis(a2, t, [sw["mode"]], ["p"], "contact mode p", step=True)
    a2.set_yticks([0, 1, 2])
    save(fig, "fig6_mode_selection.png")

    # Figure 7: drive effort.
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6.5), constrained_layout=True)
    a1.plot(t, sw["u"][:, 0], lw=0.9, color="C0", label="V_d (switched)")
    a1.set_ylabel("drive voltage V_d [V]")
    a1.set_xlabel("time t [s]")
    a1.set_title("Figure 7 analogue: control effort of the drive, switched controller\n" + subtitle, fontsize=10)
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    zoom_axis(a2, t, [sw["u"][:, 0], sw["x"][:, 4]], ["V_d [V]", "i_d [A]"], "V_d [V], i_d [A]")
    if zoom is not None:
        a2.legend(fontsize=8)
    save(fig, "fig7_drive_effort.png")

    # Figure 8: anti-drive effort.
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6.5), constrained_layout=True)
    a1.plot(t, sw["u"][:, 1], lw=0.9, color="C1", label="V_a (switched)")
    a1.set_ylabel("anti-drive voltage V_a [V]")
    a1.set_xlabel("time t [s]")
    a1.set_title("Figure 8 analogue: control effort of the anti-drive (non-zero only in the gap, p = 1)\n"
                 + subtitle, fontsize=10)
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    zoom_axis(a2, t, [sw["u"][:, 1], 10 * sw["x"][:, 5]], ["V_a [V]", "10 x i_a [A]"], "V_a [V], 10 i_a [A]")
    if zoom is not None:
        a2.legend(fontsize=8)
    save(fig, "fig8_antidrive_effort.png")

    # Figures 9 and 10: tracking.
    for name, run, label, num in (("fig9_tracking_switched.png", sw, "drive / anti-drive (switched)", 9),
                                  ("fig10_tracking_drive_only.png", do, "drive only", 10)):
        fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
        ax.plot(t, run["ref"], "k--", lw=1.2, label="reference r [rad]")
        ax.plot(t, run["x"][:, 0], lw=1.3, color="C0" if num == 9 else "C3", label=f"θ1, {label}")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("pendulum angle θ1 [rad]")
        ax.set_title(f"Figure {num} analogue: tracking with {label}\n" + subtitle, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9)
        save(fig, name)

    # Not in the paper: the two responses differ too little to see on Figures 9 and 10.
    fig, ax = plt.subplots(figsize=(9, 4.0), constrained_layout=True)
    ax.plot(t, 1e3 * (sw["x"][:, 0] - do["x"][:, 0]), lw=1.0, color="C2")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("θ1 switched - θ1 drive only [mrad]")
    ax.set_title("Effect of the anti-drive: difference of the two tracking responses\n" + subtitle, fontsize=10)
    ax.grid(alpha=0.3)
    save(fig, "fig_difference.png")
    return files


# --------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the study."""
    parser.add_argument("--out", default="out/reproduce", help="output folder (created; default out/reproduce)")
    parser.add_argument("--t-final", type=float, default=20.0, help="horizon [s] (default 20)")
    parser.add_argument("--t-reverse", type=float, default=10.0, help="time of the reversal 1 -> 0 rad [s] (default 10)")
    parser.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="print only the final summary")


def run(args) -> int:
    """Run the study; writes tables, figures and ``summary.md`` to ``args.out``."""
    from jaxsim import DEFAULT_GAINS_DESIGN, DEFAULT_GAINS_SOURCE, Params

    n_filter = DEFAULT_GAINS_DESIGN["N"]
    out = args.out
    os.makedirs(out, exist_ok=True)
    prog = Steps(6 if not args.no_figures else 5, args.quiet)
    say = (lambda *a, **k: None) if args.quiet else print
    report = []

    def emit(text=""):
        report.append(text)
        say(text)

    params = Params.default(dtype=jnp.float64)
    dtype_name = "float64"

    prog.step("linearising the three contact modes (jax.jacfwd of plant_rhs) and tuning them with pidtune")
    tr = tune_paper_modes(params)
    emit("## Table 1 analogue: gains tuned by the open pidtune (PID2Z, double real zero, filter N = 100 rad/s)")
    emit("")
    emit(write_table(os.path.join(out, "table1_gains"), TABLE1_HEADER, table1_rows(tr)))
    emit("")
    if tr.equals_default:
        emit(f"These are Gains.default() (largest relative difference {tr.max_rel_diff_default:.1e}): "
             f"{DEFAULT_GAINS_SOURCE}.")
    else:
        emit(f"These differ from Gains.default() (largest relative difference {tr.max_rel_diff_default:.3g}); "
             "the study uses the gains tuned here.")
    emit("Table 1's signs (negative drive gains) belong to the paper's sign-flipped mesh torque; its "
         "magnitudes to its unstated parameters. Modes 0 and 2 have one linearisation in the corrected model, "
         "hence one set of gains.")
    emit("")
    emit("## Table 2 analogue: requested vs achieved crossover and phase margin (measured on the tuned loops)")
    emit("")
    emit(write_table(os.path.join(out, "table2_margins"), TABLE2_HEADER, table2_rows(tr)))
    emit("")
    emit("Stability is judged from the closed-loop poles of plant + controller (integral and derivative-filter "
         "states included); the gap-mode loop V_a -> θ1 cannot see the drive (pinion angle, drive current), "
         "whose modes " + ", ".join(f"{p.real:.4g}" for p in tr.infos[1].hidden_poles)
         + " 1/s are left out of its verdict. Gain margins < 1 are the factors by which the gain may be *reduced* "
         "(the plant is open-loop unstable: pole at "
         + ", ".join(f"{p.real:.4g}" for p in tr.infos[0].open_loop_unstable_poles) + " 1/s in contact, "
         + ", ".join(f"{p.real:.4g}" for p in tr.infos[1].open_loop_unstable_poles) + " 1/s in the gap).")
    emit("")
    cap = 90.0 - math.degrees(math.atan(PAPER_TABLE2[1][0] / n_filter))
    from jaxsim import mode_plant, siso_freqresp

    p_gap = complex(siso_freqresp(mode_plant(params, 1), jnp.asarray([PAPER_TABLE2[1][0]]))[0])
    need = (-180.0 + PAPER_TABLE2[1][1] - math.degrees(np.angle(p_gap)) + 180.0) % 360.0 - 180.0
    emit("Every mode is asked for MATLAB's default 60 deg: Table 2's 75.08 and 70.71 deg are the margins pidtune "
         "achieved on the paper's plants (its text states an 80 deg target). With the simulator's filter "
         f"N = {n_filter:g} rad/s a double-zero PID can lead by at most 90 - atan(wc/N) = {cap:.4g} deg at "
         f"{PAPER_TABLE2[1][0]} rad/s, short of the {need:.4g} deg that 75.08 deg needs on this gap plant (see the last table).")
    emit("")
    g, i = tr.paper_gap_gains, tr.paper_gap_info
    pk = PAPER_TABLE1[1]
    check_rows = [["Kp [V/rad]", g.kp, pk[0], 100 * (g.kp / pk[0] - 1)], ["Ki [V/(rad s)]", g.ki, pk[1], 100 * (g.ki / pk[1] - 1)],
                  ["Kd [V s/rad]", g.kd, pk[2], 100 * (g.kd / pk[2] - 1)]]
    emit("## Check of the tuner against the paper: its own gap-mode plant")
    emit("")
    emit("Table 3's anti-drive (R_a = 4.7 ohm, L_a = 0.01 H, J_s = 6e-6 kg m^2), K1a = K2a = 0.01, m = 1 kg, "
         f"l = 0.3 m; unfiltered PID2Z at Table 2's mode-1 target ({PAPER_TABLE2[1][0]} rad/s, {PAPER_TABLE2[1][1]} deg); "
         f"achieved {i.crossover:.6g} rad/s, {i.phase_margin:.6g} deg, {'stable' if i.stable else 'UNSTABLE'}.")
    emit("")
    emit(write_table(os.path.join(out, "table1_gap_check"), ["gain", "pidtune", "paper Table 1 (mode 1)", "difference [%]"],
                     check_rows))
    emit("")
    lit_rows = []
    for k, gk, ik, err in tr.paper_targets:
        if gk is None:
            lit_rows.append([MODE_LABELS[k], PAPER_TABLE2[k][0], PAPER_TABLE2[k][1], None, None, None, None, None, err])
        else:
            lit_rows.append([MODE_LABELS[k], PAPER_TABLE2[k][0], PAPER_TABLE2[k][1], gk.kp, gk.ki, gk.kd,
                             ik.crossover, ik.phase_margin, ik.stable])
    emit("## Table 2's literal targets on this project's plants (unfiltered PID2Z, MATLAB's \"PID\" type; not simulated)")
    emit("")
    emit(write_table(os.path.join(out, "table2_paper_targets"),
                     ["mode", "wc [rad/s]", "PM [deg]", "Kp", "Ki", "Kd", "achieved wc [rad/s]", "achieved PM [deg]",
                      "stable"], lit_rows))
    emit("")

    prog.step(f"simulating switched and drive-only on the paper's reference ({args.t_final:g} s, RK4, dt = "
              f"{args.dt:g} s, {dtype_name})")
    runs = simulate_both(params, tr.gains, args.t_final, args.dt, args.t_reverse)
    for name, r in runs.items():
        if bool(np.any(r["diverged"])):
            emit(f"WARNING: the {name} run diverged")

    prog.step("computing the Table 5 analogue (MATLAB stepinfo per segment, RMSE)")
    sw_seg = segment_metrics(runs["switched"])
    do_seg = segment_metrics(runs["drive_only"])
    m_sw, m_do = runs["switched"]["metrics"], runs["drive_only"]["metrics"]
    rmse_sw, rmse_do = m_sw["rmse"], m_do["rmse"]
    emit("## Table 5 analogue: switched drive / anti-drive vs drive only")
    emit("")
    emit(f"Default preset, gains above, paper reference (1 rad, reversal to 0 rad at t = {args.t_reverse:g} s), "
         f"{args.t_final:g} s, RK4 dt = {args.dt:g} s, {dtype_name}. Step metrics per reference segment: yinit = "
         "output at the segment's first sample, yfinal = the segment's reference level, times from the segment "
         "start.")
    emit("")
    emit(write_table(os.path.join(out, "table5_metrics"), TABLE5_HEADER, table5_rows(sw_seg, do_seg, rmse_sw, rmse_do)))
    emit("")

    prog.step("energies, mode statistics")
    ms_sw, ms_do = gap_episodes(runs["switched"], args.dt), gap_episodes(runs["drive_only"], args.dt)
    ms_sw["gap_entries"] = m_sw["gap_entries"]
    ratio = m_sw["energy_a"] / m_sw["energy_d"]
    p_d, p_a = peak_powers(runs["switched"])
    peak_ratio = p_a / p_d
    energy_rows = [
        ["drive energy int |V_d i_d| dt [J] (energy_d)", m_sw["energy_d"], m_do["energy_d"]],
        ["anti-drive energy int |V_a i_a| dt [J] (energy_a)", m_sw["energy_a"], m_do["energy_a"]],
        ["anti-drive / drive energy ratio", ratio, None],
        ["anti-drive / drive peak-power ratio", peak_ratio, None],
        ["contact-mode switches (mode_switches)", m_sw["mode_switches"], m_do["mode_switches"]],
        ["gap entries (gap_entries)", m_sw["gap_entries"], m_do["gap_entries"]],
        ["time in the gap [s] (time_in_gap)", m_sw["time_in_gap"], m_do["time_in_gap"]],
        ["median gap episode [s]", ms_sw["gap_median"], ms_do["gap_median"]],
        ["longest gap episode [s]", ms_sw["gap_longest"], ms_do["gap_longest"]],
        ["longest gap episode starts at [s]", ms_sw["gap_longest_start"], ms_do["gap_longest_start"]],
        ["run ends in the gap", ms_sw["ends_in_gap"], ms_do["ends_in_gap"]],
    ]
    emit("## Effort and mode statistics")
    emit("")
    emit(write_table(os.path.join(out, "energy"), ["quantity", "drive / anti-drive (switched)", "drive only"],
                     energy_rows))
    emit("")
    emit(f"Paper (Section 3): \"the power ratio of the anti-drive to the drive is empirically calculated to be "
         f"{PAPER_POWER_RATIO}\". Measured here: energy ratio {ratio:.4g}, peak-power ratio {peak_ratio:.4g}.")
    emit("")

    pm = printed_model_check(params)
    emit("## The paper's printed equations (opt-in comparison, not simulated on the reference)")
    emit("")
    emit(write_table(os.path.join(out, "printed_model"),
                     ["model", "largest Re(eigenvalue) in contact [1/s]", "E(20 ms) / E(0), zero voltages"],
                     [["printed (paper, Section 2)", pm["printed"]["max_real_eig"], pm["printed"]["energy_ratio"]],
                      ["corrected (docs/model.md)", pm["corrected"]["max_real_eig"], pm["corrected"]["energy_ratio"]]]))
    emit("")
    emit("Both start from a 1 urad mesh deflection at rest with both motors at 0 V; E is the physical energy above "
         "the upright rest state. The printed mesh torque pushes the teeth apart, so the mesh mode grows by itself "
         "and the energy explodes, while in the corrected model it decays.")
    emit("")

    if not args.no_figures:
        prog.step("writing Figures 6-10 analogues (PNG)")
        subtitle = (f"default preset, {dtype_name}, RK4 dt = {args.dt:g} s, reversal at t = {args.t_reverse:g} s, "
                    "gains tuned by pidtune")
        make_figures(runs, out, subtitle, args.t_reverse)

    prog.step("writing the account")
    emit("## What matches the paper and what does not")
    emit("")
    for line in account_lines(params, tr, sw_seg, do_seg, rmse_sw, rmse_do, ratio, ms_sw, runs):
        emit(line)
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write("# Reproduction of the paper on the default preset\n\n" + "\n".join(report) + "\n")
    written = sorted(os.listdir(out))
    if not args.quiet:
        print(f"\nwrote {len(written)} files to {out}: {', '.join(written)}")
        print(f"done in {prog.elapsed:.1f} s")
    else:
        print(f"RMSE switched {rmse_sw:.6g} rad, drive-only {rmse_do:.6g} rad; wrote {out}")
    return 0


def account_lines(params, tr, sw_seg, do_seg, rmse_sw, rmse_do, ratio, ms_sw, runs):
    """The account of what matches the paper, with every number taken from this run."""
    g, pk = tr.paper_gap_gains, PAPER_TABLE1[1]
    worst = max(abs(g.kp / pk[0] - 1), abs(g.ki / pk[1] - 1), abs(g.kd / pk[2] - 1))
    d_rmse = rmse_do - rmse_sw
    dy = np.max(np.abs(runs["switched"]["x"][:, 0] - runs["drive_only"]["x"][:, 0]))
    better = "lower" if d_rmse > 0 else "higher"
    d_settle = do_seg[1]["settling_time"] - sw_seg[1]["settling_time"]
    p = params
    tau_a = float(p.K2a * p.V_max_a / p.R_a)
    tau_d = float(p.r1 / p.r2 * p.K2d * p.V_max_d / p.R_d)
    mgl = float(p.m * p.g * p.l)
    theta_hold = math.asin(min(1.0, tau_a / mgl))
    lines = [
        "What matches:",
        f"- The tuner. On the paper's own gap-mode plant it returns Table 1's mode-1 gains within {100 * worst:.2f} % "
        f"(Kp {g.kp:.5g}, Ki {g.ki:.5g}, Kd {g.kd:.5g} vs 5149, 6388, 1037): consistent with Table 1 coming from "
        "pidtune's unfiltered PID with a double real zero, and with Table 2's frequencies being rad/s.",
        "- The mode logic. The mesh opens (p = 1), and the anti-drive acts, only when the drive's torque reverses: "
        "at the start (the teeth rest on the positive flank, the step needs the negative one), after the reversal "
        "at t = 10 s, and at the later swings (Figures 6 and 8 analogues).",
        f"- The direction of the change: with the anti-drive the RMSE is {better} ({rmse_sw:.6g} vs {rmse_do:.6g} rad) "
        f"and the settling after the reversal is {abs(d_settle):.3g} s {'shorter' if d_settle > 0 else 'longer'} "
        f"({sw_seg[1]['settling_time']:.4g} vs {do_seg[1]['settling_time']:.4g} s).",
        "",
        "What does not match, and why:",
        f"- The size of the anti-drive's benefit. The paper reports RMSE 0.28 vs 0.3591 rad (22 % lower); here the "
        f"difference is {d_rmse:.3g} rad ({100 * d_rmse / rmse_do:.3g} %), and the two responses never differ by "
        f"more than {1e3 * dy:.3g} mrad. When the drive pushes through the gap the pinion crosses the 0.1 rad "
        f"motor-side gap in tens of milliseconds (median gap episode {1e3 * ms_sw['gap_median']:.3g} ms over "
        f"{ms_sw['gap_entries']} episodes), far faster than the pendulum moves, so the anti-drive acts only briefly "
        "on the transients. It is also weak: its stall torque K2a V_max_a / R_a = "
        f"{tau_a:.3g} N m is {100 * tau_a / tau_d:.2g} % of the drive's n K2d V_max_d / R_d = {tau_d:.3g} N m at the "
        f"pendulum shaft, and balances gravity (m g l sin theta1) only for |theta1| < {theta_hold:.3g} rad.",
    ]
    if ms_sw["gap_longest"] > 0.5:
        lines.append(
            f"- Long gap stays exist but carry no tracking error: the longest gap episode lasts "
            f"{ms_sw['gap_longest']:.3g} s from t = {ms_sw['gap_longest_start']:.4g} s"
            f"{' to the end of the run' if ms_sw['ends_in_gap'] else ''}: once the error is near zero the drive "
            "command is near zero too, the pinion floats inside the gap and the anti-drive alone holds the "
            "pendulum upright (in the drive-only run the pendulum is free there and drifts until a flank catches it).")
    lines += [
        f"- Overshoot: {sw_seg[0]['overshoot']:.4g} % / {sw_seg[1]['overshoot']:.4g} % (step / reversal) with the "
        f"anti-drive, {do_seg[0]['overshoot']:.4g} % / {do_seg[1]['overshoot']:.4g} % without, against the paper's "
        "68.7 % and 323.5 %. The paper's numbers come from its own model, whose printed mesh torque has the wrong "
        "sign (it creates energy; its drive gains are negative for that reason), with unstated mass, length, motor "
        "constants, backlash, reference levels, solver and voltage limits; it does not say which segment or which "
        "stepinfo definition it used, and a 323.5 % overshoot means a peak 3.2 times the step beyond the target. "
        "These numbers cannot be compared directly; only the direction of the change can.",
        f"- Peak time {sw_seg[0]['peak_time']:.4g} s (paper 1.037 s) and settling time "
        f"{sw_seg[0]['settling_time']:.4g} s (paper 2.199 s) are of similar size because both loops cross over near "
        "8.36 rad/s; with a different plant nothing more can be read into that.",
        f"- Energy: the anti-drive uses {ratio:.3g} times the drive's electrical energy; the paper's 'power ratio "
        "3.4' is not defined there and is not reproduced by either the energy or the peak-power ratio.",
        "- Table 2's mode-2 row (46.28 rad/s, 70.7 deg) has no counterpart: modes 0 and 2 linearise identically "
        "in the corrected model, so they are tuned alike. Table 2's literal targets on this preset are tabulated "
        "above (the gap mode at 75.08 deg needs an unfiltered derivative; mode 2's target is out of reach of a PID).",
    ]
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="reproduce_paper.py", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    check_args(parser, args)
    return run(args)


def check_args(parser: argparse.ArgumentParser, args) -> None:
    """Refuse bad --t-final, --dt, --t-reverse [s] before anything runs (usage and one line, exit 2)."""
    from jaxsim.cli import UsageError, check_horizon, check_number

    try:
        check_horizon(args.t_final, args.dt)
        check_number("--t-reverse", args.t_reverse, "s", positive=True)
        if not args.t_reverse < args.t_final:
            raise UsageError(f"--t-reverse {args.t_reverse:g} s must lie before --t-final {args.t_final:g} s "
                             "(Table 5 times the step after the reversal)")
    except UsageError as err:
        parser.error(str(err))


if __name__ == "__main__":
    # As the command line does: compiled programs kept on disk, so a rerun skips most of its
    # compile time (JAXSIM_CACHE_DIR=off: none; jaxsim._cache).
    jaxsim.enable_compilation_cache()
    sys.exit(main())
