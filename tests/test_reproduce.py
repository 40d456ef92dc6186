"""The reproduction study (``python studies/reproduce_paper.py``, the README's main command):
it runs as a script, writes its tables and figures, and its Table 5 numbers agree with
python-control's step_info."""

import csv
import os
import subprocess
import sys

import control
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT, load_study

from jaxsim import Gains, Params, segment_stepinfo

STUDY = load_study("reproduce_paper")

FIGURES = ("fig6_mode_selection.png", "fig7_drive_effort.png", "fig8_antidrive_effort.png",
           "fig9_tracking_switched.png", "fig10_tracking_drive_only.png")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    proc = subprocess.run([sys.executable, str(ROOT / "studies" / "reproduce_paper.py"), "--out", str(out), "--quiet"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def runs():
    params = Params.default(dtype=jnp.float64)
    return STUDY.simulate_both(params, Gains.default(dtype=jnp.float64), 20.0, 1e-3, 10.0)


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.mark.slow
def test_study_writes_tables_and_figures(study):
    for name in FIGURES:
        path = os.path.join(study, name)
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
        assert 10_000 < os.path.getsize(path) < 300_000
    for stem in ("table1_gains", "table2_margins", "table5_metrics", "energy", "table1_gap_check"):
        assert os.path.exists(os.path.join(study, stem + ".md"))
        assert os.path.exists(os.path.join(study, stem + ".csv"))
    summary = open(os.path.join(study, "summary.md")).read()
    assert "These are Gains.default()" in summary
    assert "What does not match" in summary


@pytest.mark.slow
def test_study_gains_are_the_tuned_default(study):
    rows = _read_csv(os.path.join(study, "table1_gains.csv"))[1:]
    ref = Gains.default(dtype=jnp.float64)
    for k, row in enumerate(rows):
        np.testing.assert_allclose([float(row[1]), float(row[2]), float(row[3])],
                                   [float(ref.kp[k]), float(ref.ki[k]), float(ref.kd[k])], rtol=1e-8)
    rows = _read_csv(os.path.join(study, "table2_margins.csv"))[1:]
    for row in rows:
        assert float(row[2]) == pytest.approx(float(row[1]), rel=1e-8)  # achieved = requested crossover
        assert float(row[4]) == pytest.approx(float(row[3]), abs=1e-6)  # achieved = requested PM
        assert row[8] == "yes"


@pytest.mark.slow
def test_table5_matches_segment_metrics_and_rmse(study, runs):
    rows = _read_csv(os.path.join(study, "table5_metrics.csv"))
    header, rows = rows[0], rows[1:]
    assert header[3].startswith("drive / anti-drive") and header[4] == "drive only"
    sw = STUDY.segment_metrics(runs["switched"])
    do = STUDY.segment_metrics(runs["drive_only"])
    names = {"peak time [s]": "peak_time", "overshoot [%]": "overshoot", "settling time [s]": "settling_time"}
    seen = 0
    for row in rows:
        if row[0] in names:
            s = 0 if row[1].startswith("0-10") else 1
            assert float(row[3]) == pytest.approx(sw[s][names[row[0]]], rel=1e-8)
            assert float(row[4]) == pytest.approx(do[s][names[row[0]]], rel=1e-8)
            seen += 1
        if row[0] == "RMSE [rad]":
            for col, name in ((3, "switched"), (4, "drive_only")):
                r = runs[name]
                want = np.sqrt(np.mean((r["x"][:, 0] - r["ref"]) ** 2))
                assert float(row[col]) == pytest.approx(want, rel=1e-9)
            assert row[5] == "0.28" and row[6] == "0.3591"
            seen += 1
    assert seen == 7


def test_segment_metrics_agree_with_python_control(runs):
    """Per-segment MATLAB metrics vs python-control step_info on the segment normalised to
    a 0 -> 1 step (python-control has no yinit): overshoot exactly, times within samples."""
    for name in ("switched", "drive_only"):
        r = runs[name]
        mine = STUDY.segment_metrics(r)  # jaxsim.summarize's seg0_* and seg1_*
        t, y = r["t"], r["x"][:, 0]
        k = int(np.searchsorted(t, 10.0 - 1e-9))
        for s, (lo, hi, yfinal) in enumerate(((0, k, 1.0), (k, t.size, 0.0))):
            yinit = y[lo]
            ynorm = (y[lo:hi] - yinit) / (yfinal - yinit)
            ref = control.step_info(ynorm, T=t[lo:hi] - t[lo], yfinal=1.0)
            assert mine[s]["overshoot"] == pytest.approx(ref["Overshoot"], rel=1e-9)
            assert mine[s]["peak_time"] == pytest.approx(ref["PeakTime"], abs=1e-12)
            # python-control reports sample times, MATLAB interpolates: within one step
            assert abs(mine[s]["settling_time"] - ref["SettlingTime"]) <= 1e-3 + 1e-12
            assert abs(mine[s]["rise_time"] - ref["RiseTime"]) <= 2e-3 + 1e-12
        # and the project's masked, jittable segment_stepinfo gives the same numbers
        seg = segment_stepinfo(t, y, r["ref"], (0.0, 10.0))
        for s in range(2):
            for key in ("overshoot", "peak_time", "settling_time", "rise_time"):
                assert float(getattr(seg, key)[s]) == pytest.approx(mine[s][key], rel=1e-9, abs=1e-12)


def test_energies_independent_trapezoid(runs):
    r = runs["switched"]
    e = r["metrics"]
    t = r["t"]
    p_d = np.abs(r["u"][:, 0] * r["x"][:, 4])
    p_a = np.abs(r["u"][:, 1] * r["x"][:, 5])
    trap = lambda f: float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(t)))
    assert e["energy_d"] == pytest.approx(trap(p_d), rel=1e-10)
    assert e["energy_a"] == pytest.approx(trap(p_a), rel=1e-10)
    assert e["energy_a"] > 0 and runs["drive_only"]["metrics"]["energy_a"] == 0.0


