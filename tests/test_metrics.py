"""Tests of jaxsim._metrics against MATLAB's documented numbers and python-control.

MATLAB golden values are the MATLAB documentation examples quoted in
shared/guide/METRICS_AND_TUNING.md; python-control values come from calling
``control.step_info`` on the very same arrays.

Compilation dominates the run time, so the tests share a few jitted functions, call
them with a few array shapes and always the same keyword signature, and batch the
python-control cases into one vmapped call.
"""

import jax

jax.config.update("jax_enable_x64", True)

import control  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.signal as signal  # noqa: E402

from jaxsim._metrics import (  # noqa: E402
    StepInfo,
    control_energy,
    count_switches,
    effort,
    rmse_arrays,
    segment_starts_from_ref,
    segment_stepinfo,
    stepinfo,
    stepinfo_python_control,
)

stepinfo_jit = jax.jit(stepinfo)
segment_jit = jax.jit(segment_stepinfo, static_argnums=3)

SYS1 = ([1.0, 5.0, 5.0], [1.0, 1.65, 5.0, 6.5, 2.0])  # MATLAB stepinfo doc example
SYS2 = ([8.0, 18.0, 32.0], [1.0, 6.0, 14.0, 24.0])  # MATLAB "obtain system characteristics"
N_FINE = 40001

# MATLAB's printed values (4 decimals). Peak, PeakTime, SettlingMax and the Overshoot
# depend on MATLAB's own sample grid; see test_matlab_grid_reproduces_printed_values_sys1.
GOLD1 = dict(
    rise_time=3.8456, settling_time=27.9762, transient_time=27.9762, settling_min=2.0689,
    settling_max=2.6873, overshoot=7.4915, undershoot=0.0, peak=2.6873, peak_time=8.0530,
)
GOLD2 = dict(
    rise_time=0.2087, settling_time=3.4972, transient_time=3.4972, settling_min=1.1956,
    settling_max=1.6871, overshoot=26.5302, undershoot=0.0, peak=1.6871, peak_time=0.5987,
)


def dcgain(sys):
    num, den = sys
    return num[-1] / den[-1]


def step_response(sys, t):
    _, y = signal.step(sys, T=t)
    return y


def assert_rel(actual, expected, rtol, atol=1e-12, name=""):
    actual = float(actual)
    assert abs(actual - expected) <= rtol * abs(expected) + atol, f"{name}: {actual} vs {expected}"


def as_floats(info):
    return {k: float(v) for k, v in info._asdict().items()}


def si(t, y, yinit=0.0, yfinal=None):
    """stepinfo_jit with one keyword signature (yfinal defaulting to the last sample)."""
    yfinal = float(np.asarray(y)[-1]) if yfinal is None else yfinal
    return stepinfo_jit(t, y, yinit=yinit, yfinal=yfinal, settling_threshold=0.02)


# --------------------------------------------------------------------------------------
# MATLAB golden values
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fine1():
    t = np.linspace(0.0, 150.0, N_FINE)
    return t, step_response(SYS1, t)


@pytest.fixture(scope="module")
def fine2():
    t = np.linspace(0.0, 15.0, N_FINE)
    return t, step_response(SYS2, t)


def test_matlab_golden_sys1_fine_grid(fine1):
    t, y = fine1
    s = as_floats(si(t, y, yfinal=dcgain(SYS1)))
    for k in ("rise_time", "settling_time", "transient_time", "settling_min", "settling_max", "peak"):
        assert_rel(s[k], GOLD1[k], 1e-3, name=k)
    assert s["undershoot"] == 0.0
    # MATLAB's grid misses the top of the peak by 5e-4, which moves its Overshoot
    # (7.4915 = 100 (2.6873 / 2.5 - 1)) and PeakTime by more than 1e-3; on a fine grid
    # they are 7.513 and 8.084 (values of this test, not of MATLAB). The grid effect itself
    # is reproduced in the next test.
    assert_rel(s["overshoot"], 100 * (s["peak"] / 2.5 - 1), 1e-12)
    assert_rel(s["overshoot"], 7.513, 1e-3, name="overshoot")
    assert_rel(s["peak_time"], 8.084, 1e-3, name="peak_time")


