"""The tracking error's sum of squares with a hand-written adjoint: cheap gain gradients.

``evaluate(..., metrics=["rmse"], gradient="adjoint")`` runs the closed loop through
``tracking_sse``, a ``jax.custom_vjp`` whose backward pass is written here instead of
being derived by JAX:

* the forward pass is the closed loop of ``simulate`` (the same operations, RK4 only),
  summing (theta1 - r)^2 over the saved samples and storing the state at the start of
  every segment of about sqrt(n_steps) steps, shorter for large batches so that a
  segment's replayed states stay in the cache (``_segments``): memory O(sqrt(T) batch),
  or up to ``CHECKPOINT_BYTES`` per block of lanes where that is more. Where every
  state of the run fits in ``RECORD_BYTES`` (short runs, small batches) it records them
  all instead, as one segment, and the backward pass has nothing to replay;
* the backward pass walks the segments from the last: it recomputes a segment's states
  from its checkpoint, then steps the adjoint lambda back through it with the transposed
  RK4 step (``_step_vjp``), whose vector-field transpose (``_field_vjp``) is written as
  elementwise formulas; the gains' cotangents are summed per lane in the loop and over
  the lanes once, after it.

Why: JAX's own reverse pass of the loop stores and reloads dozens of residual arrays per
step, and XLA's CPU backend runs it as ~94 kernels per step against the forward step's
16 (benchmarks/results/bench_gradient.md); the hand-written step is one recomputation of
the four stages and four elementwise transposes, 29 kernels. Measured on a 2-core AMD
EPYC (benchmarks/bench_gradient.py --streamed, 2026-12-21 19:30 and 19:45; docs/tuning.md
has the runs and where the floor is): the tuning loss's value-and-gradient costs 2.3-3.3
forward runs at batch 16 and 256 and 4.1-4.7 at 4096 over 2 s, 2.8 at 16 over 8 s, against
8.5-27 by JAX's reverse mode, and compiles (lowering included) in 1.4-2.8 s against 3.3-7.0 s.

Exactness: the transposes are those of the forward operations (the hard mode switch, the
clip at +-V_max and the clamp's switch are constant where they are differentiable, and
their boundaries have measure zero), so the gradient is ``jax.vjp``'s of the plain loop to
rounding; tests/test_adjoint.py checks it (and central differences where nothing
switches). Only the gains (kp, ki, kd, N, Tt) and the initial state get the fast path;
when the loss is also differentiated with respect to the plant parameters, each step's
transpose is taken by ``jax.vjp`` instead (right, not fast). Derivatives with respect to
the reference, the disturbance or dt are refused with a ValueError (``gradient="autodiff"``
gives them).

The switch-time term (``Context.switch_times``; ``evaluate(..., switch_times=True)``): the
exact derivative of the fixed-step loop holds every mode switch where the step grid puts
it. With the term, each crossing of a mesh surface adds its saltation term
(``_saltation``): the gradient of the continuous-time loss to O(dt) instead (on the 20 s
paper run with back-calculation 0.55 % from the event-located truth against 1.02 %;
docs/tuning.md), for 15-23 % more value-and-gradient time.

What it covers (``unsupported`` names what it does not): the switched and drive-only
controllers (also the sweeps' drive-only flag), RK4, the hard mode switch, the linear
contact law, a continuous controller, the clamp and back-calculation anti-windup,
friction, any reference and load-torque disturbance, the controller's own backlash
estimate (``Gains.B_hat``); no sensor model. Everything is elementwise, lanes on the minor
axis, as in ``jaxsim._simulate``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from . import _trig
from ._control import backlash_hat
from ._modes import mesh_deflections
from ._plant import mesh_torque
from ._simulate import _signal_at, closed_loop_field, control_law

ADJOINT_METRICS = ("rmse", "diverged")
"""The metrics ``evaluate(gradient="adjoint")`` returns."""

# The Gains fields the controllers of this module read (the others' cotangents are 0).
_GAIN_GRADS = ("kp", "ki", "kd", "N", "Tt")


def unsupported(options: dict, *, sensor, temperature) -> Optional[str]:
    """Why the hand-written adjoint cannot run these ``simulate`` options (None if it can)."""
    checks = [
        (options["controller"] in ("switched", "drive_only"), f"controller={options['controller']!r}"),
        (options["method"] == "rk4", f"method={options['method']!r}"),
        (options["contact_law"] == "linear", f"contact_law={options['contact_law']!r}"),
        (options["sample_every"] is None, "controller_period (a sampled controller)"),
        (temperature is None, "mode_temperature (the smoothed switch)"),
        (sensor is None, "a sensor model"),
    ]
    missing = [what for ok, what in checks if not ok]
    return ", ".join(missing) if missing else None


class Context(NamedTuple):
    """The static options of one adjoint loop (hashable)."""

    n_steps: int
    save_every: int
    controller: str
    anti_windup: str
    friction: bool
    piecewise: bool
    d_piecewise: bool
    has_disturbance: bool
    has_flag: bool
    estimates: bool  # the controller detects its mode with its own B_hat (Gains.B_hat)
    switch_times: bool = False  # add the switching times' sensitivity (``_switch_jump``)
    state_bytes: int = 0  # one state of the block's lanes [bytes]: sets the checkpoint layout (``_segments``)


class _Inputs(NamedTuple):
    """The arrays the loop reads besides the gains, the plant and the initial state."""

    dt: jax.Array
    threshold: jax.Array
    reference: object
    disturbance: object
    drive_only: object


class _Step(NamedTuple):
    """What step k reads of the reference, computed for every step before the loops.

    A loop carries the current step's record and takes the next one (backward: the
    previous one) as its scanned input, so the step reads plain loop-carried scalars:
    an index into a table, or the reference's own arithmetic, read inside the step is fused
    into every stage's kernels and LLVM no longer vectorises them (the note on one_step in
    ``jaxsim._simulate._loop``; measured here with the table read inside the step: the
    forward pass 1.5-2x slower).
    """

    k: jax.Array  # the step index
    r: jax.Array  # ref_from(t_k): the sample's reference, and a staircase's over the step
    r_half: Any  # a smooth reference at t_k + dt / 2 (None for a staircase)
    r_end: Any  # a smooth reference at t_k + dt (None for a staircase)


def _ref_from(ctx, reference, dt, t_k):
    # As _simulate._loop's ref_from: a staircase is held at its step-midpoint value.
    return reference(t_k + 0.5 * dt) if ctx.piecewise else reference(t_k)


class _Schedule(NamedTuple):
    """Step records by segment, (segments, steps per segment) each; see ``_Step``."""

    first: _Step  # (segments,): each segment's first step
    last: _Step  # (segments,): each segment's last step
    following: _Step  # (segments, per): the step after each step
    preceding: _Step  # (segments, per): the step before each step (step 0's: itself, unused)
    r_final: jax.Array  # the reference of the last sample (t_final)
    exact: bool  # the segments hold exactly n_steps steps (else the last is partly masked)


def _schedule(ctx, aux: _Inputs) -> _Schedule:
    per, n_seg = _segments(ctx.n_steps, ctx.state_bytes)
    total = per * n_seg
    k = jnp.arange(total + 1)
    t = k * aux.dt
    r = jax.vmap(lambda tk: _ref_from(ctx, aux.reference, aux.dt, tk))(t)
    r_half = r_end = None
    if not ctx.piecewise:
        r_half = jax.vmap(aux.reference)(t + 0.5 * aux.dt)
        r_end = jax.vmap(aux.reference)(t + aux.dt)
    rec = _Step(k, r, r_half, r_end)
    tab = lambda f: jax.tree_util.tree_map(lambda a: f(a).reshape((n_seg, per) + a.shape[1:]), rec)
    current = tab(lambda a: a[:total])
    return _Schedule(first=jax.tree_util.tree_map(lambda a: a[:, 0], current),
                     last=jax.tree_util.tree_map(lambda a: a[:, -1], current),
                     following=tab(lambda a: a[1:]),
                     preceding=tab(lambda a: jnp.concatenate([a[:1], a[:total - 1]])),
                     r_final=_ref_from(ctx, aux.reference, aux.dt, ctx.n_steps * aux.dt),
                     exact=total == ctx.n_steps)


# The field and its transpose are jitted (ctx static) so that each is traced and lowered
# once per program rather than once per call (a step calls the field four times in each
# loop and the transpose four times): XLA inlines the calls, so the program computes the
# same bits. Measured (2-core AMD EPYC, value-and-gradient of the tuning loss, 2 s):
# lowering 0.34-0.38 s instead of 0.86-0.95 s at batch 4096, 0.42-0.52 s instead of
# 0.53-0.69 s at 16; the run as fast or faster (alternating: 73 against 81 ms at 256 lanes,
# 0.76 against 0.85 s at 256 over 20 s).
@functools.partial(jax.jit, static_argnums=0)
def _field(ctx, z, t, r, d_step, P, G, aux: _Inputs):
    """The closed loop's dz/dt at (t, z) with reference r: ``_simulate.closed_loop_field``, the loop's own."""
    def disturbance():
        if not ctx.has_disturbance:
            return None
        return d_step if ctx.d_piecewise else _signal_at(aux.disturbance, t)

    return closed_loop_field(z, r, disturbance, P, G, measured=None, controller=ctx.controller, contact_law="linear",
                             temperature=None, anti_windup=ctx.anti_windup, friction=ctx.friction,
                             estimates=ctx.estimates, drive_only=aux.drive_only if ctx.has_flag else None)[0]


def _stage_inputs(ctx, s: _Step, aux: _Inputs):
    """Times, references and the staircase disturbance of step s's four RK4 stages."""
    t_k = s.k * aux.dt
    half = 0.5 * aux.dt
    times = (t_k, t_k + half, t_k + half, t_k + aux.dt)
    refs = (s.r,) * 4 if ctx.piecewise else (s.r, s.r_half, s.r_half, s.r_end)
    d_step = None
    if ctx.has_disturbance and ctx.d_piecewise:
        d_step = _signal_at(aux.disturbance, t_k + half)
    return times, refs, d_step


