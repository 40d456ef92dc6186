"""The hand-written adjoint (jaxsim._adjoint, evaluate(gradient="adjoint")) against JAX's derivatives.

Every gradient here is float64. The reference is ``jax.vjp`` of the same metric computed
by evaluate's own loop (gradient="autodiff"), which JAX differentiates itself: they must
agree to 1e-10 relative, through mode switches, the saturation, the clamp, divergence,
partly filled checkpoint segments and every controller option the adjoint covers. Where
nothing switches, both must also match central differences.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsim import Gains, Params, evaluate, paper_reference, sine, step
from jaxsim.tuning import make_gain_map, make_loss, value_and_grad_fn

def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _vjps(params, gains, x0, weights, names, **options):
    """Cotangents of sum(weights * rmse) w.r.t. the named Gains fields and x0, both ways."""
    out = {}
    for gradient in ("autodiff", "adjoint"):
        def f(fields, x0):
            g = dataclasses.replace(gains, **fields)
            m = evaluate(params, g, metrics=["rmse", "diverged"], gradient=gradient, x0=x0, **options)
            return jnp.sum(jnp.where(m["diverged"], 0.0, weights * m["rmse"])), m["rmse"]

        fields = {n: getattr(gains, n) for n in names}
        (value, rmse), grads = jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))(fields, x0)
        out[gradient] = (rmse, grads)
    return out


def _check(out, names):
    (rmse_a, (g_a, x_a)), (rmse_j, (g_j, x_j)) = out["adjoint"], out["autodiff"]
    np.testing.assert_allclose(rmse_a, rmse_j, rtol=1e-13)  # NaN where diverged, in both
    for n in names:
        assert np.all(np.isfinite(g_a[n])), n
        assert np.any(np.asarray(g_a[n]) != 0), n
        assert _rel(g_a[n], g_j[n]) < 1e-10, (n, _rel(g_a[n], g_j[n]))
    assert _rel(x_a, x_j) < 1e-10


@pytest.mark.slow
def test_switched_clamp_through_saturation_switches_and_divergence():
    """Gap mode, the 3 V clamp, an unlimited lane, one lane that diverges, 293 steps
    (segments of 18: the last one partly masked)."""
    p = dataclasses.replace(Params.default(), B=jnp.array([0.0, 1e-4, 3e-4, 2e-4]),
                            V_max_d=jnp.array([24.0, 3.0, 24.0, jnp.inf]))
    g = Gains.default()
    g = dataclasses.replace(g, kp=jnp.broadcast_to(g.kp, (4, 3)).at[3].multiply(300.0))
    x0 = jnp.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    names = ("kp", "ki", "kd", "N")
    out = _vjps(p, g, x0, jnp.array([1.0, 0.7, 1.3, 1.0]), names, t_final=0.293)
    assert list(np.isnan(out["adjoint"][0])) == [False, False, False, True]
    _check(out, names)


@pytest.mark.slow
def test_cache_sized_segments_for_large_blocks(monkeypatch):
    """The layout of a large block (segments shortened so that their replayed states stay
    in the cache): here forced by a 1-byte budget, 211 steps (prime: no divisor, the last
    of 53 segments of 4 steps partly masked), against JAX's derivatives."""
    from jaxsim import _adjoint

    assert _adjoint._segments(2000, 8 * 2048 * 8) == (10, 200)  # 4096 lanes on 2 devices, float64
    per, n_seg = _adjoint._segments(20000, 8 * 2048 * 8)  # the checkpoints' budget lengthens them
    assert n_seg * 8 * 2048 * 8 <= _adjoint.CHECKPOINT_BYTES and per * n_seg >= 20000 and per < 141
    assert _adjoint._segments(20000, 8 * 16 * 8) == _adjoint._segments(20000) == (125, 160)  # small: sqrt
    used = []
    plain = _adjoint._segments
    monkeypatch.setattr(_adjoint, "REPLAY_BYTES", 1)
    monkeypatch.setattr(_adjoint, "RECORD_BYTES", 0)  # checkpoints and replays, not one recorded segment
    jax.clear_caches()  # the layout is not among the jitted loop's static arguments
    monkeypatch.setattr(_adjoint, "_segments", lambda n, b=0: used.append(plain(n, b)) or used[-1])
    p = dataclasses.replace(Params.default(), B=jnp.array([1e-4, 3e-4, 2e-4]), V_max_d=jnp.array([24.0, 3.0, 24.0]))
    names = ("kp", "ki", "kd", "N")
    out = _vjps(p, Gains.default(), jnp.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]), jnp.array([1.0, 0.7, 1.3]), names,
                t_final=0.211)
    assert (4, 53) in used
    _check(out, names)