def test_matlab_grid_reproduces_printed_values_sys1():
    # A uniform grid with dt = 8.0530 / 92 (~0.0875 s), found by scanning dt = 8.0530 / k
    # so that a sample falls on the printed PeakTime (presumably close to MATLAB's
    # automatic step for this system), reproduces all nine printed values to the 4th
    # decimal. RiseTime and SettlingTime on this coarse grid differ from their
    # fine-grid values by 2e-3 and 4e-3, so matching them pins down MATLAB's linear
    # interpolation of the rise crossings and of the last exit from the settling band.
    t = np.arange(0.0, 60.0, 8.0530 / 92)
    s = as_floats(si(t, step_response(SYS1, t), yfinal=dcgain(SYS1)))
    for k, v in GOLD1.items():
        assert abs(s[k] - v) <= 6e-5 * max(1.0, abs(v)), f"{k}: {s[k]} vs {v}"


def test_matlab_golden_sys2_fine_grid(fine2):
    t, y = fine2
    s = as_floats(si(t, y, yfinal=dcgain(SYS2)))
    for k in ("rise_time", "settling_time", "transient_time", "settling_min", "settling_max", "peak"):
        assert_rel(s[k], GOLD2[k], 1e-3, name=k)
    assert s["undershoot"] == 0.0
    # Fine-grid peak values from the guide (MATLAB's grid gives 0.5987 and 26.5302).
    assert_rel(s["peak_time"], 0.6079, 1e-3, name="peak_time")
    assert_rel(s["overshoot"], 26.5435, 1e-4, name="overshoot")
    s05 = stepinfo_jit(t, y, yinit=0.0, yfinal=dcgain(SYS2), settling_threshold=0.005)
    assert_rel(s05.settling_time, 4.8896, 1e-3, name="settling_time ST=0.005")


def test_matlab_discrete_example_without_interpolation():
    # MATLAB's MIMO example: sys = ss(A, B, C, D, 0.2), channel S(2,1) (output 2, input
    # 1). For a discrete-time (staircase) response MATLAB reports sample times; that is
    # interpolate=False. Interpolating would give RiseTime 0.4108, SettlingTime 2.839.
    a = np.array([[0.68, -0.34], [0.34, 0.68]])
    b = np.array([[0.18, -0.05], [0.04, 0.11]])
    c = np.array([[0.0, -1.53], [-1.12, -1.10]])
    d = np.array([[0.0, 0.0], [0.06, -0.37]])
    x, ys = np.zeros(2), []
    for _ in range(200):
        ys.append(c[1] @ x + d[1, 0])
        x = a @ x + b[:, 0]
    t = 0.2 * np.arange(200)
    yfinal = (c @ np.linalg.solve(np.eye(2) - a, b) + d)[1, 0]  # DC gain, as for a system
    f = jax.jit(stepinfo, static_argnames="interpolate")
    s = as_floats(f(t, np.array(ys), yfinal=yfinal, interpolate=False))
    gold = dict(rise_time=0.4, transient_time=2.8, settling_time=3.0, settling_min=-0.6724,
                settling_max=-0.5188, overshoot=24.6476, undershoot=11.1224, peak=0.6724)
    for k, v in gold.items():
        assert abs(s[k] - v) <= 6e-5 * max(1.0, abs(v)), f"{k}: {s[k]} vs {v}"


@pytest.mark.parametrize("which", [1, 2])
def test_dc_gain_and_last_sample_agree_on_long_horizon(which, fine1, fine2):
    # MATLAB uses the DC gain for a system and the last sample for data. SYS1's slowest
    # mode (-0.078 +- 2.07j) leaves |y[-1] - dcgain| ~ 1e-6 at 150 s, which moves the
    # band exits (where the response is flat) by ~1e-6 relative.
    t, y = fine1 if which == 1 else fine2
    sys = SYS1 if which == 1 else SYS2
    assert abs(y[-1] - dcgain(sys)) < 1e-5
    a = as_floats(si(t, y, yfinal=dcgain(sys)))
    b = as_floats(stepinfo_jit(t, y, settling_threshold=0.02))  # the default yfinal path
    for k in a:
        assert_rel(b[k], a[k], 1e-5, atol=1e-9, name=k)