def _stages(ctx, z, s: _Step, P, G, aux: _Inputs):
    """RK4 from z over step s (``_integrate.rk4_step``'s operations): (z_new, the stage states)."""
    (t1, t2, t3, t4), (r1, r2, r3, r4), d = _stage_inputs(ctx, s, aux)
    h = aux.dt
    half = 0.5 * h
    k1 = _field(ctx, z, t1, r1, d, P, G, aux)
    y2 = z + half * k1
    k2 = _field(ctx, y2, t2, r2, d, P, G, aux)
    y3 = z + half * k2
    k3 = _field(ctx, y3, t3, r3, d, P, G, aux)
    y4 = z + h * k3
    k4 = _field(ctx, y4, t4, r4, d, P, G, aux)
    return z + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4), (z, y2, y3, y4)


def _step(ctx, z, bad, s: _Step, P, G, aux: _Inputs):
    """Step s.k -> s.k + 1 of the closed loop and the divergence flag (_simulate._loop's one_step)."""
    z_new = _stages(ctx, z, s, P, G, aux)[0]
    bad_new = bad | jnp.any(~(jnp.abs(z_new) < aux.threshold), axis=0)
    return jnp.where(bad_new, z, z_new), bad_new


@functools.partial(jax.jit, static_argnums=0)
def _field_vjp(ctx, z, r, P, G, v, aux: _Inputs, r3_extra=None):
    """Transpose of the field's Jacobian at z applied to the cotangent v (8, lanes).

    Returns ``(z_bar, (kp_bar, ki_bar, kd_bar), N_bar, Tt_bar)``: the state cotangent
    (8, lanes) and the gains' per lane ((3, lanes) mode-first; N and Tt (lanes)). Each line
    transposes one line of ``_control.controller_output`` / ``_plant.plant_rhs``.
    """
    th1, w1, thp, wp, i_d, i_a, q, xf = z
    v0, v1, v2, v3, v4, v5, v6, v7 = v
    zero = jnp.zeros_like(th1)
    switched = ctx.controller == "switched"
    # Forward quantities.
    inv_r2 = 1.0 / P.r2
    n = P.r1 * inv_r2
    r3 = n * th1 - thp
    r4 = r3 + P.B * inv_r2
    pos = r3 >= 0
    contact = pos | (r4 <= 0)  # the plant's mode: the mesh torque acts
    if ctx.estimates:  # the controller's mode, from its own backlash estimate
        r4 = r3 + backlash_hat(P, G) * inv_r2
    neg = ~pos & (r4 <= 0)
    gap = ~pos & ~neg
    e = r - th1
    derivative = G.N * (e - xf)
    kp, ki, kd = G.kp, G.ki, G.kd
    pid0 = kp[0] * e + ki[0] * q + kd[0] * derivative
    if switched:
        pid2 = kp[2] * e + ki[2] * q + kd[2] * derivative
        v_d_cmd = jnp.where(neg, pid2, pid0)
    else:
        v_d_cmd = pid0
    # Plant: dw1 = torque1 / inertia, dwp = torque_p / J_p, di_d, di_a.
    inertia = P.m * P.l**2 + P.J_B + P.J_s
    a = v1 * (1.0 / inertia)
    b = v3 * (1.0 / P.J_p)
    c = v4 * (1.0 / P.L_d)
    d = v5 * (1.0 / P.L_a) if switched else zero
    if ctx.has_flag:
        d = jnp.where(aux.drive_only, zero, d)
    tau_bar = jnp.where(contact, b * (1.0 / n) - a, zero)  # tau2: -tau2 on the pendulum, +tau2/n on the pinion
    r3_bar = tau_bar * (P.K * P.r1 * P.r2)  # r4 = r3 + B / r2
    if r3_extra is not None:  # a cotangent of r3 from outside the field (``_switch_jump``)
        r3_bar = r3_bar + r3_extra
    r3dot_bar = tau_bar * (P.C * P.r1 * P.r2)
    th1_bar = a * (P.m * P.g * P.l) * _trig.cos(th1) + n * r3_bar
    w1_bar = v0 + n * r3dot_bar - d * P.K1a
    wp_bar = v2 - r3dot_bar - c * P.K1d
    if ctx.friction:
        w1_bar = w1_bar - a * _friction_slope(w1, P.b1, P.Tc1, P.omega_c)
        wp_bar = wp_bar - b * _friction_slope(wp, P.bp, P.Tcp, P.omega_c)
    id_bar = b * P.K2d - c * P.R_d
    ia_bar = a * P.K2a - d * P.R_a
    # Saturation (lax.clamp's transpose: the cotangent passes strictly inside the limits).
    inside_d = (v_d_cmd > -P.V_max_d) & (v_d_cmd < P.V_max_d)
    v_d_bar = c  # cotangent of the applied drive voltage
    e_bar = G.N * v7
    xf_bar = -G.N * v7
    N_bar = v7 * (e - xf)
    Tt_bar = zero
    cmd_bar = zero  # cotangent of v_d_cmd other than through the clip
    ki_drive_bar = zero
    if ctx.anti_windup == "clamp":
        clamped = (jnp.abs(v_d_cmd) > P.V_max_d) & (e * v_d_cmd > 0)
        e_bar = e_bar + jnp.where(clamped, zero, v6)
    else:  # back-calculation: dq = e + (V_d - V_d_cmd) / (ki_drive Tt)
        ki_drive = jnp.where(neg, ki[2], ki[0]) if switched else ki[0]
        inv = 1.0 / (ki_drive * G.Tt)
        v_d = jnp.clip(v_d_cmd, -P.V_max_d, P.V_max_d)
        e_bar = e_bar + v6
        v_d_bar = v_d_bar + v6 * inv
        cmd_bar = -v6 * inv
        w = -(v6 * (v_d - v_d_cmd)) * inv * inv  # cotangent of ki_drive Tt
        ki_drive_bar = w * G.Tt
        Tt_bar = w * ki_drive
    cmd_bar = cmd_bar + jnp.where(inside_d, v_d_bar, zero)
    if switched:
        p0 = jnp.where(neg, zero, cmd_bar)
        p2 = jnp.where(neg, cmd_bar, zero)
        v_a_cmd = jnp.where(gap, kp[1] * e + ki[1] * q + kd[1] * derivative, zero)
        inside_a = (v_a_cmd > -P.V_max_a) & (v_a_cmd < P.V_max_a)
        p1 = jnp.where(gap & inside_a, d, zero)
        # The PID cotangents are materialised (one kernel per stage): every row of the
        # stacked z_bar and of the gains' rows reads them, and XLA's elementwise fusion
        # would otherwise recompute their chain (the modes, both PID commands, the
        # saturation tests) inside each of those rows. Measured (2-core AMD EPYC, float64,
        # 2 s, alternating processes): value-and-gradient 481-490 ms against 538-553 ms at
        # batch 4096, 28.9-31.2 against 34.2-34.5 ms at 256, 38-39 against 43-44 ms at 16
        # over 8 s. The same barrier on the modes, the drive command or the mesh torque's
        # cotangent did not help.
        pid_bar = jax.lax.optimization_barrier(jnp.stack([p0, p1, p2]))
        p0, p1, p2 = pid_bar
        kpe = kp[0] * p0 + kp[1] * p1 + kp[2] * p2
        kiq = ki[0] * p0 + ki[1] * p1 + ki[2] * p2
        kdd = kd[0] * p0 + kd[1] * p1 + kd[2] * p2
        ki_of_drive = jnp.stack([jnp.where(neg, zero, ki_drive_bar), zero, jnp.where(neg, ki_drive_bar, zero)])
    else:
        pid_bar = jnp.stack([cmd_bar, zero, zero])
        kpe, kiq, kdd = kp[0] * cmd_bar, ki[0] * cmd_bar, kd[0] * cmd_bar
        ki_of_drive = jnp.stack([ki_drive_bar, zero, zero])
    e_bar = e_bar + kpe + G.N * kdd
    q_bar = kiq
    xf_bar = xf_bar - G.N * kdd
    N_bar = N_bar + kdd * (e - xf)
    th1_bar = th1_bar - e_bar
    z_bar = jnp.stack([th1_bar, w1_bar, -r3_bar, wp_bar, id_bar, ia_bar, q_bar, xf_bar])
    gains_bar = (pid_bar * e, pid_bar * q + ki_of_drive, pid_bar * derivative)
    return z_bar, gains_bar, N_bar, Tt_bar


