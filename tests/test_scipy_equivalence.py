"""jaxsim.simulate (fixed-step RK4, float64) against jaxsim.scipy_sim (scipy solve_ivp,
LSODA at rtol 1e-10 / atol 1e-12, every mode, saturation and clamp switch located as an
event), on the paper's 20 s reference.

Why these tolerances. The closed loop is piecewise smooth: at each contact change the
damping force and the mode's PID gains jump, so a fixed-step method that steps across a
switch makes an O(dt) local error there, and the global error is first order in dt no
matter the method's order (~50 switches per run here). Measured at the default
dt = 1e-3 s: max |theta1 - theta1_ref| <= 2.5e-4 rad and |RMSE - RMSE_ref| <= 2e-5 rad over
the cases below (theta1 spans 1.5 rad, so ~1e-4 relative). The bounds are ~2x those; the
convergence check asks that the deviation falls at least 2x when dt falls 8x, and below
4e-5 rad at dt = 1.25e-4 s. The reference's own error (rtol 1e-10) is orders smaller.
"""

import numpy as np
import pytest

import jaxsim
from jaxsim import Gains, Params, simulate
from jaxsim.scipy_sim import simulate_scipy

G = Gains.default()

CASES = {
    "default": (Params.default(), "linear"),
    "B = 0": (Params.default(B=0.0), "linear"),
    "B = 1 mm": (Params.default(B=1e-3), "linear"),
    "B = 3 mm": (Params.default(B=3e-3), "linear"),
    "soft mesh, heavier pendulum": (Params.default(K=2e5, C=100.0, m=0.12, l=0.8, J_B=1e-3), "linear"),
    "no-pull contact law": (Params.default(), "no_pull"),
}
RUNS = [("default", "switched"), ("default", "drive_only")] + [(c, "switched") for c in CASES if c != "default"] + [
    ("B = 1 mm", "drive_only")
]


def _deviation(params, law, controller, ref, dt):
    traj = simulate(params, G, jaxsim.paper_reference(), t_final=20.0, dt=dt, controller=controller,
                    contact_law=law, save_every=int(round(1e-3 / dt)))
    assert not bool(traj.diverged)
    np.testing.assert_allclose(np.asarray(traj.t), ref.t, atol=1e-9)
    dev = np.abs(np.asarray(traj.x[:, 0]) - ref.x[:, 0]).max()
    rmse = float(jaxsim.rmse_arrays(traj.x[:, 0], traj.ref))
    return dev, rmse


@pytest.mark.slow
@pytest.mark.parametrize("case,controller", RUNS)
def test_matches_scipy_reference_and_converges(case, controller):
    params, law = CASES[case]
    ref = simulate_scipy(params, G, jaxsim.paper_reference(), t_final=20.0, controller=controller,
                             contact_law=law)
    rmse_ref = np.sqrt(np.mean((ref.x[:, 0] - ref.ref) ** 2))
    assert ref.n_events > 0
    dev, rmse = _deviation(params, law, controller, ref, 1e-3)
    assert dev < 5e-4, dev
    assert abs(rmse - rmse_ref) < 4e-5, (rmse, rmse_ref)
    dev_fine, rmse_fine = _deviation(params, law, controller, ref, 1.25e-4)
    assert dev_fine < 4e-5 and dev_fine < 0.5 * dev, (dev, dev_fine)
    assert abs(rmse_fine - rmse_ref) < 1e-5


def test_same_reference_signal_and_switch_count_order():
    # Same sample grid, same reference values, and the same order of magnitude of contact
    # switches on the default run (both see the ~47 gap entries/exits of the reversal).
    params = Params.default()
    ref = simulate_scipy(params, G, jaxsim.paper_reference(), t_final=12.0)
    traj = simulate(params, G, t_final=12.0)
    np.testing.assert_array_equal(np.asarray(traj.ref), ref.ref)
    n_jax = int(jaxsim.count_switches(traj.mode))
    assert abs(n_jax - ref.n_events) <= 0.25 * ref.n_events + 2, (n_jax, ref.n_events)
