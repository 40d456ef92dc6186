"""Identification of the backlash (and other Params fields) from measured closed-loop data.

float64 (conftest). Independent references: the true parameters of noise-free synthetic
data; the empirical spread of the estimates over noise seeds (chi-square bounds from
scipy) for the Gauss-Newton standard deviations; central finite differences of
``jaxsim.simulate`` for the forward-mode Jacobian (of the smoothed model across switches,
the default of the fit); hand-built bad data for
every error. The command line runs end to end through ``jaxsim.cli.main``.

The scenario: the paper's reference over 0.5 s at dt = 1 ms, B = 1 mm (the pinion crosses
the gap twice: at the start and when the drive torque reverses at 0.19 s). About 50 s in
all on the shared two cores (37 s of CPU), mostly compiling: the Jacobian check and the
command line reuse the compiled programs of the joint fit (same shapes and options).
"""

import argparse
import dataclasses
import functools
import json

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import jaxsim
import jaxsim.cli
from jaxsim._identify import IdentifyResult, _evaluate, identify, measured_trajectory

G = jaxsim.Gains.default()
B_TRUE = 1e-3  # m
T_FINAL = 0.5  # s
NOISE = (1e-3, 1e-2)  # rad: theta1, theta_p
P0 = jaxsim.Params.default(B=0.4e-3)  # initial guess; the default start grid around it misses B_TRUE
N_SEEDS = 16


@functools.lru_cache(maxsize=None)
def _truth(B=B_TRUE, t_final=T_FINAL):
    return jaxsim.simulate(jaxsim.Params.default(B=B), G, t_final=t_final)


def _noisy(truth, seeds, seed=0, noise=NOISE):
    rng = np.random.default_rng(seed)
    n = truth.t.shape[0]
    th1 = np.asarray(truth.x[:, 0]) + noise[0] * rng.standard_normal((seeds, n))
    thp = np.asarray(truth.x[:, 2]) + noise[1] * rng.standard_normal((seeds, n))
    return th1, thp


@functools.lru_cache(maxsize=None)
def _batch_fit() -> IdentifyResult:
    """One batched fit of B: dataset 0 noise-free, datasets 1..N_SEEDS with white noise."""
    truth = _truth()
    th1, thp = _noisy(truth, N_SEEDS, seed=3)
    th1 = np.concatenate([np.asarray(truth.x[None, :, 0]), th1])
    thp = np.concatenate([np.asarray(truth.x[None, :, 2]), thp])
    meas = measured_trajectory(truth.t, th1, thp, truth.ref)
    return identify(meas, P0, fit="B", gains=G, noise=NOISE)


# --- the measured-data container ------------------------------------------------------------

def test_measured_trajectory_fills_unmeasured_with_nan():
    t = np.arange(5) * 1e-3
    m = measured_trajectory(t, np.ones((2, 5)), 2 * np.ones((2, 5)), np.zeros(5))
    assert m.x.shape == (2, 5, 6) and m.u.shape == (2, 5, 2) and m.mode.shape == (2, 5)
    np.testing.assert_array_equal(m.x[..., 0], 1.0)
    np.testing.assert_array_equal(m.x[..., 2], 2.0)
    assert np.isnan(np.asarray(m.x[..., [1, 3, 4, 5]])).all()
    assert np.isnan(np.asarray(m.u)).all() and np.isnan(np.asarray(m.controller_state)).all()
    assert (np.asarray(m.mode) == -1).all() and not np.asarray(m.diverged).any()
    with pytest.raises(ValueError, match="shape"):
        measured_trajectory(t, np.ones(4), np.ones(4), np.zeros(5))


# --- recovery from noise-free data ----------------------------------------------------------

@pytest.mark.slow
def test_recovers_B_from_noise_free_data():
    res = _batch_fit()
    assert abs(float(res.estimates["B"][0]) / B_TRUE - 1) < 1e-9
    assert float(res.residual_rms["theta1"][0]) < 1e-10 and float(res.residual_rms["theta_p"][0]) < 1e-9
    # The multi-start: the winner's run began at one of the three best-screened starts,
    # which are the three starts of lowest loss.
    order = np.argsort(res.start_loss[0])
    assert int(res.start[0]) in order[:3]
    np.testing.assert_array_equal(np.sort(res.run_start[0]), np.sort(order[:3]))
    assert res.gap_crossings_model[0] == 2 and res.gap_crossings[0] == 2