def _friction_slope(omega, viscous, coulomb, omega_c):
    """d/d omega of ``friction_torque``: b + Tc (1 - tanh^2(omega / omega_c)) / omega_c."""
    inv = 1.0 / omega_c
    th = jnp.tanh(omega * inv)
    return viscous + coulomb * ((1.0 - th * th) * inv)


class _Surface(NamedTuple):
    """One switching surface of the mesh, g = r3 + offset = 0, and the modes on its sides.

    ``above`` and ``below`` are the (controller's, plant's) mode indicators (w0, w1, w2),
    0.0 or 1.0 each, just above (g > 0) and just below it; ``live`` whether it is a
    surface of its own (a zero offset, or one equal to another's, is the same switch).
    """

    offset: Any  # [rad], per lane or shared
    above: tuple
    below: tuple
    live: Any
    contact_above: bool  # the boundary g = 0 belongs to the side above (r3 >= 0) or below (r4 <= 0)


def _surfaces(ctx, P, G) -> list:
    """The mesh's switching surfaces: r3 = 0 (positive contact | gap), r4 = 0 (gap | negative
    contact) and, when the controller detects its mode with its own B_hat, r4_hat = 0.

    Fixed for a run (they depend on B, B_hat and r2 only): computed once, before the loop.
    """
    inv_r2 = 1.0 / P.r2
    o = P.B * inv_r2
    o_hat = backlash_hat(P, G) * inv_r2 if ctx.estimates else o
    like = jnp.zeros_like(o + o_hat)
    one = jnp.ones_like(like)

    def ind(pos, neg):
        w0 = jnp.where(pos, one, like)
        w2 = jnp.where(~pos & neg, one, like)
        return w0, one - w0 - w2, w2

    yes, no = jnp.ones(like.shape, bool), jnp.zeros(like.shape, bool)
    # At r3* = -c (just above: r3* + eps; just below: r3* - eps) a mode detector with offset
    # q sees negative contact above where q - c < 0 and below where q - c <= 0.
    out = [_Surface(offset=like, above=(ind(yes, no), ind(yes, no)),
                    below=(ind(no, o_hat <= 0), ind(no, o <= 0)), live=yes, contact_above=True),
           _Surface(offset=o, above=(ind(no, o_hat - o < 0), ind(no, no)), below=(ind(no, o_hat - o <= 0), ind(no, yes)),
                    live=o > 0, contact_above=False)]
    if ctx.estimates:
        out.append(_Surface(offset=o_hat, above=(ind(no, no), ind(no, o - o_hat < 0)),
                            below=(ind(no, yes), ind(no, o - o_hat <= 0)), live=(o_hat > 0) & (o_hat != o),
                            contact_above=False))
    return out