@pytest.mark.slow
def test_recorded_and_replayed_layouts_give_the_same_gradients(monkeypatch):
    """A block whose states fit in ``RECORD_BYTES`` is recorded by the forward pass (one
    segment, no replay); the checkpointed layout replays the same steps: the same
    operations, so the same gradients to rounding (XLA fuses the two programs apart), with
    the switch-time term, for the general path (a plant parameter differentiated) and for
    a masked last segment."""
    from jaxsim import _adjoint

    assert _adjoint._segments(2000, 8 * 128 * 8) == (2000, 1)  # 256 lanes on 2 devices over 2 s: recorded
    assert _adjoint._segments(8000, 8 * 16 * 8) == (8000, 1)
    assert _adjoint._segments(2000, 8 * 512 * 8) == (40, 50)  # 1024 lanes: 31 MiB, replayed
    assert _adjoint._segments(20000, 8 * 128 * 8)[1] > 1
    p = dataclasses.replace(Params.default(), B=jnp.array([1e-4, 3e-4, 2e-4]), V_max_d=jnp.array([24.0, 3.0, 24.0]))
    g = Gains.default()

    def grads(switch_times, general):
        def f(kp, B):
            m = evaluate(dataclasses.replace(p, B=B), dataclasses.replace(g, kp=kp), metrics=["rmse"],
                         gradient="adjoint", switch_times=switch_times, t_final=0.211,
                         anti_windup="back_calculation", x0=jnp.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]))
            return jnp.sum(m["rmse"])

        return jax.jit(jax.grad(f, argnums=(0, 1) if general else 0))(g.kp, p.B)

    layouts = []
    records = _adjoint._records_steps
    monkeypatch.setattr(_adjoint, "_records_steps", lambda ctx: layouts.append(records(ctx)) or layouts[-1])
    got = {}
    for budget in (_adjoint.RECORD_BYTES, 0):
        monkeypatch.setattr(_adjoint, "RECORD_BYTES", budget)
        monkeypatch.setattr(_adjoint, "REPLAY_BYTES", 1)  # with replays: 53 segments of 4 steps, the last masked
        jax.clear_caches()
        got[budget] = [grads(True, False), grads(False, True)]
    assert True in layouts and False in layouts
    for a, b in zip(*got.values()):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            assert np.any(np.asarray(x) != 0)
            np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-13 * np.max(np.abs(y)))
    jax.clear_caches()


@pytest.mark.slow
def test_back_calculation_drive_only_friction_disturbance_and_save_every():
    p = dataclasses.replace(Params.default(), B=jnp.array([5e-5, 2e-4, 4e-4]), V_max_d=6.0, b1=2e-3, Tc1=5e-3,
                            Tcp=1e-3, bp=1e-4)
    g = Gains.default()
    names = ("kp", "ki", "kd", "N", "Tt")
    out = _vjps(p, g, jnp.zeros(6), jnp.array([1.0, -0.5, 2.0]), names, t_final=0.3, controller="drive_only",
                anti_windup="back_calculation", save_every=3, disturbance=step(0.1, 0.02))
    # The drive-only controller reads mode 0's gains only.
    for n in ("kp", "ki", "kd"):
        assert np.all(np.asarray(out["adjoint"][1][0][n])[1:] == 0)
    _check(out, names)


@pytest.mark.slow
def test_drive_only_flag_smooth_reference_unbatched():
    """The sweeps' drive-only flag inside the switched program, a sine reference (read at
    every stage), one unbatched run."""
    names = ("kp", "ki", "kd")
    out = _vjps(dataclasses.replace(Params.default(), B=2e-4), Gains.default(), jnp.zeros(6), 1.0, names,
                reference=sine(0.5, 2.0, phase=0.3), t_final=0.25, _drive_only=True)
    _check(out, names)
    g_a = out["adjoint"][1][0]
    assert all(float(g_a[n][1]) == 0.0 for n in names)  # mode 1's gains act nowhere


