"""The closed loop through diffrax: jaxsim's own vector field, one trajectory, ``jax.vmap``-ed.

This is what a JAX user would write with the JAX ODE library: the field ``f(t, z, args)``
for one trajectory (z of shape (8,)), built from the same ``controller_output`` and
``plant_rhs`` that ``jaxsim.simulate`` uses (they are elementwise, so they work on one
state as well as on a batch), and ``jax.vmap`` over the gains. Under ``vmap`` the batch is
the leading axis of every array (batch-major), the layout diffrax sees.

The paper reference jumps at t = 10 s; the solve is split there into two
``diffeqsolve`` calls with the level held in ``args``, so neither a fixed-step nor an
adaptive solver ever steps across the jump (jaxsim holds the reference over each step at
its midpoint value, which on a step grid through 10 s is the same thing).

diffrax has no classical RK4 among its solvers, but its explicit Runge-Kutta machinery
takes a Butcher tableau: ``RK4`` below is the classical tableau (4 stages, order 4), so a
fixed-step solve with dt = 1 ms takes exactly the steps and stage evaluations of
``jaxsim.simulate(method="rk4")``.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from jaxsim import controller_output
from jaxsim import Gains
from jaxsim import plant_rhs

_RK4_TABLEAU = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),  # no embedded method: fixed steps only
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class RK4(diffrax.AbstractERK):
    """Classical fourth-order Runge-Kutta (4 stages) as a diffrax solver, for fixed steps."""

    tableau: ClassVar[diffrax.ButcherTableau] = _RK4_TABLEAU
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


SOLVER_STAGES = {"RK4": 4, "Tsit5": 6, "Dopri5": 6, "Bosh3": 3, "Heun": 2}
"""Vector-field evaluations per step (Tsit5 / Dopri5 are FSAL: 6 new evaluations a step)."""


def closed_loop_field(t, z, args):
    """dz/dt for one trajectory: z (8,) = [x (6), q, xf]; args = (params, mode-first gains, r)."""
    del t
    params, gains, r = args
    p, u, dq, dxf, _ = controller_output(z, r, params, gains, controller="switched")
    dx = plant_rhs(z[:6], u, p, params)
    return jnp.concatenate([dx, dq[None], dxf[None]])


def solve_one(params, gains: Gains, *, solver: str = "RK4", dt: float | None = 1e-3, rtol: float | None = None,
              atol: float | None = None, t_final: float = 20.0, t_reverse: float = 10.0, save_dt: float = 0.01,
              max_steps: int = 1_000_000):
    """One closed-loop run with diffrax; returns (T,) theta1 on the save grid and the step count.

    Args:
        params: unbatched ``Params``.
        gains: unbatched ``Gains`` (kp, ki, kd of shape (3,)).
        solver: "RK4" (this module's tableau) or a diffrax solver name ("Tsit5", ...).
        dt: fixed step [s]; with ``rtol`` given, the initial step (None: diffrax picks).
        rtol, atol: if given, adaptive steps with ``diffrax.PIDController``.
        t_final, t_reverse: horizon and reference reversal time [s] (1 rad, then 0 rad).
        save_dt: output spacing [s] (must divide t_reverse and t_final).
        max_steps: diffrax's step cap per segment.

    Returns:
        ``(theta1, n_steps)``: (T,) pendulum angle [rad] at 0, save_dt, ..., t_final, and
        the number of accepted + rejected steps taken.
    """
    sol_cls = RK4 if solver == "RK4" else getattr(diffrax, solver)
    term = diffrax.ODETerm(closed_loop_field)
    gm = Gains(kp=gains.kp, ki=gains.ki, kd=gains.kd, N=gains.N)
    dtype = jnp.result_type(params.m)
    if rtol is None:
        controller = diffrax.ConstantStepSize()
    else:
        controller = diffrax.PIDController(rtol=rtol, atol=atol if atol is not None else rtol)
    y = jnp.zeros(8, dtype)
    thetas, steps = [], 0
    if t_final <= t_reverse:
        segments = ((0.0, t_final, 1.0, round(t_final / save_dt)),)
    else:
        segments = ((0.0, t_reverse, 1.0, round(t_reverse / save_dt)),
                    (t_reverse, t_final, 0.0, round((t_final - t_reverse) / save_dt)))
    for k, (t0, t1, level, n_save) in enumerate(segments):
        ts = t0 + save_dt * jnp.arange(1, n_save + 1, dtype=dtype)
        sol = diffrax.diffeqsolve(
            term, sol_cls(), t0, t1, dt, y, args=(params, gm, jnp.asarray(level, dtype)),
            saveat=diffrax.SaveAt(ts=ts, t1=True), stepsize_controller=controller, max_steps=max_steps,
        )
        thetas.append(sol.ys[:-1, 0] if k else jnp.concatenate([y[:1], sol.ys[:-1, 0]]))
        y = sol.ys[-1]
        steps = steps + sol.stats["num_steps"] + sol.stats.get("num_rejected_steps", 0)
    return jnp.concatenate(thetas), steps


def solve_batch(params, gains: Gains, **kwargs):
    """``jax.vmap`` of ``solve_one`` over batched gains ((B, 3) kp, ki, kd; N shared; (3,) is B = 1)."""
    if jnp.ndim(gains.kp) == 1:
        gains = Gains(kp=gains.kp[None], ki=gains.ki[None], kd=gains.kd[None], N=gains.N)
    return jax.vmap(lambda kp, ki, kd: solve_one(params, Gains(kp=kp, ki=ki, kd=kd, N=gains.N), **kwargs))(
        gains.kp, gains.ki, gains.kd)