# The state components in which the closed loop's field can jump at a mesh switch:
# omega1, omega_p (the mesh damping), i_d, i_a (the voltages) and q (the integral rate).
_JUMPING = (1, 3, 4, 5, 6)


def _saltation(ctx, z, z_next, s: _Step, P, G, aux: _Inputs, surfaces) -> jax.Array:
    """The switching times' term of step k: coefficients c with lambda_k += grad(g) (c . lambda_{k+1}).

    The fixed-step loop picks each stage's mode from its state, so its exact derivative
    holds the switching times where the steps put them; the continuous loop's switching
    time moves with the state. At a crossing of a surface g(x) = 0 at which the field jumps
    from f- to f+, the flow's sensitivity jumps by the saltation matrix
    I + (f+ - f-) grad(g)^T / (grad(g) . f-), so the adjoint gains
    grad(g) ((f+ - f-) . lambda) / (grad(g) . f-).

    The surfaces are the mesh's (``_surfaces``); each is g = n theta1 - theta_p + offset,
    so grad(g) . f = r3dot = n omega1 - omega_p on both sides, and
    (f+ - f-) / r3dot = (f_above - f_below) / |r3dot| whichever way it is crossed. A
    crossing inside the step is located by linear interpolation of g between z_k and
    z_{k+1}, f_above and f_below are the field at the crossing state with the modes of
    either side, and lambda_{k+1} stands for lambda just after the switch: errors of order
    dt. A crossing whose interpolated r3dot disagrees in sign with the step's change of g
    (a graze) is left out. The clamp anti-windup's switches are not among the surfaces.

    Computed by the segment's replay (or the recording forward pass), which has z_k and
    z_{k+1} at hand, and stored with its states: the transposed step then only takes
    c . lambda (computed inside the transposed step, the crossings' arithmetic kept XLA
    from vectorising the kernel that sums lambda_k: the backward pass 1.5-1.6x slower).

    Returns:
        ``c`` (5, lanes), a row per component of ``_JUMPING`` (one stored array: one store
        kernel per replayed step rather than five).
    """
    r3_a = mesh_deflections(z[0], z[1], z[2], z[3], P)[0]
    r3_b = mesh_deflections(z_next[0], z_next[1], z_next[2], z_next[3], P)[0]
    zero = jnp.zeros_like(r3_a)
    one = jnp.ones_like(r3_a)
    total = [zero] * len(_JUMPING)
    for surface in surfaces:
        ga = r3_a + surface.offset
        gb = r3_b + surface.offset
        lo, hi = jnp.minimum(ga, gb), jnp.maximum(ga, gb)
        crossed = (lo < 0) & (hi >= 0) if surface.contact_above else (lo <= 0) & (hi > 0)
        step_change = gb - ga
        alpha = ga / jnp.where(crossed, -step_change, one)
        z_s = z + alpha * (z_next - z)
        r_s = s.r if ctx.piecewise else s.r + alpha * (s.r_end - s.r)
        rate = mesh_deflections(z_s[0], z_s[1], z_s[2], z_s[3], P)[1]  # r3dot
        ok = surface.live & crossed & (rate * step_change > 0)
        inv_rate = jnp.where(ok, 1.0 / jnp.where(ok, jnp.abs(rate), one), zero)
        jump = _field_jump(ctx, z_s, r_s, surface.above, surface.below, P, G, aux)
        total = [t + j * inv_rate for t, j in zip(total, jump)]
    return jnp.stack(total)