@pytest.mark.slow
def test_plant_parameter_gradients_take_the_general_path():
    p0 = dataclasses.replace(Params.default(), B=jnp.array([1e-4, 3e-4]))
    grads = {}
    for gradient in ("autodiff", "adjoint"):
        def f(B, K, J_p):
            p = dataclasses.replace(p0, B=B, K=K, J_p=J_p)
            m = evaluate(p, Gains.default(), metrics=["rmse"], gradient=gradient, t_final=0.1)
            return jnp.sum(m["rmse"])

        grads[gradient] = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(p0.B, p0.K, p0.J_p)
    for a, j in zip(grads["adjoint"], grads["autodiff"]):
        assert np.all(np.asarray(j) != 0)
        assert _rel(a, j) < 1e-10


def test_central_differences_where_nothing_switches():
    """B = 0 and no voltage limit: mode 0 and mode 2 share their gains and the contact
    torque is continuous, so the RMSE is smooth in the gains."""
    p = dataclasses.replace(Params.default(), B=0.0, V_max_d=jnp.inf, V_max_a=jnp.inf)
    g0 = Gains.default()

    def rmse(log_k):
        g = dataclasses.replace(g0, kp=g0.kp * jnp.exp(log_k[0]), ki=g0.ki * jnp.exp(log_k[1]),
                                kd=g0.kd * jnp.exp(log_k[2]))
        return evaluate(p, g, metrics=["rmse"], gradient="adjoint", t_final=0.5)["rmse"]

    grad = np.asarray(jax.jit(jax.grad(rmse))(jnp.zeros(3)))
    f = jax.jit(rmse)
    h = 1e-5
    fd = np.array([(float(f(h * e)) - float(f(-h * e))) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


@pytest.mark.slow
def test_tuning_loss_uses_the_adjoint_and_forward_mode_its_twin():
    plants = dataclasses.replace(Params.default(), B=jnp.array([5e-5, 3e-4]))
    gm = make_gain_map(Gains.default(), "all", "log")
    theta = jnp.full(9, 0.1)
    got = {}
    loss = make_loss(plants, gain_map=gm, t_final=0.1)  # gradient="auto"
    for mode in ("reverse", "forward"):  # forward mode: JAX's own derivatives (jax.jvp)
        (value, _), grad = jax.jit(value_and_grad_fn(loss, mode))(theta, plants)
        got[mode] = (float(value), np.asarray(grad))
    assert got["reverse"][0] == pytest.approx(got["forward"][0], rel=1e-13)
    assert _rel(got["reverse"][1], got["forward"][1]) < 1e-10


@pytest.mark.parametrize("case", ["back_calculation", "clamp_flag", "drive_only", "estimates"])
def test_field_jump_is_the_fields_difference_across_each_surface(case):
    """The switch-time term's field jump (_adjoint._field_jump, written from the loop's
    controller and mesh-torque functions with the modes forced) equals the closed-loop
    field's own difference between states just above and just below each mesh surface
    (theta_p moved by 1e-12 rad): in the five components that jump, and 0 in the others."""
    from jaxsim import _adjoint

    rng = np.random.default_rng(7)
    lanes = 64
    controller = "drive_only" if case == "drive_only" else "switched"
    anti_windup = "clamp" if case == "clamp_flag" else "back_calculation"
    p = dataclasses.replace(Params.default(), B=jnp.asarray(rng.uniform(1e-4, 1e-3, lanes)), Tc1=0.02, b1=0.01)
    g = Gains.default()
    if case == "estimates":  # the controller's own B_hat, above and below the plant's B
        g = dataclasses.replace(g, B_hat=p.B * jnp.asarray(rng.choice([0.5, 1.0, 2.0], lanes)))
    flag = jnp.asarray(rng.uniform(size=lanes) < 0.5) if case == "clamp_flag" else None
    ctx = _adjoint.Context(n_steps=1, save_every=1, controller=controller, anti_windup=anti_windup, friction=True,
                           piecewise=True, d_piecewise=False, has_disturbance=False, has_flag=flag is not None,
                           estimates=case == "estimates", switch_times=True)
    aux = _adjoint._Inputs(dt=1e-3, threshold=1e6, reference=None, disturbance=None, drive_only=flag)
    gains = dataclasses.replace(g, kp=jnp.asarray(g.kp)[:, None], ki=jnp.asarray(g.ki)[:, None],
                                kd=jnp.asarray(g.kd)[:, None])
    # States with errors of +-0.3 rad and integrals large enough to saturate the drive in some lanes.
    z = jnp.asarray(rng.normal(size=(8, lanes)) * np.array([0.3, 2.0, 1.0, 20.0, 1.0, 1.0, 0.5, 0.3])[:, None])
    r = jnp.asarray(0.2)
    n = p.r1 / p.r2
    surfaces = _adjoint._surfaces(ctx, p, gains)
    assert len(surfaces) == (3 if case == "estimates" else 2)
    for surface in surfaces:
        on = z.at[2].set(n * z[0] + surface.offset)  # g = n theta1 - theta_p + offset = 0
        field = lambda zz: _adjoint._field(ctx, zz, 0.0, r, None, p, gains, aux)
        diff = np.asarray(field(on.at[2].add(-1e-12)) - field(on.at[2].add(1e-12)))  # above - below
        jump = np.stack(_adjoint._field_jump(ctx, on, r, surface.above, surface.below, p, gains, aux))
        live = np.asarray(jnp.broadcast_to(surface.live, (lanes,)))
        assert live.sum() >= lanes // 3
        rows = list(_adjoint._JUMPING)
        d, j = diff[rows][:, live], jump[:, live]
        # Each row to 1e-6 of its own largest jump (rounding of the field's large terms aside).
        tol = 1e-6 * np.max(np.abs(d), axis=1, keepdims=True) + 1e-9 * np.max(np.abs(d))
        assert np.all(np.abs(j - d) <= tol), np.max(np.abs(j - d) - tol)
        others = [i for i in range(8) if i not in rows]
        assert np.max(np.abs(diff[others][:, live])) < 1e-9 * np.max(np.abs(d))
        assert np.count_nonzero(np.max(np.abs(j), axis=0) > 0) > lanes // 3


def test_what_the_adjoint_does_not_cover_is_refused():
    p, g = Params.default(), Gains.default()
    with pytest.raises(ValueError, match="metrics"):
        evaluate(p, g, gradient="adjoint", t_final=0.01)
    with pytest.raises(ValueError, match="metrics"):
        evaluate(p, g, metrics=["rmse", "peak_V_d"], gradient="adjoint", t_final=0.01)
    with pytest.raises(ValueError, match="method='heun'"):
        evaluate(p, g, metrics=["rmse"], gradient="adjoint", t_final=0.01, method="heun")
    with pytest.raises(ValueError, match="mode_temperature"):
        evaluate(p, g, metrics=["rmse"], gradient="adjoint", t_final=0.01, mode_temperature=1e-4)
    with pytest.raises(ValueError, match="controller='preload'"):
        evaluate(p, g, metrics=["rmse"], gradient="adjoint", t_final=0.01, controller="preload")
    with pytest.raises(ValueError, match="gradient must be one of"):
        evaluate(p, g, metrics=["rmse"], gradient="backprop", t_final=0.01)
    with pytest.raises(ValueError, match="RMSE alone"):
        make_loss(p, gradient="adjoint", overshoot_weight=1.0)
    with pytest.raises(ValueError, match="gradient must be one of"):
        make_loss(p, gradient="adjoin")
    # The switch-time term belongs to the adjoint, in reverse mode, for gains and x0.
    with pytest.raises(ValueError, match="gradient='adjoint'"):
        evaluate(p, g, metrics=["rmse"], switch_times=True, t_final=0.01)
    with pytest.raises(ValueError, match="switch_times"):
        make_loss(p, switch_times=True, gradient="autodiff")
    with pytest.raises(ValueError, match="switch_times"):
        make_loss(p, switch_times=True, effort_weight=1.0)
    with pytest.raises(ValueError, match="forward mode"):
        value_and_grad_fn(make_loss(p, gain_map=make_gain_map(g), switch_times=True, t_final=0.01), "forward")
    with pytest.raises(ValueError, match="does not cover mode_temperature"):
        make_loss(p, switch_times=True, mode_temperature=1e-4, t_final=0.01)(g)
    with pytest.raises(ValueError, match="plant parameters"):
        jax.grad(lambda B: evaluate(dataclasses.replace(p, B=B), g, metrics=["rmse"], gradient="adjoint",
                                    switch_times=True, t_final=0.01)["rmse"])(1e-3)

    def through_the_reference(level):
        ref = paper_reference(level)
        return evaluate(p, g, ref, metrics=["rmse"], gradient="adjoint", t_final=0.01, segment_starts=())["rmse"]

    with pytest.raises(ValueError, match="reference"):
        jax.grad(through_the_reference)(1.0)