@pytest.mark.parametrize(
    "sys", [([1.0], [1.0, 0.8, 1.0]), ([-1.0, 1.0], [1.0, 1.0, 1.0]), ([1.0], [1.0, 2.0, 1.0])]
)
def test_stepinfo_agrees_with_control_where_definitions_coincide(sys):
    # Start from 0, yfinal = last sample, fine grid: MATLAB's and python-control's
    # definitions coincide up to interpolation, i.e. to a sample in time. (SettlingMin/Max
    # agree because none of these responses is clamped: see the clamping test.)
    t = np.linspace(0.0, 40.0, N_FINE)
    y = step_response(sys, t)
    dt = t[1] - t[0]
    ours = stepinfo_jit(t, y, settling_threshold=0.02)
    theirs = control.step_info(y, T=t)
    assert abs(float(ours.rise_time) - theirs["RiseTime"]) <= 2 * dt
    assert abs(float(ours.settling_time) - theirs["SettlingTime"]) <= dt
    for k in ("settling_min", "settling_max", "overshoot", "undershoot", "peak", "peak_time"):
        assert float(getattr(ours, k)) == pytest.approx(theirs[PC_FIELDS[k]], rel=1e-9, abs=1e-12)


# --------------------------------------------------------------------------------------
# python-control
# --------------------------------------------------------------------------------------

PC_FIELDS = {
    "rise_time": "RiseTime", "settling_time": "SettlingTime", "settling_min": "SettlingMin",
    "settling_max": "SettlingMax", "overshoot": "Overshoot", "undershoot": "Undershoot",
    "peak": "Peak", "peak_time": "PeakTime",
}


def assert_matches_control(ours, theirs, rtol=1e-12, label=""):
    for k, kc in PC_FIELDS.items():
        a, b = float(getattr(ours, k)), float(theirs[kc])
        if np.isnan(b):
            assert np.isnan(a), f"{label} {k}: {a} vs NaN"
        else:
            assert abs(a - b) <= rtol * max(1.0, abs(b)), f"{label} {k}: {a} vs {b}"
    assert np.isnan(float(ours.transient_time))


def test_python_control_doc_example():
    sys = control.tf([-1, 1], [1, 1, 1])
    theirs = control.step_info(sys)
    resp = control.step_response(sys)
    ours = jax.jit(stepinfo_python_control)(resp.time, resp.outputs, yfinal=float(sys.dcgain()))
    assert_matches_control(ours, theirs)
    # The values printed in python-control's docstring (4 significant digits).
    doc = dict(rise_time=1.256, settling_time=9.071, overshoot=20.85, undershoot=27.88,
               peak=1.208, peak_time=4.187, settling_min=0.9011, settling_max=1.208)
    for k, v in doc.items():
        assert_rel(getattr(ours, k), v, 6e-4, name=k)


# One grid for the python-control cases, the transformation tests and each half of the
# two-segment data, so they share compilations.
T_SMALL = np.linspace(0.0, 20.0, 1000, endpoint=False)
T_PC = T_SMALL
# Stable systems with overshoot, undershoot (non-minimum phase), a monotone rise, a
# negative DC gain.
PC_SYSTEMS = [
    ([1.0], [1.0, 2.0, 1.0]),
    ([2.0, 1.0], [1.0, 0.6, 1.0]),
    ([-2.0, 3.0], [1.0, 1.5, 2.0, 1.0]),
    ([-1.5], [1.0, 0.5, 1.0]),
    ([0.5, -1.0, 4.0], [1.0, 2.0, 3.0, 2.0]),
]