def _field_jump(ctx, z, r, first, second, P, G, aux: _Inputs) -> tuple:
    """f1 - f2 at the state z in the components ``_JUMPING``: f1 the closed loop's field with
    the (controller's, plant's) mode indicators ``first``, f2 with ``second``.

    Only what depends on the modes can differ: the mesh torque tau2 (its damping term
    acts in contact only) and the controller's applied voltages and integral rate; the
    gravity, friction and disturbance torques and the filter cancel. Both come from the
    loop's own functions with the modes forced (``_simulate.control_law``,
    ``_plant.mesh_torque``); how they enter the field is plant_rhs's (tests/test_adjoint.py
    checks the difference against the field's own, on either side of a surface).
    """
    def parts(modes):
        w_ctrl, w_plant = modes
        _, u, dq, _, _ = control_law(z, r, P, G, measured=None, controller=ctx.controller, temperature=None,
                                     anti_windup=ctx.anti_windup, estimates=ctx.estimates,
                                     drive_only=aux.drive_only if ctx.has_flag else None, weights=w_ctrl)
        r3, r3dot, r4 = mesh_deflections(z[0], z[1], z[2], z[3], P)
        return mesh_torque(r3, r3dot, r4, None, P, "linear", weights=w_plant), u, dq

    tau_a, u_a, dq_a = parts(first)
    tau_b, u_b, dq_b = parts(second)
    n = P.r1 * (1.0 / P.r2)
    inertia = P.m * P.l**2 + P.J_B + P.J_s
    d_tau = tau_a - tau_b
    # tau2 acts as -tau2 on the pendulum and +tau2 / n on the pinion (plant_rhs); the
    # anti-drive's voltage is 0 in contact, for the drive-only controller and with the flag.
    d_ia = (u_a[1] - u_b[1]) * (1.0 / P.L_a) if ctx.controller == "switched" else jnp.zeros_like(d_tau)
    return (-d_tau * (1.0 / inertia), d_tau * (1.0 / (n * P.J_p)), (u_a[0] - u_b[0]) * (1.0 / P.L_d), d_ia,
            dq_a - dq_b)