@pytest.mark.slow
def test_recovers_B_K_C_together_from_noise_free_data():
    truth = _truth()
    meas = measured_trajectory(truth.t, truth.x[:, 0], truth.x[:, 2], truth.ref)
    p0 = jaxsim.Params.default(B=0.4e-3, K=6e5, C=800.0)
    res = identify(meas, p0, fit=("B", "K", "C"), gains=G, noise=NOISE)
    true = jaxsim.Params.default(B=B_TRUE)
    for k in ("B", "K", "C"):
        assert abs(float(res.estimates[k]) / float(getattr(true, k)) - 1) < 1e-8, k
    assert float(res.params.B) == float(res.estimates["B"]) and float(res.params.m) == float(true.m)
    assert res.condition_number < 1e4 and res.n_params == 3


# --- the Gauss-Newton standard deviation against the spread over noise seeds ---------------------

@pytest.mark.slow
def test_std_matches_spread_over_noise_seeds():
    res = _batch_fit()
    est, std = np.asarray(res.estimates["B"][1:]), np.asarray(res.std["B"][1:])
    z = (est - B_TRUE) / std
    n = z.size
    # If the standard deviations are right, sum z^2 ~ chi^2(n): bounds at 0.1 % / 99.9 %.
    lo, hi = stats.chi2.ppf([0.001, 0.999], n)
    assert lo < np.sum(z**2) < hi, np.sum(z**2) / n
    # The sample spread against the (nearly constant) predicted std: s^2 (n-1) / std^2 ~ chi^2(n-1).
    ratio2 = np.var(est, ddof=1) / np.mean(std) ** 2 * (n - 1)
    lo, hi = stats.chi2.ppf([0.001, 0.999], n - 1)
    assert lo < ratio2 < hi, np.sqrt(ratio2 / (n - 1))
    # No bias beyond the sampling error of the mean (3.3 standard errors).
    assert abs(np.mean(z)) < 3.3 / np.sqrt(n)
    assert np.ptp(std) / np.mean(std) < 0.2
    # The residual variance of the scaled residuals is ~1 with the true noise scales: it is
    # chi^2(n - p) / (n - p), of standard deviation sqrt(2 / (n - p)).
    np.testing.assert_allclose(res.sigma2[1:], 1.0, atol=4 * np.sqrt(2 / (res.n_residuals - 1)))
    assert np.all(res.converged)
    # The misfit check: residual RMS against the data's own (second-difference) noise
    # level, which knows nothing of the model: ~1 when the model fits (the MAD estimate of
    # 500 samples is good to ~5 %).
    for c in ("theta1", "theta_p"):
        np.testing.assert_allclose(res.misfit[c][1:], 1.0, atol=0.2, err_msg=c)


# --- the likelihood-ratio profile and its intervals ----------------------------------------------