@pytest.fixture(scope="module")
def pc_cases():
    """All python-control comparisons in one vmapped call.

    Each case: (label, y, control.step_info kwargs). yfinal = 0 is python-control's "not
    given", so one batched signature covers both the given and the default yfinal.
    """
    cases = []
    for n, sys in enumerate(PC_SYSTEMS):
        y = step_response(sys, T_PC)
        cases.append((f"sys{n}", y, {}))
        thresholds = {"SettlingTimeThreshold": 0.05, "RiseTimeLimits": (0.05, 0.95)}
        cases.append((f"sys{n}-thresholds", y, thresholds))
        cases.append((f"sys{n}-dcgain", y, {"yfinal": dcgain(sys)}))
    # Monotone and still 5 % short of the given yfinal at the end: clamped SettlingMax.
    cases.append(("clamped", 1.0 - np.exp(-0.15 * T_PC), {"yfinal": 1.0}))
    # Reaches half of yfinal only: python-control raises, we return NaN rise time.
    cases.append(("never-rises", 0.5 * (1.0 - np.exp(-T_PC)), {"yfinal": 1.0}))
    ys = np.stack([c[1] for c in cases])
    yf = np.array([c[2].get("yfinal", 0.0) for c in cases])
    st = np.array([c[2].get("SettlingTimeThreshold", 0.02) for c in cases])
    lo = np.array([c[2].get("RiseTimeLimits", (0.1, 0.9))[0] for c in cases])
    hi = np.array([c[2].get("RiseTimeLimits", (0.1, 0.9))[1] for c in cases])

    def one(y, yf, st, lo, hi):
        return stepinfo_python_control(T_PC, y, yfinal=yf, settling_threshold=st, rise_limits=(lo, hi))

    ours = jax.jit(jax.vmap(one))(ys, yf, st, lo, hi)
    pick = lambda b: jax.tree_util.tree_map(lambda x: x[b], ours)  # noqa: E731
    return {c[0]: (c[1], c[2], pick(b)) for b, c in enumerate(cases)}


def test_python_control_data_matches_exactly(pc_cases):
    checked = 0
    for label, (y, kwargs, ours) in pc_cases.items():
        if label == "never-rises":
            continue
        assert_matches_control(ours, control.step_info(y, T=T_PC, **kwargs), label=label)
        checked += 1
    assert checked == 3 * len(PC_SYSTEMS) + 1


def test_python_control_yfinal_zero_means_not_given(pc_cases):
    y, _, ours = pc_cases["sys1"]  # computed with yfinal = 0
    assert_matches_control(ours, control.step_info(y, T=T_PC))
    assert_matches_control(ours, control.step_info(y, T=T_PC, yfinal=0.0))


def test_python_control_clamps_settling_min_max(pc_cases):
    # python-control clamps SettlingMax up to yfinal; MATLAB's definition reports the
    # largest sample after the rise.
    y, _, pc = pc_cases["clamped"]
    assert float(pc.settling_max) == 1.0
    ml = si(T_PC, y, yfinal=1.0)
    assert float(ml.settling_max) == pytest.approx(y[-1], rel=1e-15)
    assert float(ml.settling_min) == float(pc.settling_min)
    assert np.isnan(float(pc.settling_time)) and np.isnan(float(ml.settling_time))


def test_python_control_never_rises_gives_nan(pc_cases):
    y, _, pc = pc_cases["never-rises"]
    assert np.isnan(float(pc.rise_time)) and np.isnan(float(pc.settling_max))
    with pytest.raises(IndexError):  # python-control's own behaviour
        control.step_info(y, T=T_PC, yfinal=1.0)


# --------------------------------------------------------------------------------------
# Definitions on small hand-made data (all of shape (6,): one compilation)
# --------------------------------------------------------------------------------------

T6 = np.arange(6.0)


def test_rise_time_interpolates_both_crossings():
    s = si(T6, np.array([0.0, 0.5, 1.0, 1.0, 1.0, 1.0]))
    assert float(s.rise_time) == pytest.approx(1.8 - 0.2, rel=1e-14)


def test_rise_time_uses_last_pass_below_lower_limit():
    # Crosses 10 %, dips back under it, then rises: timed from the final pass.
    s = si(T6, np.array([0.0, 0.2, 0.0, 0.5, 1.0, 1.0]))
    assert float(s.rise_time) == pytest.approx((3.0 + 0.8) - (2.0 + 0.2), rel=1e-14)


