"""Baseline controllers behind the BSMC law's interface: LQR and conventional first-order SMC.

Both map ``(x, t)`` to a :class:`ControlOutput`, so ``simulate``, ``simulate_batch``, the
metrics and the plots take them unchanged. Their designs use the nominal plant linearised
at the upright equilibrium, ``ẋ = A x + B u``, from :func:`linearize` (automatic
differentiation of :func:`cart_pole_dynamics`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ._controller import ControlOutput, switching
from ._plant import CartPoleParams, cart_pole_dynamics

#: LQR weights: state (p [m], ṗ [m/s], θ [rad], θ̇ [rad/s]) and input (u [N]).
LQR_Q = (10.0, 1.0, 100.0, 1.0)
LQR_R = 1.0


def linearize(params: CartPoleParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the plant linearised at ``x = 0``, ``u = 0`` (float64 NumPy, closed form;
    the tests check it against ``jax.jacfwd`` of :func:`cart_pole_dynamics`)::

        ρ0 = 4/3 (M+m) − m
        p̈ ≈ (4/3 (u − b_c ṗ) − m g θ + b_p θ̇ / l) / ρ0
        θ̈ ≈ ((M+m) (g θ − b_p θ̇ / (m l)) − (u − b_c ṗ)) / (l ρ0)
    """
    P = CartPoleParams() if params is None else params
    M, m, l, g = (float(v) for v in (P.M, P.m, P.l, P.g))
    b_c, b_p = float(P.b_c), float(P.b_p)
    r0 = 4.0 / 3.0 * (M + m) - m
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -4.0 / 3.0 * b_c / r0, -m * g / r0, b_p / (l * r0)],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, b_c / (l * r0), (M + m) * g / (l * r0), -(M + m) * b_p / (m * l * l * r0)],
        ]
    )
    B = np.array([[0.0], [4.0 / 3.0 / r0], [0.0], [-1.0 / (l * r0)]])
    return A, B


def solve_care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising solution ``P`` of ``AᵀP + PA − PBR⁻¹BᵀP + Q = 0`` from the stable invariant
    subspace of the Hamiltonian matrix (Laub's method)."""
    n = A.shape[0]
    Rinv = np.linalg.inv(R)
    H = np.block([[A, -B @ Rinv @ B.T], [-Q, -A.T]])
    w, V = np.linalg.eig(H)
    stable = V[:, w.real < 0]
    if stable.shape[1] != n:
        raise ValueError("the Hamiltonian has no n-dimensional stable subspace (not stabilisable?)")
    U1, U2 = stable[:n], stable[n:]
    P = np.real(U2 @ np.linalg.inv(U1))
    return 0.5 * (P + P.T)


def lqr_gain(
    params: CartPoleParams | None = None, Q: ArrayLike = LQR_Q, R: float = LQR_R
) -> np.ndarray:
    """LQR gain ``K`` (shape (4,)) for ``u = −K x`` on the linearised nominal plant."""
    A, B = linearize(params)
    Qm = np.diag(np.asarray(Q, np.float64))
    Rm = np.array([[float(R)]])
    P = solve_care(A, B, Qm, Rm)
    return (np.linalg.inv(Rm) @ B.T @ P).ravel()


def _finite_state(x: Array) -> tuple[Array, Array]:
    ok = jnp.all(jnp.isfinite(x)) & (jnp.abs(x[2]) < 0.5 * jnp.pi)
    return ok, jnp.where(ok, x, jnp.zeros_like(x))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LQR:
    """``u = −K x`` with ``K`` from :func:`lqr_gain` (default ``Q = diag(10, 1, 100, 1)``,
    ``R = 1``, nominal plant).

    Example:
        >>> ctrl = LQR()
        >>> traj = simulate(ctrl, paper_scenario(0.2))
    """

    K: ArrayLike = dataclasses.field(default_factory=lambda: lqr_gain())

    def __call__(self, x: ArrayLike, t: ArrayLike) -> ControlOutput:
        x = jnp.asarray(x)
        ok, xs = _finite_state(x)
        u = -jnp.dot(jnp.asarray(self.K, x.dtype), xs)
        return ControlOutput(
            u=jnp.where(ok, u, jnp.zeros_like(u)),
            s=jnp.zeros(4, x.dtype),
            coeff=jnp.asarray(jnp.inf, x.dtype),
            ok=ok,
        )


def smc_surface(params: CartPoleParams | None = None) -> np.ndarray:
    """Default sliding surface ``σ = c·x`` with ``c = (c1, c2, c3, 1)``: the LQR gain scaled
    so its ``θ̇`` entry is 1. On ``σ = 0`` with the equivalent control the linearised plant's
    three remaining poles are the zeros of ``K(sI − A)⁻¹B`` (all stable for the default LQR
    weights; checked in the tests)."""
    K = lqr_gain(params)
    return K / K[3]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SMC:
    """Conventional first-order sliding-mode control on ``σ = c1 p + c2 ṗ + c3 θ + θ̇``.

    ``u = (−k σ − K sgn(σ) − F) / G`` with ``σ̇ = F + G u`` from the nominal plant (the
    equivalent control plus a reaching and a switching term). ``switching`` is ``"hard"`` by
    default, so its chattering shows; ``"tanh"``/``"sat"`` use ``epsilon``.

    Attributes:
        c: surface coefficients ``(c1, c2, c3, 1)`` (default :func:`smc_surface`).
        k: linear reaching gain [1/s].
        K: switching gain.
        epsilon: boundary layer (``tanh``, ``sat``).
        params: the controller's nominal plant.
        switching: ``"hard"``, ``"tanh"`` or ``"sat"`` (static).
    """

    c: ArrayLike = dataclasses.field(default_factory=lambda: smc_surface())
    k: ArrayLike = 2.0
    K: ArrayLike = 0.5
    epsilon: ArrayLike = 0.01
    params: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    switching: str = dataclasses.field(default="hard", metadata={"static": True})

    def __call__(self, x: ArrayLike, t: ArrayLike) -> ControlOutput:
        x = jnp.asarray(x)
        dtype = x.dtype
        ok, xs = _finite_state(x)
        c = jnp.asarray(self.c, dtype)
        P = jax.tree.map(lambda v: jnp.asarray(v, dtype), self.params)
        zero = jnp.zeros((), dtype)
        drift = cart_pole_dynamics(P, xs, zero)
        # The plant is affine in u: its u-direction is the jvp along u.
        g = jax.jvp(lambda u: cart_pole_dynamics(P, xs, u), (zero,), (jnp.ones((), dtype),))[1]
        sigma = jnp.dot(c, xs)
        F = jnp.dot(c, drift)
        G = jnp.dot(c, g)
        sgn = switching(self.switching, sigma, jnp.asarray(self.epsilon, dtype))
        u = (-jnp.asarray(self.k, dtype) * sigma - jnp.asarray(self.K, dtype) * sgn - F) / G
        return ControlOutput(
            u=jnp.where(ok, u, jnp.zeros_like(u)),
            s=jnp.stack([sigma, zero, zero, zero]),
            coeff=G,
            ok=ok,
        )
