"""The compensation study (studies/compensation.py): its common random numbers, its design
rules, what each map's rows feed the simulator, and a smoke run of ``--quick`` on the k_bi
map (drive-only against itself: one compiled program, ~10 s of the file's ~20-25 s on the
shared 2-core machine) whose cell is checked against a direct ``jaxsim.evaluate`` call
built here."""

import csv
import math

import numpy as np
import pytest
from conftest import load_study

import jaxsim

STUDY = load_study("compensation")


def _by_group(lanes):
    groups = {}
    for ln in lanes:
        groups.setdefault(ln.setting.group, []).append(ln)
    return groups


def jax_leaves(tree):
    import jax

    return jax.tree_util.tree_leaves(tree)


def test_every_scheme_sees_the_baselines_inputs():
    """Common random numbers: lane for lane, every scheme of every map gets drive-only's
    parameters, disturbance, sensor seeds and controller settings (gains aside for the
    preset-gap-gains variant, whose gap-mode column alone differs)."""
    cfg = STUDY.QUICK
    maps = STUDY.build_maps(cfg)
    draws = STUDY.Draws(cfg, cfg.n_samples)
    checked = 0
    for spec in maps:
        base = list(STUDY.map_lanes(spec, cfg, "drive_only"))
        base_inputs = {group: STUDY.lane_inputs(bl, group, draws)
                       for group, bl in _by_group([ln for _, ln in base]).items()}
        for scheme in spec.schemes:
            lanes = list(STUDY.map_lanes(spec, cfg, scheme))
            assert [k for k, _ in lanes] == [k for k, _ in base]
            for group, gl in _by_group([ln for _, ln in lanes]).items():
                a, b = STUDY.lane_inputs(gl, group, draws), base_inputs[group]
                for f in jaxsim.PARAM_FIELDS:
                    assert np.array_equal(getattr(a["params"], f), getattr(b["params"], f)), (spec.name, scheme, f)
                for f in ("B_hat", "preload", "k_bi", "N"):
                    assert np.array_equal(getattr(a["gains"], f), getattr(b["gains"], f), equal_nan=True)
                modes = [0, 1, 2] if scheme != "switched_preset_gains" else [0, 2]
                for f in ("kp", "ki", "kd"):
                    assert np.array_equal(np.asarray(getattr(a["gains"], f))[:, modes],
                                          np.asarray(getattr(b["gains"], f))[:, modes])
                for part in ("disturbance", "sensor"):
                    la = [] if a[part] is None else [np.asarray(x) for x in jax_leaves(a[part])]
                    lb = [] if b[part] is None else [np.asarray(x) for x in jax_leaves(b[part])]
                    assert len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))
                checked += 1
    assert checked >= 10
    # ... and across cells: sample j has one parameter draw wherever it runs, distinct from
    # the other samples'.
    spec = maps[0]
    lanes = [ln for _, ln in STUDY.map_lanes(spec, cfg, "drive_only")]
    m = np.asarray(STUDY.lane_inputs(lanes, "paper", draws)["params"].m)
    for j in range(spec.n_samples):
        mine = m[[i for i, ln in enumerate(lanes) if ln.sample == j]]
        assert np.all(mine == mine[0])
    assert len({float(m[i]) for i, ln in enumerate(lanes) if ln.B == lanes[0].B and ln.setting == lanes[0].setting}) \
        == spec.n_samples
    # The disturbance rows get the same unit random torque per sample, scaled by the row.
    lo, hi = STUDY.Setting(dist="random", dist_level=0.1), STUDY.Setting(dist="random", dist_level=0.5)
    ln_lo, ln_hi = STUDY.Lane(lo, 1e-3, 1), STUDY.Lane(hi, 1e-3, 1)
    d = np.asarray(STUDY.lane_inputs([ln_lo, ln_hi], "paper", draws)["disturbance"].values)
    np.testing.assert_allclose(d[1], 5.0 * d[0], rtol=1e-12)
    assert 0.05 < np.std(d[0]) < 0.2  # std 0.1 N m (a 32-sine sum over 20 s: about)