def test_settling_exit_interpolated_at_band_edge_through_yfinal():
    # Last violation y=1.1 at t=1, next sample 0.99 (inside): the interpolant leaves the
    # band at its upper edge 1.02 at t = 1 + 0.08/0.11, although it then crosses yfinal.
    # Interpolating |y - yfinal| instead would give 1 + 0.08/0.09.
    s = si(T6, np.array([0.0, 1.1, 0.99, 1.0, 1.0, 1.0]))
    assert float(s.settling_time) == pytest.approx(1.0 + 0.08 / 0.11, rel=1e-14)
    # TransientTime: band 0.02 * max|y - 1| = 0.02 as well here.
    assert float(s.transient_time) == pytest.approx(1.0 + 0.08 / 0.11, rel=1e-14)


def test_settling_and_transient_differ_with_initial_offset():
    # yinit = 0.5, yfinal = 1: SettlingTime's band is 2 % of the step 0.5, TransientTime's
    # 2 % of the peak error 1.0 (the undershoot to 0).
    y = np.array([0.5, 0.0, 1.015, 1.0, 1.0, 1.0])
    s = si(T6, y, yinit=0.5)
    # Band 0.01: last violation at t=2 (1.015), exit at 1.01 on [2, 3].
    assert float(s.settling_time) == pytest.approx(2.0 + 0.005 / 0.015, rel=1e-12)
    # Band 0.02: 1.015 is inside; last violation t=1 (0.0), exit at 0.98 on [1, 2].
    assert float(s.transient_time) == pytest.approx(1.0 + 0.98 / 1.015, rel=1e-12)
    assert float(s.undershoot) == pytest.approx(100.0, rel=1e-12)
    assert float(s.overshoot) == pytest.approx(3.0, rel=1e-12)
    assert float(s.peak) == pytest.approx(0.515, rel=1e-12)  # |y - yinit|
    assert float(s.peak_time) == 2.0


def test_starts_inside_band_settles_at_first_sample():
    t = T6 + 2.0
    s = si(t, 1.0 + 0.001 * np.sin(t), yfinal=1.0)
    assert float(s.settling_time) == 2.0
    # TransientTime's band is 2 % of the tiny peak error, which the wiggle never meets.
    assert np.isnan(float(s.transient_time))
    assert float(s.rise_time) == 0.0


def test_never_settles_or_never_rises_gives_nan():
    undamped = np.array([0.0, 2.0, 0.0, 2.0, 0.0, 2.0])  # oscillates about 1 for ever
    s = si(T6, undamped, yfinal=1.0)
    assert np.isnan(float(s.settling_time)) and np.isnan(float(s.transient_time))
    assert np.isfinite(float(s.rise_time))
    half = np.array([0.0, 0.3, 0.45, 0.5, 0.5, 0.5])  # half of yfinal = 1 only
    s = si(T6, half, yfinal=1.0)
    assert np.isnan(float(s.rise_time)) and np.isnan(float(s.settling_min))
    assert np.isnan(float(s.settling_max)) and np.isnan(float(s.settling_time))
    assert float(s.undershoot) == 0.0 and float(s.overshoot) == 0.0
    flat = si(T6, np.ones(6), yinit=1.0, yfinal=1.0)  # no step at all
    assert np.isnan(float(flat.rise_time)) and np.isnan(float(flat.settling_time))