def test_profile_is_the_loss_and_its_intervals_hold_their_level():
    res = _batch_fit()
    prof = res.profile["B"]
    values, delta, chi2_min = (np.asarray(prof[k]) for k in ("values", "delta_chi2", "chi2_min"))
    assert values.shape == delta.shape == (N_SEEDS + 1, 89) and np.all(np.diff(values[1:], axis=1) > 0)
    # The lowest point found is the estimate or a profile point; where a profile point
    # fitted better than the Levenberg-Marquardt end point, the estimate is that point.
    low = np.minimum(np.min(delta, axis=1), (res.chi2 - chi2_min) / res.sigma2)
    np.testing.assert_allclose(low[1:], 0.0, atol=1e-9)
    moved = np.flatnonzero(res.from_profile[1:]) + 1
    assert moved.size > 0  # the rough loss: 4 of the 16 noisy fits end above a profile point
    est_all = np.asarray(res.estimates["B"])
    for i in moved:
        assert np.min(np.abs(values[i] - est_all[i])) == 0.0 and res.chi2[i] <= chi2_min[i] * (1 + 1e-12)
    # delta_chi2 against chi2 recomputed by simulate and numpy at three profile points of seed 1,
    # and at the true B for every noisy seed.
    truth = _truth()
    th1, thp = _noisy(truth, N_SEEDS, seed=3)
    y = np.stack([th1, thp], axis=-1)
    scale = np.asarray(NOISE)
    pick = [40, 44, 52]
    b = np.concatenate([values[1, pick], [B_TRUE]])
    sim = np.asarray(jaxsim.simulate(jaxsim.Params.default(B=jnp.asarray(b)), G, t_final=T_FINAL).x[..., [0, 2]])
    chi2_pts = np.sum(((sim[:3] - y[0]) / scale) ** 2, axis=(1, 2))
    np.testing.assert_allclose((chi2_pts - chi2_min[1]) / res.sigma2[1], delta[1, pick], rtol=1e-7, atol=1e-7)
    chi2_true = np.sum(((sim[3] - y) / scale) ** 2, axis=(1, 2))
    d_true = (chi2_true - chi2_min[1:]) / res.sigma2[1:]
    # The likelihood-ratio statistic at the truth is about chi^2(1) per seed (0.1 % / 99.9 %
    # bounds of the sum; measured 6.9: conservative on data made by the fit's own model).
    lo_b, hi_b = stats.chi2.ppf([0.001, 0.999], N_SEEDS)
    assert lo_b < np.sum(np.maximum(d_true, 0.0)) < hi_b, np.sum(d_true)
    # The interval: the outermost profile points within the 95 % threshold, interpolated
    # towards the first point outside; it holds the estimate and, here, the truth as the
    # statistic says it should.
    q = 1.959963984540054**2
    lo, hi = res.interval("B", kind="profile")
    est = np.asarray(res.estimates["B"])
    for i in range(1, N_SEEDS + 1):
        inside = np.flatnonzero(delta[i] <= q)
        a, z = inside[0], inside[-1]
        assert values[i, a - 1] <= lo[i] <= values[i, a] and values[i, z] <= hi[i] <= values[i, z + 1]
        assert lo[i] < est[i] < hi[i]
    covered = (lo[1:] <= B_TRUE) & (B_TRUE <= hi[1:])
    # The interval is the hull of the grid points within the threshold, the test its exact
    # value at the truth: they may differ where the rough loss dips between grid points.
    assert np.sum(covered != (d_true <= q)) <= 1
    assert np.sum(covered) >= 13 and np.sum(d_true <= q) >= 13  # of 16 (binomial at 95 %: P(<= 12) = 0.7 %)
    # The Wald interval; and with 2 gap crossings (fewer than 10) the default interval is
    # the hull of both.
    wl, wh = res.interval("B", kind="wald")
    np.testing.assert_allclose((wh - est)[1:], 1.959963984540054 * np.asarray(res.std["B"])[1:], rtol=1e-9)
    assert np.all(res.gap_crossings == 2) and np.all(res.default_interval_kind() == "hull")
    al, ah = res.interval("B")
    np.testing.assert_array_equal(al, np.minimum(lo, wl))
    np.testing.assert_array_equal(ah, np.maximum(hi, wh))
    with pytest.raises(ValueError, match="kind"):
        res.interval("B", kind="bootstrap")
    with pytest.raises(ValueError, match="not fitted"):
        res.interval("K")
    with pytest.raises(ValueError, match="level"):
        res.interval("B", level=95)


def test_profile_interval_reads_the_threshold_and_open_ends():
    from jaxsim._identify import _profile_interval

    s = np.linspace(-4.0, 4.0, 81)
    values = 2.0 * np.exp(0.1 * s)  # log(value) = log 2 + 0.1 s
    quadratic = s**2  # a quadratic loss: the interval is s = -+ 1.96 exactly, up to the chord
    lo, hi = _profile_interval(values[None], quadratic[None], 1.96**2)
    np.testing.assert_allclose(np.log([lo[0] / 2, hi[0] / 2]) / 0.1, [-1.96, 1.96], atol=2e-3)
    # A staircase: the set's hull, whatever lies between.
    stair = np.where(np.abs(s) < 1.0, 0.0, 10.0)
    stair[np.abs(s - 2.0) < 0.05] = 1.0  # an isolated dip inside the threshold
    lo, hi = _profile_interval(values[None], stair[None], 3.84)
    assert 2.0 * np.exp(-0.1) < lo[0] < 2.0 * np.exp(-0.09) and 2.0 * np.exp(0.2) < hi[0] < 2.0 * np.exp(0.21)
    # A loss flat to the end of the grid leaves that side open; a NaN profile has no interval.
    flat = np.where(s < 0, 0.0, s**2)
    lo, hi = _profile_interval(values[None], flat[None], 3.84)
    assert lo[0] == 0.0 and np.isfinite(hi[0])
    lo, hi = _profile_interval(values[None], np.full((1, 81), np.nan), 3.84)
    assert np.isnan(lo[0]) and np.isnan(hi[0])


# --- the forward-mode Jacobian against central differences -------------------------------------