def test_rules_authority_preload_k_bi_and_gap_gains():
    assert STUDY.TAU_D == pytest.approx(2.4)  # n K2d V_max_d / R_d = 10 * 0.01 * 24 / 1
    assert STUDY.TAU_A == pytest.approx(0.01 * 24 / 4.7)
    assert STUDY.MATCH == pytest.approx(47.0)
    default = jaxsim.Gains.default()
    # Preload rule: 80 % of the anti-drive's stall torque (the library default 0.04 N m at
    # the preset), capped at half the drive's stall torque.
    assert STUDY.preload_rule(STUDY.TAU_A) == pytest.approx(0.8 * STUDY.TAU_A)
    assert STUDY.preload_rule(STUDY.TAU_A) == pytest.approx(float(default.preload), rel=0.03)
    assert STUDY.preload_rule(STUDY.MATCH * STUDY.TAU_A) == pytest.approx(1.2)
    assert STUDY.preload_rule(0.5 * STUDY.TAU_D) == pytest.approx(0.4 * STUDY.TAU_D)
    # k_bi: the default puts the drive's full 24 V across the preset's 0.1 rad motor-side gap.
    p = STUDY.PRESET
    assert STUDY.K_BI_DEFAULT == pytest.approx(p["V_max_d"] / (p["B"] / p["r2"]))
    # Gap-mode gains: at the preset they are Gains.default()'s; V_max_a does not enter the
    # linear gap-mode plant, so the V route keeps them; the K route lowers them.
    preset = (float(default.kp[1]), float(default.ki[1]), float(default.kd[1]))
    np.testing.assert_allclose(STUDY.gap_gains("K", 1.0), preset, rtol=1e-6)
    assert STUDY.gap_gains("V", STUDY.MATCH) == STUDY.gap_gains("K", 1.0)
    k47 = STUDY.gap_gains("K", STUDY.MATCH)
    assert all(0 < k < v / 10 for k, v in zip(k47, preset))
    # The retuned gains really meet the design (Table 2's crossover, 60 deg) on that plant.
    params = jaxsim.Params.default(dtype=STUDY.DTYPE, **STUDY.authority_overrides("K", STUDY.MATCH))
    pid, info = jaxsim.pidtune(jaxsim.mode_plant(params, 1), 23.4867, 60.0, "PID2Z", N=100.0)
    np.testing.assert_allclose((float(pid.kp), float(pid.ki), float(pid.kd)), k47, rtol=1e-9)
    assert info.stable and abs(float(info.crossover) - 23.4867) < 0.05 and abs(float(info.phase_margin) - 60.0) < 0.5
    # Authority rows: the top row of both routes gives the anti-drive the drive's stall torque.
    auth = STUDY.build_maps(STUDY.FULL)[0]
    for block in auth.blocks:
        s = block.rows[-1][2]
        ov = STUDY.authority_overrides(s.route, s.scale)
        k2a = ov.get("K2a", p["K2a"])
        v = ov.get("V_max_a", p["V_max_a"])
        assert k2a * v / p["R_a"] == pytest.approx(STUDY.TAU_D)
        assert block.rows[0][2].scale == 1.0


def test_references_have_no_jump_at_t_final():
    """A jump on the last sample would make that sample's level the last segment's target,
    and every run 'not settled' (the square wave of period 10 s reverses at t = 20 s)."""
    sq = STUDY.reference_of("square")
    assert jaxsim.reference_segments(sq, STUDY.T_FINAL) == (0.0, 5.0, 10.0, 15.0)
    assert np.asarray(sq.values).tolist() == [1.0, 0.0, 1.0, 0.0]
    assert STUDY.settling_keys("square") == ("seg1_settling_time", "seg2_settling_time", "seg3_settling_time")
    assert STUDY.settling_keys("paper") == ("seg1_settling_time",)
    assert STUDY.settling_keys("sine") == ()