@pytest.mark.slow
def test_transient_time_is_nan_when_the_response_never_settles():
    """MATLAB: SettlingTime and TransientTime are NaN when y is still outside the band at
    the end of the data. A response that runs off to inf or NaN (a diverged simulation)
    is such a response, whatever its peak error makes of the band; before the fix
    TransientTime came out 0.0 for it (an inf or NaN band contains nothing to violate)."""
    diverging = np.array([0.0, 0.5, 1.2, 1e3, np.inf, np.inf])
    for s in (si(T6, diverging, yfinal=1.0), stepinfo(T6, diverging, yfinal=1.0)):
        assert np.isnan(float(s.transient_time)) and np.isnan(float(s.settling_time))
    blown_up = np.array([0.0, 0.5, 0.9, 1.0, np.nan, np.nan])  # default yfinal = y[-1] = NaN
    for s in (jax.jit(stepinfo)(T6, blown_up), stepinfo(T6, blown_up)):
        assert np.isnan(float(s.transient_time)) and np.isnan(float(s.settling_time))
    # A NaN tail after a settled-looking start is not settled either (yfinal given).
    s = stepinfo(T6, np.array([0.0, 1.0, 1.0, 1.0, 1.0, np.nan]), yfinal=1.0)
    assert np.isnan(float(s.transient_time)) and np.isnan(float(s.settling_time))
    # A finite response still outside the band at its last sample: NaN as well.
    s = si(T6, np.array([0.0, 0.6, 0.8, 0.9, 0.95, 0.97]), yfinal=1.0)
    assert np.isnan(float(s.transient_time)) and np.isnan(float(s.settling_time))
    # Peak error 0: the response never left the band, TransientTime = t[0] (MATLAB).
    s = stepinfo(T6 + 3.0, np.full(6, 2.0), yinit=0.0, yfinal=2.0)
    assert float(s.transient_time) == 3.0
    # The per-segment form of a run that diverges in its second segment.
    t = np.arange(10.0)
    ref = np.where(t < 5, 1.0, 0.0)
    y = np.array([0.0, 0.9, 1.0, 1.0, 1.0, 1.0, 3.0, 50.0, np.inf, np.nan])
    seg = segment_stepinfo(t, y, ref, (0.0, 5.0))
    # Segment 0 settles: band 0.02 of its peak error 1, last exit at 0.98 on [1, 2].
    assert float(seg.transient_time[0]) == pytest.approx(1.0 + (0.98 - 0.9) / (1.0 - 0.9), rel=1e-12)
    assert np.isnan(float(seg.transient_time[1])) and np.isnan(float(seg.settling_time[1]))


# --------------------------------------------------------------------------------------
# Transformations
# --------------------------------------------------------------------------------------

def second_order(zeta, wn, t=T_SMALL):
    return step_response(([wn**2], [1.0, 2.0 * zeta * wn, wn**2]), t)


def test_vmap_over_responses_equals_loop():
    ys = np.stack([second_order(z, w) for z, w in [(0.2, 1.0), (0.5, 2.0), (0.9, 1.5), (1.2, 3.0)]])
    batched = jax.jit(jax.vmap(stepinfo, in_axes=(None, 0)))(T_SMALL, ys)  # default yfinal
    assert batched.rise_time.shape == (4,)
    for b in range(4):
        for k, v in as_floats(si(T_SMALL, ys[b])).items():
            np.testing.assert_allclose(getattr(batched, k)[b], v, rtol=1e-13, atol=1e-15, err_msg=k)


def test_vmap_over_yinit_yfinal_equals_loop():
    y = second_order(0.4, 1.0)
    yinits = np.array([0.0, -0.2, 0.1])
    yfinals = np.array([1.0, 1.05, 0.95])
    batched = jax.jit(
        jax.vmap(lambda t, y, a, b: stepinfo(t, y, yinit=a, yfinal=b), in_axes=(None, None, 0, 0))
    )(T_SMALL, y, yinits, yfinals)
    for b in range(3):
        for k, v in as_floats(si(T_SMALL, y, yinit=yinits[b], yfinal=yfinals[b])).items():
            np.testing.assert_allclose(getattr(batched, k)[b], v, rtol=1e-13, atol=1e-15, err_msg=k)


def test_downward_step_mirrors_upward_step():
    up = second_order(0.3, 2.0)
    down = 1.0 - up  # the paper's reversal: 1 rad -> 0 rad
    su = as_floats(si(T_SMALL, up, yinit=0.0, yfinal=1.0))
    sd = as_floats(si(T_SMALL, down, yinit=1.0, yfinal=0.0))
    for k in ("rise_time", "settling_time", "transient_time", "overshoot", "undershoot",
              "peak", "peak_time"):
        assert sd[k] == pytest.approx(su[k], rel=1e-9, abs=1e-9), k
    assert sd["settling_min"] == pytest.approx(1.0 - su["settling_max"], rel=1e-12)
    assert sd["settling_max"] == pytest.approx(1.0 - su["settling_min"], rel=1e-12)