def _hold(params, theta=-0.5):
    """Hold theta [rad], tracking a +-0.05 rad sine about it: gravity keeps one flank loaded
    (the negative one for theta < 0, the positive one for theta > 0), so the contact mode
    never changes. Returns x0, controller_state0 and the reference."""
    tau2 = float(params.m * params.g * params.l * np.sin(theta))
    deflection = tau2 / float(params.Kbar)  # r3 on the positive flank, r4 on the negative one
    r3 = deflection if theta > 0 else deflection - float(params.gap)
    i_d = -tau2 / (float(params.n) * float(params.K2d))
    mode = 0 if theta > 0 else 2
    x0 = jnp.asarray([theta, 0.0, float(params.n) * theta - r3, 0.0, i_d, 0.0])
    c0 = jnp.asarray([float(params.R_d) * i_d / float(G.ki[mode]), 0.0])
    return x0, c0, jaxsim.sine(amplitude=0.05, frequency=0.5, offset=theta)


def _normal_equations_fd(params, fit, log_values, y, scale, sim_kw, h=1e-5):
    """J^T J and J^T r of the scaled residual by central differences of simulate (J: (2T, p))."""
    p = len(fit)
    pert = np.concatenate([log_values + h * np.eye(p), log_values - h * np.eye(p), log_values[None]])
    batch = dataclasses.replace(params, **{k: jnp.asarray(np.exp(pert[:, j])) for j, k in enumerate(fit)})
    x = np.asarray(jaxsim.simulate(batch, G, **sim_kw).x[..., [0, 2]])
    r = ((x - y) / scale).reshape(2 * p + 1, -1)
    jac = ((r[:p] - r[p:2 * p]) / (2 * h)).T
    hard = ((np.asarray(jaxsim.simulate(dataclasses.replace(params, **{
        k: jnp.asarray(np.exp(log_values[j])) for j, k in enumerate(fit)}), G, **{
        k: v for k, v in sim_kw.items() if k != "mode_temperature"}).x[..., [0, 2]]) - y) / scale).ravel()
    return jac.T @ jac, jac.T @ hard


def _jaxsim_normal_equations(params, fit, log_values, y, scale, sim_kw, jac, temperature=None):
    """J^T J and J^T r from identify's jitted evaluation; log_values (p,) or (M, p) [-> (M, ...)]."""
    sim_kw = dict(sim_kw)
    reference = sim_kw.pop("reference")
    sim_kw.pop("mode_temperature", None)
    dynamic = {k: sim_kw.pop(k) for k in ("x0", "controller_state0") if k in sim_kw}
    index = jnp.arange(y.shape[0])
    lv = np.atleast_2d(log_values)
    out = _evaluate(jnp.asarray(lv), params, G, reference, dynamic, jnp.asarray(y[None]),
                    jnp.asarray(np.asarray(scale)[None]), index, fit=fit,
                    static_options=tuple(sorted(sim_kw.items())), jac=jac, jac_temperature=temperature, full=False)
    jtj, jtr = np.asarray(out["JTJ"]), np.asarray(out["JTr"])
    return (jtj[0], jtr[0]) if np.ndim(log_values) == 1 else (jtj, jtr)


def test_smoothed_jacobian_matches_central_differences_of_the_smoothed_model():
    # Across switches the hard model has no useful finite difference; the smoothed loop at
    # T = 1e-2 rad is smooth, and the Jacobian identify uses is its derivative (with the
    # residual of the hard model). B, K and C at three points around the truth, in one
    # batched call with the reference identify builds from measured.ref (the program of
    # the joint fit's Levenberg-Marquardt steps).
    params = jaxsim.Params.default(B=B_TRUE)
    truth = _truth()
    sim_kw = dict(reference=jaxsim.samples(np.asarray(truth.ref)[:-1], 1e-3, dtype=jnp.float64), t_final=T_FINAL,
                  dt=1e-3, save_every=1, controller="switched")
    y = np.asarray(truth.x[:, [0, 2]])
    fit = ("B", "K", "C")
    points = np.log([[0.97e-3, 1.05e6, 480.0], [1.02e-3, 0.95e6, 520.0], [1.3e-3, 1.0e6, 500.0]])
    jtj, jtr = _jaxsim_normal_equations(params, fit, points, y, np.asarray(NOISE), sim_kw, "smoothed", 1e-2)
    for k, lv in enumerate(points):
        jtj_fd, jtr_fd = _normal_equations_fd(params, fit, lv, y, np.asarray(NOISE),
                                              dict(sim_kw, mode_temperature=1e-2), h=1e-6)
        msg = str(np.exp(lv))
        np.testing.assert_allclose(jtj[k], jtj_fd, rtol=1e-5, atol=1e-7 * np.abs(jtj_fd).max(), err_msg=msg)
        np.testing.assert_allclose(jtr[k], jtr_fd, rtol=1e-5, atol=1e-7 * np.abs(jtr_fd).max(), err_msg=msg)
    # The off-diagonal terms are not negligible: the check covers the coupling of B, K, C.
    corr = jtj[0] / np.sqrt(np.outer(np.diag(jtj[0]), np.diag(jtj[0])))
    assert np.max(np.abs(corr - np.eye(3))) > 0.1


