"""Linearised mode plants and frequency responses, in JAX.

The linear models here are Jacobians of the very vector field the simulator integrates
(``jaxsim._plant.plant_rhs`` with the contact mode held fixed), taken with
``jax.jacfwd`` at the upright equilibrium of each mode; nothing is derived by hand. They
are therefore differentiable in every ``Params`` leaf, and they change whenever the plant
model does.

The paper (Section 2, "the linearized system dynamics") linearises each mode at the
origin with sin(x1) ~ x1. In the corrected model (docs/model.md) the equilibria are:

* mode 0 (positive contact): x = 0 (teeth touching, r3 = 0);
* mode 1 (gap): theta1 = 0 with the pinion anywhere inside the gap; the linearisation
  does not depend on where (the mesh torque is 0), and the middle, theta_p = gap / 2, is
  used;
* mode 2 (negative contact): theta1 = 0, theta_p = B / r2 (r4 = 0: teeth touching on the
  negative flank).

With the linear contact law modes 0 and 2 have identical Jacobians.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._modes import GAP, NEGATIVE_CONTACT, POSITIVE_CONTACT
from ._plant import plant_rhs

__all__ = [
    "StateSpace",
    "equilibrium",
    "linearize",
    "mode_plant",
    "MODE_INPUT",
    "tf2ss",
    "freqresp",
    "siso_freqresp",
    "pid_freqresp",
]

STATE_NAMES = ("theta1", "omega1", "theta_p", "omega_p", "i_d", "i_a")
INPUT_NAMES = ("V_d", "V_a")

# Which input each mode controller drives (Algorithm 2): the drive in contact (modes 0
# and 2), the anti-drive in the gap (mode 1). The drive also runs pid_0 in the gap, but the
# paper tunes controller 1 on the anti-drive alone (its Table 1 row 1 is reproduced by that
# loop; see tests/test_pidtune.py).
MODE_INPUT = {POSITIVE_CONTACT: 0, GAP: 1, NEGATIVE_CONTACT: 0}


@functools.partial(jax.tree_util.register_dataclass, data_fields=["A", "B", "C", "D"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class StateSpace:
    """Continuous-time linear model dx/dt = A x + B u, y = C x + D u.

    Attributes:
        A: (n, n) state matrix [1/s in the state's units].
        B: (n, m) input matrix.
        C: (p, n) output matrix.
        D: (p, m) feedthrough.
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array

    @property
    def n_states(self) -> int:
        return int(np.shape(self.A)[0])

    @property
    def is_siso(self) -> bool:
        return np.shape(self.B)[1] == 1 and np.shape(self.C)[0] == 1

    def select(self, inputs=None, outputs=None) -> "StateSpace":
        """Sub-model with the given input and output columns (ints or sequences)."""
        inputs = slice(None) if inputs is None else np.atleast_1d(inputs)
        outputs = slice(None) if outputs is None else np.atleast_1d(outputs)
        return StateSpace(self.A, self.B[:, inputs], self.C[outputs, :], self.D[outputs][:, inputs])

    def poles(self) -> np.ndarray:
        """Eigenvalues of A [rad/s] (numpy, complex)."""
        return np.linalg.eigvals(np.asarray(self.A, dtype=float))


def equilibrium(params, mode: int) -> jax.Array:
    """Upright equilibrium state of contact mode ``mode`` (6,), with zero inputs.

    theta1 = 0 and all rates and currents 0 in every mode; the pinion angle puts the mesh
    in the requested mode: 0 (mode 0, r3 = 0), half the gap (mode 1), the full gap B / r2
    (mode 2, r4 = 0).
    """
    if mode not in (POSITIVE_CONTACT, GAP, NEGATIVE_CONTACT):
        raise ValueError(f"mode must be 0 (positive contact), 1 (gap) or 2 (negative contact), got {mode!r}")
    gap = params.B / params.r2
    theta_p = {POSITIVE_CONTACT: 0.0 * gap, GAP: 0.5 * gap, NEGATIVE_CONTACT: gap}[mode]
    zero = jnp.zeros_like(gap)
    return jnp.stack([zero, zero, theta_p, zero, zero, zero])


def _check_one_plant(params) -> None:
    """A ValueError for concrete params that are not one valid plant (traced leaves pass:
    under vmap each is one plant's)."""
    from ._params import PARAM_FIELDS

    for k in PARAM_FIELDS:
        v = getattr(params, k)
        if not isinstance(v, jax.core.Tracer) and np.ndim(v):
            raise ValueError(f"linearize: params must be one plant (scalar leaves), but Params.{k} has shape "
                             f"{np.shape(v)}: jax.vmap over the batch, or pick one plant")
    params.validate()


def linearize(params, mode: int, *, anti_drive_connected: bool = True, x_eq: Optional[Any] = None) -> StateSpace:
    """Linearise the plant of contact mode ``mode`` at its upright equilibrium.

    A = df/dx and B = df/du of ``plant_rhs`` with p fixed to ``mode`` and the linear
    contact law, by ``jax.jacfwd``; y = theta1, so C = [1, 0, 0, 0, 0, 0] and D = 0.

    Args:
        params: ``Params`` with scalar leaves.
        mode: contact mode 0, 1 or 2 (a Python int).
        anti_drive_connected: True (default) models the anti-drive as a voltage source,
            so with V_a = 0 its winding is short-circuited and its back-EMF current brakes
            the pendulum (what the switched controller sees in contact); False is the
            drive-only baseline's open-circuit anti-drive (d i_a = 0).
        x_eq: optional (6,) operating point; default ``equilibrium(params, mode)``.

    Returns:
        ``StateSpace`` with A (6, 6), B (6, 2) (inputs V_d, V_a [V]), C (1, 6), D (1, 2);
        state order [theta1, omega1, theta_p, omega_p, i_d, i_a].
    """
    _check_one_plant(params)
    x_eq = equilibrium(params, mode) if x_eq is None else jnp.asarray(x_eq)
    u_eq = jnp.zeros((2,), dtype=x_eq.dtype)
    p = jnp.asarray(mode, dtype=jnp.int32)

    def f(x, u):
        return plant_rhs(x, u, p, params, contact_law="linear", anti_drive_connected=anti_drive_connected)

    A, B = jax.jacfwd(f, argnums=(0, 1))(x_eq, u_eq)
    C = jnp.zeros((1, 6), dtype=A.dtype).at[0, 0].set(1.0)
    D = jnp.zeros((1, 2), dtype=A.dtype)
    return StateSpace(A, B, C, D)


def mode_plant(params, mode: int, *, anti_drive_connected: bool = True) -> StateSpace:
    """The SISO plant each mode controller is tuned on: its input -> theta1.

    Mode 0 and 2: V_d -> theta1 in contact; mode 1: V_a -> theta1 in the gap (K2a acts on
    the pendulum shaft; the drive is decoupled, so its states are hidden modes of this
    loop). See ``MODE_INPUT``.

    Returns:
        SISO ``StateSpace`` (6 states).
    """
    return linearize(params, mode, anti_drive_connected=anti_drive_connected).select(MODE_INPUT[mode], 0)


def tf2ss(num, den) -> StateSpace:
    """SISO state-space model of num(s) / den(s) (controllable canonical form).

    Args:
        num: numerator coefficients, highest power first.
        den: denominator coefficients, highest power first; deg num <= deg den.

    Returns:
        ``StateSpace`` with deg(den) states (numpy arrays, float64).
    """
    num = np.atleast_1d(np.asarray(num, dtype=float))
    den = np.atleast_1d(np.asarray(den, dtype=float))
    den = np.trim_zeros(den, "f")
    if den.size < 2:
        raise ValueError("tf2ss: the denominator must have degree >= 1")
    if np.trim_zeros(num, "f").size > den.size:
        raise ValueError("tf2ss: improper transfer function (deg num > deg den)")
    num = num / den[0]
    den = den / den[0]
    n = den.size - 1
    num = np.concatenate([np.zeros(n + 1 - num.size), num])
    d = num[0]
    # strictly proper remainder: num - d * den
    rem = num[1:] - d * den[1:]
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = rem[None, :]
    return StateSpace(A, B, C, np.array([[d]]))


def freqresp(sys: StateSpace, w) -> jax.Array:
    """Frequency response C (j w I - A)^-1 B + D.

    Args:
        sys: ``StateSpace``.
        w: (W,) angular frequencies [rad/s].

    Returns:
        (W, p, m) complex response.
    """
    A = jnp.asarray(sys.A)
    n = A.shape[0]
    cdt = jnp.result_type(A.dtype, jnp.complex64)
    eye = jnp.eye(n, dtype=cdt)

    def one(wk):
        return sys.C @ jnp.linalg.solve(1j * wk * eye - A, sys.B.astype(cdt)) + sys.D

    return jax.vmap(one)(jnp.asarray(w, dtype=A.dtype))


def siso_freqresp(sys: StateSpace, w) -> jax.Array:
    """(W,) complex frequency response of a SISO model at ``w`` [rad/s]."""
    return freqresp(sys, w)[:, 0, 0]


def pid_freqresp(kp, ki, kd, N, w) -> jax.Array:
    """Frequency response of the parallel PID the simulator implements.

    C(s) = kp + ki / s + kd s / (1 + s / N)   (docs/model.md, "Controller").

    Args:
        kp, ki, kd: gains [V/rad, V/(rad s), V s/rad] (scalars, or broadcastable with w).
        N: derivative-filter coefficient [rad/s]; ``None`` or ``inf`` for the unfiltered
            derivative kd s (MATLAB's "PID" type).
        w: angular frequencies [rad/s].

    Returns:
        complex C(j w), the broadcast shape of the arguments.
    """
    s = 1j * jnp.asarray(w)
    if N is None or (not isinstance(N, jax.core.Tracer) and np.all(np.isinf(np.asarray(N)))):
        deriv = s
    else:
        deriv = s / (1.0 + s / N)
    return kp + ki / s + kd * deriv