def _step_vjp(ctx, z, s: _Step, lam, P, G, aux: _Inputs, salt=None):
    """The transposed RK4 step: (lambda_k, the step's gain cotangents) from lambda_{k+1}.

    ``salt``: the step's switch-time coefficients (``_saltation``), or None.
    """
    _, refs, _ = _stage_inputs(ctx, s, aux)
    _, ys = _stages(ctx, z, s, P, G, aux)
    h = aux.dt
    half = 0.5 * h
    # z_new = z + (h / 6) (k1 + 2 (k2 + k3) + k4), k_i = f(y_i), y2 = z + h/2 k1,
    # y3 = z + h/2 k2, y4 = z + h k3: the stage cotangents from the last stage back.
    sixth = h / 6.0
    third = 2.0 * sixth
    b4 = _field_vjp(ctx, ys[3], refs[3], P, G, sixth * lam, aux)
    b3 = _field_vjp(ctx, ys[2], refs[2], P, G, third * lam + h * b4[0], aux)
    b2 = _field_vjp(ctx, ys[1], refs[1], P, G, third * lam + half * b3[0], aux)
    # The switch-time term is a cotangent of r3 at z_k (grad(g) = grad(r3)): it enters with
    # stage 1's own r3 cotangent, inside that stage's stacked z_bar.
    jump = None if salt is None else sum(c * lam[i] for c, i in zip(salt, _JUMPING))
    b1 = _field_vjp(ctx, ys[0], refs[0], P, G, sixth * lam + half * b2[0], aux, r3_extra=jump)
    parts = (b1, b2, b3, b4)
    lam_prev = lam + b1[0] + b2[0] + b3[0] + b4[0]
    gains = tuple(sum(p[1][i] for p in parts) for i in range(3))
    return lam_prev, gains, sum(p[2] for p in parts), sum(p[3] for p in parts)


# The checkpoint layout (``_segments``): a segment's replayed states, which the backward
# pass writes and then reads in reverse, are kept within REPLAY_BYTES so that they stay in
# the cache; the checkpoints this takes are kept within CHECKPOINT_BYTES (beyond it the
# segments lengthen again, up to the sqrt(n) layout).
# A block whose whole run of states fits in RECORD_BYTES is recorded by the forward pass
# instead (one segment): half of the 32 MiB L3 of the 2-core AMD EPYC, one half per device.
# (The record also holds two flags per lane and step, and with the switch-time term five
# saltation rows: up to 1.7x the states.)
# Measured there (value-and-gradient of the tuning loss, both layouts in one process, in
# alternation, the same gradients): 16 lanes over 2 s (2 MB recorded) 3.40 forward runs
# against 4.13 replaying, 16 over 8 s (8 MB) 3.25 against 4.00, 256 over 2 s (16 MB, 128
# lanes per device) 3.78 against 4.13; beyond the cache recording is slower: 1024 lanes
# over 2 s (64 MB per device) 3.79 against 3.46, 256 over 20 s (164 MB) 3.34 against 2.98:
# a record that large is fresh memory on every call (at 4096 lanes over 2 s, 258 000 page
# faults and 0.65 s of system CPU time per call; less user CPU time than the replay).
REPLAY_BYTES = 3 << 19  # 1.5 MiB
CHECKPOINT_BYTES = 64 << 20
RECORD_BYTES = 16 << 20