# --- bad data: a clear ValueError before any compute ---------------------------------------------

def _good():
    truth = _truth()
    return np.asarray(truth.t), np.asarray(truth.x[:, 0]), np.asarray(truth.x[:, 2]), np.asarray(truth.ref)


@pytest.mark.parametrize("case, match", [
    ("nan_theta1", "theta1 contains NaN or inf"),
    ("inf_theta_p", "theta_p contains NaN or inf"),
    ("nan_t", "t contains NaN or inf"),
    ("nan_ref", "ref contains NaN or inf"),
    ("decreasing_t", "strictly increasing"),
    ("off_grid", "not on the simulation's step grid"),
    ("too_short", "too short"),
    ("no_crossing", "the data never crosses the backlash gap; B cannot be identified from it"),
    ("unknown_field", "unknown Params field"),
    ("duplicate_field", "more than once"),
    ("no_field", "names no field"),
    ("nonpositive_initial", "initial value of a fitted field must be finite and > 0"),
    ("bad_start", "finite and > 0"),
    ("unknown_option", "unknown simulate option"),
    ("own_option", "identify sets"),
    ("ref_mismatch", "disagrees with the given reference"),
    ("not_trajectory", "must be a jaxsim.Trajectory"),
    ("bad_noise", "noise scales must be finite and > 0"),
])
def test_bad_data_raises_a_clear_error(case, match):
    t, th1, thp, ref = _good()
    kw = dict(fit="B", gains=G)
    p0 = P0
    if case == "nan_theta1":
        th1 = th1.copy(); th1[7] = np.nan
    elif case == "inf_theta_p":
        thp = thp.copy(); thp[3] = np.inf
    elif case == "nan_t":
        t = t.copy(); t[4] = np.nan
    elif case == "nan_ref":
        ref = ref.copy(); ref[0] = np.nan
    elif case == "decreasing_t":
        t = t.copy(); t[10], t[11] = t[11], t[10]
    elif case == "off_grid":
        t = t + 0.4e-3
    elif case == "too_short":
        t, th1, thp, ref = t[:3], th1[:3], thp[:3], ref[:3]
        kw["fit"] = "B,K,C"
    elif case == "no_crossing":
        # Hold on the positive flank: the pinion never leaves it.
        x0, c0, sine = _hold(P0, theta=0.5)
        tr = jaxsim.simulate(P0, G, sine, t_final=0.3, x0=x0, controller_state0=c0)
        t, th1, thp, ref = (np.asarray(a) for a in (tr.t, tr.x[:, 0], tr.x[:, 2], tr.ref))
        assert np.all(np.asarray(tr.mode) == 0)
    elif case == "unknown_field":
        kw["fit"] = ("B", "backlash")
    elif case == "duplicate_field":
        kw["fit"] = ("B", "B")
    elif case == "no_field":
        kw["fit"] = ()
    elif case == "nonpositive_initial":
        p0 = dataclasses.replace(P0, C=jnp.asarray(0.0))
        kw["fit"] = "B,C"
    elif case == "bad_start":
        kw["starts"] = {"B": [1e-4, -1e-4]}
    elif case == "unknown_option":
        kw["dtt"] = 1e-3
    elif case == "own_option":
        kw["t_final"] = 0.5
    elif case == "ref_mismatch":
        kw["reference"] = jaxsim.paper_reference(level=0.5)
    elif case == "bad_noise":
        kw["noise"] = (1e-3, 0.0)
    meas = measured_trajectory(t, th1, thp, ref)
    if case == "not_trajectory":
        meas = {"t": t, "theta1": th1}
    with pytest.raises(ValueError, match=match):
        identify(meas, p0, **kw)


# --- the command line, end to end ---------------------------------------------------------------