def test_lane_inputs_carry_each_rows_setting():
    """What each map's rows put into the controller and the load, lane by lane."""
    cfg = STUDY.QUICK
    draws = STUDY.Draws(cfg, cfg.n_samples)
    maps = {m.name: m for m in STUDY.build_maps(cfg)}
    tau_a_rule = 0.8 * 0.01 * 24 / 4.7

    def inputs(name, group="paper"):
        lanes = [ln for _, ln in STUDY.map_lanes(maps[name], cfg, "drive_only") if ln.setting.group == group]
        return lanes, STUDY.lane_inputs(lanes, group, draws)

    lanes, inp = inputs("k_bi")
    np.testing.assert_array_equal(np.asarray(inp["gains"].k_bi), [ln.setting.k_bi for ln in lanes])
    assert {ln.setting.k_bi for ln in lanes} == {60.0, 960.0}
    np.testing.assert_allclose(np.asarray(inp["gains"].preload), tau_a_rule)
    np.testing.assert_array_equal(np.asarray(inp["gains"].B_hat), [ln.B for ln in lanes])
    lanes, inp = inputs("mismatch")
    np.testing.assert_allclose(np.asarray(inp["gains"].B_hat), [ln.setting.b_hat_ratio * ln.B for ln in lanes])
    assert {ln.setting.b_hat_ratio for ln in lanes} == {0.5, 2.0}
    k2a = np.asarray(inp["params"].K2a)
    strong = np.array([ln.setting.scale > 1 for ln in lanes])
    assert np.all((k2a[strong] > 0.4) & (k2a[strong] < 0.52)) and np.all(k2a[~strong] < 0.0111)
    np.testing.assert_allclose(np.asarray(inp["params"].K1a), k2a)  # one motor: K1a = K2a
    lanes, inp = inputs("preload_level")
    np.testing.assert_allclose(np.asarray(inp["gains"].preload), [ln.setting.preload for ln in lanes])
    lanes, inp = inputs("authority")
    pre = np.asarray(inp["gains"].preload)
    for ln, p in zip(lanes, pre):
        assert p == pytest.approx(STUDY.preload_rule(ln.setting.tau_a))
    lanes, inp = inputs("disturbance")
    d = np.asarray(inp["disturbance"].values)
    k5 = int(round(5.0 / STUDY.DT))
    for ln, row in zip(lanes, d):
        if ln.setting.dist == "step":
            assert np.all(row[:k5] == 0) and np.all(row[k5:] == ln.setting.dist_level)
        else:
            assert ln.setting.dist == "none" and np.all(row == 0)
    lanes, inp = inputs("sensor", "sensor")
    s = inp["sensor"]
    np.testing.assert_array_equal(np.asarray(s.noise_theta1), [ln.setting.noise for ln in lanes])
    np.testing.assert_array_equal(np.asarray(s.counts_theta_p), [float(ln.setting.counts) for ln in lanes])
    np.testing.assert_array_equal(np.asarray(s.seed), draws.sensor_seeds[[ln.sample for ln in lanes]])
    assert inp["disturbance"] is None


def _direct(cfg, row_value, B, samples, controller, pad_to):
    """Independent inputs of one k_bi-map cell (preset authority, no disturbance, perfect
    sensor): preset x the samples' factors, Gains.default() with k_bi, B_hat = B. Padded to
    the study's batch size (so the compiled program is reused), evaluated directly."""
    draws = STUDY.Draws(cfg, cfg.n_samples)
    lanes = list(samples) * math.ceil(pad_to / len(samples))
    lanes = lanes[:pad_to]
    base = jaxsim.Params.default(dtype=STUDY.DTYPE).to_dict()
    vals = {k: np.array([base[k] * draws.factors[k][j] if k in draws.factors else base[k] for j in lanes])
            for k in base}
    vals["B"] = np.full(len(lanes), B)
    params = jaxsim.Params.default(dtype=STUDY.DTYPE, **vals)
    g = jaxsim.Gains.default(STUDY.DTYPE)
    n = len(lanes)
    gains = jaxsim.Gains.from_arrays(np.tile(np.asarray(g.kp), (n, 1)), np.tile(np.asarray(g.ki), (n, 1)),
                                     np.tile(np.asarray(g.kd), (n, 1)), 100.0, dtype=STUDY.DTYPE,
                                     B_hat=np.full(n, B), preload=np.full(n, 0.8 * 0.01 * 24 / 4.7),
                                     k_bi=np.full(n, row_value))
    out = jaxsim.evaluate(params, gains, jaxsim.paper_reference(dtype=STUDY.DTYPE),
                          metrics=["rmse", "energy_d", "energy_a", "failed", "lost", "diverged", "gap_entries",
                                   "time_in_gap", "seg1_settling_time"],
                          controller=controller,
                          disturbance=jaxsim.samples(np.zeros((n, STUDY.N_STEPS)), 1e-3, dtype=STUDY.DTYPE),
                          t_final=20.0, dt=1e-3)
    k = len(samples)
    return {m: np.asarray(v)[:k] for m, v in out.items()}