def test_markdown_table_escapes_pipes():
    from _report import markdown_table

    md = markdown_table(["a", "b"], [["|x|", 1.23456789]])
    assert md.splitlines()[2] == "| \\|x\\| | 1.23457 |"


def test_printed_equations_create_energy():
    """The paper's printed mesh-torque sign makes the mesh mode grow at
    s = (Cbar a + sqrt((Cbar a)^2 + 4 Kbar a)) / 2, a = n/(m l^2 + J_B) + 1/(n J_p)
    (the r3 subsystem on its own), and the passive energy grows; the corrected model's decays."""
    p = Params.default(dtype=jnp.float64)
    out = STUDY.printed_model_check(p)
    a = float(p.n / (p.m * p.l ** 2 + p.J_B) + 1 / (p.n * p.J_p))
    ca, ka = float(p.Cbar) * a, float(p.Kbar) * a
    s = 0.5 * (ca + np.sqrt(ca ** 2 + 4 * ka))
    assert out["printed"]["max_real_eig"] == pytest.approx(s, rel=0.02)
    assert out["printed"]["energy_ratio"] > 1e3
    # corrected: only the gravity pole is unstable: I s^2 + c s - m g l = 0 with the geared
    # rigid inertia I = I1 + n^2 J_p and the motors' back-EMF braking c (inductance neglected);
    # and the passive energy decays
    inertia = float(p.I1 + p.n ** 2 * p.J_p)
    c = float(p.n ** 2 * p.K1d * p.K2d / p.R_d + p.K1a * p.K2a / p.R_a)
    mgl = float(p.m * p.g * p.l)
    s_g = (-c + np.sqrt(c ** 2 + 4 * inertia * mgl)) / (2 * inertia)
    assert out["corrected"]["max_real_eig"] == pytest.approx(s_g, rel=0.01)
    assert 0 < out["corrected"]["energy_ratio"] < 1


@pytest.mark.parametrize("argv, match", [
    (["--dt", "0"], "--dt must be > 0 [s], got 0.0"),
    (["--t-final", "1.0005"], "is not a whole number of steps"),
    (["--t-reverse", "25"], "--t-reverse 25 s must lie before --t-final 20 s"),
])
def test_bad_options_are_refused_before_anything_runs(argv, match, capsys, monkeypatch):
    """--dt 0 ran a step, then printed a 22-line traceback."""
    monkeypatch.setattr(STUDY, "run", lambda args: pytest.fail("the study ran"))
    with pytest.raises(SystemExit) as info:
        STUDY.main([*argv, "--out", "unused"])
    assert info.value.code == 2 and match in capsys.readouterr().err