@pytest.mark.slow
def test_cli_end_to_end(tmp_path, capsys):
    # `jaxsim identify` as registered in jaxsim.cli, on a run of the switched controller
    # that assumed B_hat = 0.4 mm on a 1 mm plant: the controller's parameters (B_hat
    # included) come from --gains, and the fit must not confuse B_hat with B.
    gains = dataclasses.replace(G, B_hat=jnp.asarray(0.4e-3))
    truth = jaxsim.simulate(jaxsim.Params.default(B=B_TRUE), gains, t_final=T_FINAL)
    assert not np.array_equal(np.asarray(truth.x), np.asarray(_truth().x))  # B_hat changed the run
    th1, thp = _noisy(truth, 1, seed=11)
    csv_path = tmp_path / "run.csv"
    with open(csv_path, "w") as fh:
        fh.write("# a comment line\nt [s],theta1 [rad],theta_p [rad],ref [rad]\n")
        for row in zip(np.asarray(truth.t), th1[0], thp[0], np.asarray(truth.ref)):
            fh.write(",".join(repr(float(v)) for v in row) + "\n")
    gains_path = tmp_path / "gains.json"
    gains_path.write_text(json.dumps({"gains": {k: float(v) for k, v in gains.to_flat().items()}}))
    out = tmp_path / "out"
    # B, K, C from the joint test's initial guesses: the same compiled programs as its fit.
    code = jaxsim.cli.main(["identify", str(csv_path), "--fit", "B,K,C", "--param", "B=4e-4", "--param", "K=6e5",
                            "--param", "C=800", "--gains", str(gains_path), "--out", str(out)])
    stdout = capsys.readouterr().out
    assert code == 0, stdout
    summary = json.loads((out / "identify.json").read_text())
    b, s = summary["estimates"]["B"], summary["std"]["B"]
    assert abs(b - B_TRUE) < 5 * s and s < 1e-2 * B_TRUE
    true = jaxsim.Params.default()
    for k in ("K", "C"):
        assert abs(summary["estimates"][k] / float(getattr(true, k)) - 1) < 0.2, (k, summary["estimates"][k])
    assert summary["settings"]["gains"]["B_hat"] == 0.4e-3 and summary["settings"]["controller"] == "switched"
    # The noise was estimated from the data (and refined on the residuals).
    np.testing.assert_allclose([summary["noise_rad"]["theta1"], summary["noise_rad"]["theta_p"]], NOISE, rtol=0.1)
    assert summary["noise_estimated"] and summary["gap_crossings"] == 2
    assert max(summary["misfit"].values()) < 1.3 and "warning" not in stdout
    assert (out / "identify_fit.png").stat().st_size > 10_000
    assert "B = " in stdout


def test_cli_reports_bad_csv_in_one_line(tmp_path):
    from jaxsim._cli_identify import add_arguments, read_csv, run

    bad = tmp_path / "bad.csv"
    bad.write_text("t,theta1,ref\n0,0,1\n")
    with pytest.raises(ValueError, match=r"missing column\(s\) \['theta_p'\]"):
        read_csv(str(bad))
    bad.write_text("t,theta1,theta_p,ref\n0,0,abc,1\n")
    with pytest.raises(ValueError, match="line 2: column 'theta_p' is not a number"):
        read_csv(str(bad))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(ValueError, match="--param 'Bx=1'"):
        run(parser.parse_args([str(bad), "--param", "Bx=1"]))
    with pytest.raises(ValueError, match="jacobian-temperature"):
        run(parser.parse_args([str(bad), "--jacobian-temperature", "soft"]))
    with pytest.raises(ValueError, match="cannot read"):
        read_csv(str(tmp_path / "missing.csv"))


def test_cli_usage_errors_are_one_line(tmp_path, capsys):
    import jaxsim.cli

    assert "identify" in jaxsim.cli.COMMANDS
    good = tmp_path / "run.csv"
    good.write_text("t,theta1,theta_p,ref\n0,0,0,1\n0.001,0,0,1\n")
    for argv, code, match in ((["--dt=-1e-3"], 2, "--dt must be > 0"), (["--max-iter", "-1"], 2, "--max-iter"),
                              (["--noise", "1e-3", "0"], 2, "--noise S_THETA_P must be > 0"),
                              (["--controller", "pid"], 2, "invalid choice"),
                              (["--fit", "B,Bx"], 1, "unknown Params field")):
        assert jaxsim.cli.main(["identify", str(good), "--out", str(tmp_path / "o"), *argv]) == code, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("jaxsim identify: error:") and match in err and "\n" not in err, err