def test_no_recompile_on_new_values():
    traces = []

    @jax.jit
    def f(t, y, yf):
        traces.append(1)
        return stepinfo(t, y, yfinal=yf)

    f(T_SMALL, second_order(0.3, 1.0), 1.0)
    f(T_SMALL, second_order(0.6, 2.0), 1.1)
    assert len(traces) == 1


def test_interpolated_times_are_differentiable():
    # y = 1 - exp(-a t): 10 %..90 % rise time ln(9) / a, 2 % settling time ln(50) / a.
    # Reverse-mode gradients are those of the interpolated (piecewise-linear) response:
    # they match the finite difference of the same discretised function closely, and the
    # analytic derivative to O(a dt).
    @jax.jit
    def times(a, t):
        s = stepinfo(t, 1.0 - jnp.exp(-a * t), yfinal=1.0)
        return jnp.stack([s.rise_time, s.settling_time])

    a, h = 1.3, 1e-6
    t = np.linspace(0.0, 20.0, 2001)
    value = np.asarray(times(a, t))
    assert value[0] == pytest.approx(np.log(9.0) / a, rel=1e-5)
    assert value[1] == pytest.approx(np.log(50.0) / a, rel=1e-5)
    jac = np.asarray(jax.jit(jax.jacrev(times))(a, t))
    fd = (np.asarray(times(a + h, t)) - np.asarray(times(a - h, t))) / (2 * h)
    np.testing.assert_allclose(jac, fd, rtol=1e-6)
    np.testing.assert_allclose(jac, [-np.log(9.0) / a**2, -np.log(50.0) / a**2], rtol=2e-2)


# --------------------------------------------------------------------------------------
# Segments of a piecewise-constant reference
# --------------------------------------------------------------------------------------


def two_segment_data():
    t = np.linspace(0.0, 20.0, 2000, endpoint=False)  # t[1000] == 10.0; 1000 samples each
    ref = np.where(t < 10.0, 1.0, 0.0)
    late = t >= 10.0
    y = second_order(0.35, 2.0, t)
    # From the output at the reversal down to 0, continuous at t = 10.
    y[late] = y[late][0] * (1.0 - second_order(0.5, 1.5, t[late] - 10.0))
    return t, y, ref


def test_segment_starts_from_ref():
    t, _, ref = two_segment_data()
    assert segment_starts_from_ref(t, ref) == (0.0, 10.0)
    assert segment_starts_from_ref(t, np.ones_like(t)) == (0.0,)


def test_segment_stepinfo_equals_sliced_halves():
    t, y, ref = two_segment_data()
    seg = segment_jit(t, y, ref, segment_starts_from_ref(t, ref))
    assert isinstance(seg, StepInfo) and seg.rise_time.shape == (2,)
    for k, (a, b) in enumerate([(0.0, 10.0), (10.0, np.inf)]):
        m = (t >= a) & (t < b)
        sliced = si(t[m] - a, y[m], yinit=y[m][0], yfinal=ref[m][-1])
        for name, v in as_floats(sliced).items():
            np.testing.assert_allclose(getattr(seg, name)[k], v, rtol=1e-12, atol=1e-14, err_msg=name)
    # The second segment is a downward step from y(10) ~ 1 to 0, with overshoot.
    assert np.all(np.isfinite(np.asarray(seg.settling_time)))
    assert float(seg.overshoot[1]) > 0.0


def test_segment_sample_one_ulp_early_belongs_to_new_segment():
    t, y, ref = two_segment_data()
    exact = segment_jit(t, y, ref, (0.0, 10.0))
    t = t.copy()
    t[1000] = np.nextafter(10.0, 0.0)
    early = segment_jit(t, y, ref, (0.0, 10.0))
    np.testing.assert_allclose(early.settling_time, exact.settling_time, rtol=1e-12)
    np.testing.assert_allclose(early.rise_time, exact.rise_time, rtol=1e-12)