@pytest.mark.slow
def test_quick_run_matches_direct_evaluate(tmp_path):
    """One compiled program: the k_bi map's drive-only baseline, and drive-only again as
    the compared scheme (built and run separately: every ratio must be exactly 1). One
    cell is recomputed here from scratch with jaxsim.evaluate."""
    out = tmp_path / "comp"
    assert STUDY.main(["--quick", "--maps", "k_bi", "--schemes", "drive_only", "--out", str(out), "--quiet"]) == 0
    cells = STUDY.read_csv(out / "k_bi.csv")
    cfg = STUDY.QUICK
    spec = next(m for m in STUDY.build_maps(cfg) if m.name == "k_bi")
    expected = {(b.label, r[0], float(x)) for b in spec.blocks for r in b.rows for x in cfg.b_mm}
    assert {(c["block"], c["row"], c["B_mm"]) for c in cells} == expected and len(cells) == len(expected)
    n_lanes = len(spec.blocks[0].rows) * len(cfg.b_mm) * spec.n_samples
    for c in cells:
        assert c["scheme"] == "drive_only" and c["n"] == cfg.n_samples
        assert c["rmse_ratio"] == 1.0 and c["energy_ratio"] == 1.0 and c["settling_ratio"] == 1.0
        assert c["rmse_scheme"] == c["rmse_drive_only"] > 0 and c["rmse_wins"] == 0.0
        assert c["p_fail_scheme"] == c["p_fail_drive_only"] == 0.0
        if c["B_mm"] == 0.0:
            assert c["backlash_penalty"] == 1.0 and c["rmse_drive_only_B0"] == c["rmse_drive_only"]
        else:
            # Backlash costs drive-only a little RMSE, and more with more backlash.
            assert 1.0 < c["backlash_penalty"] < 1.01
    by = {(c["row"], c["B_mm"]): c for c in cells}
    row = spec.blocks[0].rows[-1][0]
    assert by[(row, 2.0)]["backlash_penalty"] > by[(row, 0.1)]["backlash_penalty"]
    # One cell recomputed from scratch (padded to the study's batch: the same program); the
    # CSV keeps 10 significant digits.
    cell = by[(row, 2.0)]
    mine = _direct(cfg, spec.blocks[0].rows[-1][1], 2e-3, range(cfg.n_samples), "drive_only", n_lanes)
    np.testing.assert_allclose(cell["rmse_drive_only"], np.mean(mine["rmse"]), rtol=1e-9)
    np.testing.assert_allclose(cell["energy_drive_only"], np.mean(mine["energy_d"] + mine["energy_a"]), rtol=1e-9)
    np.testing.assert_allclose(cell["settling_drive_only"], np.mean(mine["seg1_settling_time"]), rtol=1e-9)
    np.testing.assert_allclose(cell["gap_entries_drive_only"], np.mean(mine["gap_entries"]), rtol=1e-9)
    np.testing.assert_allclose(cell["time_in_gap_drive_only"], np.mean(mine["time_in_gap"]), rtol=1e-9)
    assert cell["p_fail_drive_only"] == np.mean(mine["failed"]) and cell["gap_entries_drive_only"] > 0
    # ... and the draws differ: the samples' RMSE are not all the same.
    assert np.ptp(mine["rmse"]) > 0
    summary = (out / "summary.md").read_text()
    assert "QUICK RUN" in summary
    rows = [ln for ln in summary.splitlines() if ln.startswith("| k_bi | preset (the anti-drive is not used) | ")]
    self_check = [r for r in rows if "| drive-only (self-check) |" in r]
    assert len(self_check) == 1 and "| 0 / 6 | nowhere |" in self_check[0]
    penalty = [r for r in rows if r.count("|") == 6]  # what backlash costs drive-only: 5 columns
    assert len(penalty) == 1 and penalty[0].split("|")[3].strip() == f"{max(c['backlash_penalty'] for c in cells):.4f}"
    for name in ("k_bi.png", "tradeoff.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "float64" in (out / "run_info.md").read_text()
    with open(out / "k_bi.csv", newline="") as f:
        assert next(csv.reader(f)) == list(STUDY.CSV_COLUMNS)