def _segments(n_steps: int, state_bytes: int = 0) -> tuple[int, int]:
    """(steps per segment, segments): the checkpoint layout.

    ``state_bytes``: the size of one closed-loop state of the block's lanes (8 x lanes x
    itemsize); 0 gives the plain sqrt(n) layout. One segment of every step when the run's
    states fit in ``RECORD_BYTES``: the forward pass records them (``_records_steps``).
    Otherwise the length is about sqrt(n_steps) where a
    segment's replayed states fit in ``REPLAY_BYTES`` (small batches: the fewest loop
    iterations for O(sqrt(T)) memory), and shorter where they would not, down to what
    ``CHECKPOINT_BYTES`` of checkpoints allow. Measured, value-and-gradient of the tuning
    loss on the 2-core AMD EPYC, every layout in one process, timed in alternation: 4096
    lanes over 2 s (2048 per device), 1.098 s with 10 steps per segment and 1.151 s with
    16 against 1.258 s with the sqrt layout's 40 (medians 1.24, 1.28 and 1.40 s; in an
    earlier run 0.886, 0.860 and 0.957 s); 1024 lanes over 20 s, 2.31-2.33 s with 25-50
    steps against 2.43 s with 125; 256 lanes, no change; 16 lanes over 8 s, 1.4x slower
    with 10-16 steps than with 80 (the loop's own cost per segment), hence the sqrt
    length wherever the states fit.

    The length is a divisor of n_steps when one lies within a factor of 2 below the
    target (20 000 steps: 160 segments of 125), so that no step is masked; otherwise the
    target itself, the last segment partly masked.
    """
    if state_bytes > 0 and n_steps * state_bytes <= RECORD_BYTES:
        return n_steps, 1  # one segment: the forward pass records every state (no replay)
    root = math.isqrt(n_steps)
    target, fallback = root, root + (root * root < n_steps)  # the sqrt layout; ceil(sqrt(n)) without a divisor
    if state_bytes > 0:
        fits = max(4, REPLAY_BYTES // state_bytes)
        floor = -(-n_steps * state_bytes // CHECKPOINT_BYTES)  # the fewest steps per segment the budget allows
        if max(fits, floor) < root:
            target = fallback = max(fits, floor)
    divisor = max(d for d in range(1, target + 1) if n_steps % d == 0)
    per = divisor if 2 * divisor >= target else fallback
    return per, -(-n_steps // per)


def _sample_weight(ctx, k):
    """Whether step k starts a saved sample (None, static, when every step is saved)."""
    if ctx.save_every == 1:
        return None
    return (k % ctx.save_every == 0)


def _forward(ctx, G, P, z0, aux: _Inputs, record: bool = False, surfaces=None):
    """(sse, bad, saved, final state).

    ``saved``: the checkpoints, (states (segments, 8, lanes), flags (segments, lanes));
    with ``record`` (the one-segment layout of ``_segments``), every step's record as the
    backward pass's replay gives it instead, (z_k, bad_k, bad_k+1, saltation or None),
    each (1, n_steps, ...): the replay is then skipped. ``surfaces``: ``_surfaces``, for
    the saltation terms of a recording pass with ``ctx.switch_times``.
    """
    sched = _schedule(ctx, aux)

    def body(carry, s_next):
        z, bad, sse, s = carry
        e = z[0] - s.r
        w = _sample_weight(ctx, s.k)
        sse_new = sse + (e * e if w is None else jnp.where(w, e * e, jnp.zeros_like(e)))
        z_new, bad_new = _step(ctx, z, bad, s, P, G, aux)
        out = _step_record(ctx, z, bad, z_new, bad_new, s, P, G, aux, surfaces) if record else None
        if not sched.exact:
            live = s.k < ctx.n_steps
            z_new, bad_new, sse_new = (jnp.where(live, a, b) for a, b in ((z_new, z), (bad_new, bad), (sse_new, sse)))
        return (z_new, bad_new, sse_new, s_next), out

    def segment(carry, following):
        out, steps = jax.lax.scan(body, carry, following)
        return out, (steps if record else (carry[0], carry[1]))

    first = jax.tree_util.tree_map(lambda a: a[0], sched.first)
    carry0 = (z0, jnp.zeros(z0.shape[1:], bool), jnp.zeros_like(z0[0]), first)
    (z, bad, sse, _), saved = jax.lax.scan(segment, carry0, sched.following)
    e = z[0] - sched.r_final  # the last sample, t_final
    return sse + e * e, bad, saved, z


def _step_record(ctx, z, bad, z_new, bad_new, s: _Step, P, G, aux: _Inputs, surfaces):
    """What the backward pass reads of step s: (z_k, bad_k, bad_k+1, the saltation rows or
    None), from the replay of a segment or the recording forward pass alike."""
    salt = None if surfaces is None else _saltation(ctx, z, z_new, s, P, G, aux, surfaces)
    return z, bad, bad_new, salt


def _records_steps(ctx) -> bool:
    """Whether the forward pass records every step for the backward pass (no replay): the
    one-segment layout of ``_segments``."""
    return _segments(ctx.n_steps, ctx.state_bytes)[1] == 1


def _sum_to(acc, like):
    """A per-lane accumulator summed over the lanes a shared leaf does not have."""
    acc = jnp.asarray(acc)
    like = jnp.asarray(like)
    if acc.ndim > like.ndim:
        acc = jnp.sum(acc, axis=-1)
    return jnp.broadcast_to(acc, like.shape).astype(like.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def tracking_sse(ctx: Context, G, P, z0, aux: _Inputs):
    """Per lane: sum over the saved samples of (theta1 - r)^2 [rad^2], and the divergence flag.

    Args:
        ctx: ``Context`` (static).
        G, P: ``Gains`` (mode-first, lanes last) and ``Params`` of one block of lanes.
        z0: (8, lanes) initial closed-loop state.
        aux: ``_Inputs``.

    Returns:
        ``(sse, diverged)``, each (lanes,).
    """
    sse, bad, _, _ = _forward(ctx, G, P, z0, aux)
    return sse, bad


def _tracking_sse_fwd(ctx, G, P, z0, aux):
    perturbed = lambda tree: any(x.perturbed for x in jax.tree_util.tree_leaves(tree))
    if perturbed(aux):
        raise ValueError("gradient='adjoint' differentiates with respect to the gains, the plant parameters and "
                         "the initial state; for derivatives with respect to the reference, the disturbance or "
                         "dt use gradient='autodiff'")
    general = perturbed(P)
    if general and ctx.switch_times:
        raise ValueError("switch_times=True differentiates with respect to the gains and the initial state; the "
                         "plant parameters move the switching surfaces themselves (pass switch_times=False)")
    # The gains that are differentiated: only their cotangents are accumulated.
    wanted = {name: () for name in _GAIN_GRADS if getattr(G, name).perturbed}
    unwrap = lambda tree: jax.tree_util.tree_map(lambda x: x.value, tree)
    G, P, z0, aux = unwrap(G), unwrap(P), unwrap(z0), unwrap(aux)
    record = _records_steps(ctx)
    surfaces = _surfaces(ctx, P, G) if record and ctx.switch_times else None
    sse, bad, saved, z = _forward(ctx, G, P, z0, aux, record=record, surfaces=surfaces)
    res = dict(G=G, P=P, aux=aux, saved=saved, z=z, wanted=wanted)  # wanted: static, in the structure
    if general:  # carried in the residuals' structure, which is static
        res["general"] = ()
    return (sse, bad), res


def _tracking_sse_bwd(ctx, res, cotangents):
    general = "general" in res
    G, P, aux, saved, z_final = (res[k] for k in ("G", "P", "aux", "saved", "z"))
    wanted = tuple(res["wanted"])
    g_sse = cotangents[0]
    if isinstance(g_sse, SymbolicZero):
        g_sse = jnp.zeros_like(z_final[0])
    sched = _schedule(ctx, aux)
    e_last = z_final[0] - sched.r_final
    lam = jnp.zeros_like(z_final).at[0].set(2.0 * e_last * g_sse)
    lanes = z_final.shape[1:]
    if general:
        # Every input perturbed: each step's transpose by jax.vjp (right, not fast).
        acc0 = jax.tree_util.tree_map(jnp.zeros_like, (G, P))
    else:
        acc0 = {name: jnp.zeros(((3,) if name in ("kp", "ki", "kd") else ()) + lanes, z_final.dtype)
                for name in wanted}

    record = _records_steps(ctx)
    # The saltation rows come with the record, or from the replay, which needs the surfaces.
    surfaces = _surfaces(ctx, P, G) if ctx.switch_times and not record else None

    def back(carry, inp):
        lam, acc, s, (z, bad_before, bad_after, salt) = carry
        s_prev, state_prev = inp
        e = z[0] - s.r
        w = _sample_weight(ctx, s.k)
        if general:
            _, vjp = jax.vjp(lambda z_, G_, P_: _step(ctx, z_, bad_before, s, P_, G_, aux)[0], z, G, P)
            lam_prev, dG, dP = vjp(lam)
            step_acc = (dG, dP)
        else:
            lam_step, (kp_bar, ki_bar, kd_bar), n_bar, tt_bar = _step_vjp(ctx, z, s, lam, P, G, aux, salt)
            lam_prev = jnp.where(bad_after, lam, lam_step)
            got = dict(kp=kp_bar, ki=ki_bar, kd=kd_bar, N=n_bar, Tt=tt_bar)
            step_acc = {name: jnp.where(bad_after, jnp.zeros_like(got[name]), got[name]) for name in wanted}
        inject = 2.0 * e * g_sse
        if w is not None:
            inject = jnp.where(w, inject, jnp.zeros_like(inject))
        lam_prev = lam_prev.at[0].add(inject)
        if not sched.exact:
            live = s.k < ctx.n_steps
            lam_prev = jnp.where(live, lam_prev, lam)
            step_acc = jax.tree_util.tree_map(lambda a: jnp.where(live, a, jnp.zeros_like(a)), step_acc)
        return (lam_prev, jax.tree_util.tree_map(jnp.add, acc, step_acc), s_prev, state_prev), None

    def transposed(carry, states, last, preceding):
        # Like the step records, the state of the step being transposed travels in the
        # carry and the scanned input is the step before's: the step's kernels read loop
        # buffers, not slices of the stored table.
        last_state = jax.tree_util.tree_map(lambda a: a[-1], states)
        preceding_states = jax.tree_util.tree_map(lambda a: jnp.concatenate([a[:1], a[:-1]]), states)
        (lam, acc, _, _), _ = jax.lax.scan(back, carry + (last, last_state), (preceding, preceding_states),
                                           reverse=True)
        return lam, acc

    def segment(carry, inp):
        z0, bad0, first, last, following, preceding = inp

        def replay(state, s_next):
            z, bad, s = state
            z_new, bad_new = _step(ctx, z, bad, s, P, G, aux)
            return (z_new, bad_new, s_next), _step_record(ctx, z, bad, z_new, bad_new, s, P, G, aux, surfaces)

        _, states = jax.lax.scan(replay, (z0, bad0, first), following)
        return transposed(carry, states, last, preceding), None

    if record:  # the forward pass recorded every step: one segment, no replay
        only = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)
        lam, acc = transposed((lam, acc0), only(saved), only(sched.last), only(sched.preceding))
    else:
        zs, bads = saved
        (lam, acc), _ = jax.lax.scan(segment, (lam, acc0), (zs, bads, sched.first, sched.last, sched.following,
                                                             sched.preceding), reverse=True)
    if general:
        dG, dP = acc
        return dG, dP, lam, _zeros(aux)
    dG = dataclasses.replace(_zeros(G), **{name: _sum_to(acc[name], getattr(G, name)) for name in wanted})
    return dG, _zeros(P), lam, _zeros(aux)


def _zeros(tree):
    """Zero cotangents of a pytree (float0 for its integer and boolean leaves)."""
    def zero(a):
        a = jnp.asarray(a)
        return jnp.zeros_like(a) if jnp.issubdtype(a.dtype, jnp.inexact) else np.zeros(a.shape, jax.dtypes.float0)

    return jax.tree_util.tree_map(zero, tree)


tracking_sse.defvjp(_tracking_sse_fwd, _tracking_sse_bwd, symbolic_zeros=True)


@dataclasses.dataclass(frozen=True)
class AdjointObserver:
    """Replaces ``simulate``'s loop by ``tracking_sse``: the observer of ``evaluate(gradient="adjoint")``."""

    adjoint = True
    switch_times: bool = False

    def run(self, p_in, g_in, z0, d_in, *, reference, dt, threshold, drive_only, n_steps, save_every, controller,
            anti_windup, friction, estimates):
        """(sse, diverged) of one block of lanes, as the ``finish`` of an observer returns them."""
        ctx = Context(n_steps=n_steps, save_every=save_every, controller=controller, anti_windup=anti_windup,
                      friction=friction, piecewise=bool(reference.piecewise_constant),
                      d_piecewise=d_in is not None and bool(d_in.piecewise_constant),
                      has_disturbance=d_in is not None, has_flag=drive_only is not None, estimates=estimates,
                      switch_times=self.switch_times, state_bytes=int(np.prod(z0.shape)) * z0.dtype.itemsize)
        aux = _Inputs(dt=dt, threshold=threshold, reference=reference, disturbance=d_in, drive_only=drive_only)
        sse, bad = tracking_sse(ctx, g_in, p_in, z0, aux)
        return dict(sse=sse, diverged=bad)

    def assemble(self, lanes, t, ref, batch_shape):
        return {k: v.reshape(batch_shape) for k, v in lanes.items()} if batch_shape else lanes


__all__ = ["ADJOINT_METRICS", "AdjointObserver", "Context", "tracking_sse", "unsupported"]