def test_segment_level_ignores_a_jump_at_the_last_sample():
    """A square wave reversing exactly at t_final puts the next level on the last sample;
    the last segment's level (yfinal) is still its own, so nothing else changes."""
    t, y, ref = two_segment_data()
    exact = segment_jit(t, y, ref, (0.0, 10.0))
    jumped = ref.copy()
    jumped[-1] = 1.0 - jumped[-1]
    late = segment_jit(t, y, jumped, (0.0, 10.0))
    for name in exact._fields:
        np.testing.assert_array_equal(getattr(late, name), getattr(exact, name), err_msg=name)
    assert np.all(np.isfinite(np.asarray(late.settling_time)))


def test_segment_stepinfo_vmaps_over_responses():
    t, y, ref = two_segment_data()
    ys = np.stack([y, 0.9 * y, 1.1 * y])
    f = jax.jit(jax.vmap(segment_stepinfo, in_axes=(None, 0, None, None)), static_argnums=3)
    out = f(t, ys, ref, (0.0, 10.0))
    assert out.settling_time.shape == (3, 2)
    single = segment_jit(t, ys[2], ref, (0.0, 10.0))
    for k in StepInfo._fields:
        np.testing.assert_allclose(getattr(out, k)[2], getattr(single, k), rtol=1e-13, err_msg=k)


# --------------------------------------------------------------------------------------
# Trajectory metrics
# --------------------------------------------------------------------------------------


# Jitted: one compilation per shape is cheaper than op-by-op dispatch on new shapes.
control_energy_jit = jax.jit(control_energy)
effort_jit = jax.jit(effort)
rmse_jit = jax.jit(rmse_arrays)


def test_count_switches():
    assert int(count_switches(jnp.array([0, 0, 1, 1, 2, 0]))) == 3
    assert int(count_switches(jnp.array([4, 4, 4]))) == 0
    np.testing.assert_array_equal(count_switches(jnp.array([[0, 1, 0, 1], [2, 2, 2, 1]])), [3, 1])


def test_control_energy_and_effort_against_analytic():
    t = np.linspace(0.0, np.pi, 20001)
    # |sin t cos t| = |sin 2t| / 2 integrates to 1 over [0, pi].
    assert float(control_energy_jit(t, np.sin(t), np.cos(t))) == pytest.approx(1.0, rel=1e-7)
    # Batched: amplitude a on both v and i scales the energy by a^2.
    amps = np.array([1.0, 2.0, 3.0])[:, None]
    energy = control_energy_jit(t, amps * np.sin(t), amps * np.cos(t))
    np.testing.assert_allclose(energy, amps[:, 0] ** 2, rtol=1e-7)
    t2 = np.linspace(0.0, 2 * np.pi, 20001)
    assert float(effort_jit(t2, 3.0 * np.sin(t2))) == pytest.approx(9.0 * np.pi, rel=1e-9)
    assert float(effort_jit(t2, np.full_like(t2, 2.0))) == pytest.approx(4.0 * 2 * np.pi, rel=1e-14)


def test_rmse_arrays():
    t = np.linspace(0.0, 2 * np.pi, 10001)[:-1]  # one whole period, uniform weights
    ref = np.cos(t)
    assert float(rmse_jit(ref + 0.3, ref)) == pytest.approx(0.3, rel=1e-12)
    assert float(rmse_jit(ref + np.sin(t), ref)) == pytest.approx(1 / np.sqrt(2), rel=1e-12)
    np.testing.assert_allclose(rmse_jit(np.stack([ref + 0.1, ref - 0.2]), ref), [0.1, 0.2], rtol=1e-12)


def test_a_nan_sample_gives_a_nan_peak_and_peak_time():
    """A NaN sample made Peak NaN but PeakTime the NaN sample's time (argmax stops at it)."""
    t = np.linspace(0.0, 5.0, 501)
    y = 1.0 - np.exp(-2.0 * t)
    clean = as_floats(si(t, y, yfinal=1.0))
    y[100] = np.nan
    s = as_floats(si(t, y, yfinal=1.0))
    assert np.isnan(s["peak"]) and np.isnan(s["peak_time"]) and np.isnan(s["overshoot"])
    assert np.isfinite(clean["peak_time"]) and clean["peak_time"] == pytest.approx(5.0)
