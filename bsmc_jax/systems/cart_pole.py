"""The cart-pendulum: a cart with a uniform rod (paper eq. 27, its sign typo corrected).

State ``x = (p, ṗ, θ, θ̇)``: cart position [m], cart velocity [m/s], rod angle from upright
[rad], rod rate [rad/s]. Input ``u``: horizontal force on the cart [N]. Uniform rod of mass
``m`` and half-length ``l`` (inertia ``m l²/3`` about its centre).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .. import fastmath as fm
from .base import System, TanProduct, all_finite, unstack
from .catalog import TABLE1_ETA as TABLE1_ETA
from .catalog import TABLE1_GAMMA as TABLE1_GAMMA
from .catalog import CartPoleInfo

_TWO_PI = 2.0 * math.pi


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CartPoleParams:
    """Physical parameters of the cart-pendulum.

    Friction terms act on the plant only; the controller's model never sees them.

    Attributes:
        M: cart mass [kg].
        m: rod mass [kg].
        l: rod half-length [m].
        g: gravitational acceleration [m/s²].
        b_c: viscous cart friction [N·s/m].
        b_p: viscous pivot friction [N·m·s/rad].
    """

    M: ArrayLike = 1.0
    m: ArrayLike = 0.1
    l: ArrayLike = 0.5
    g: ArrayLike = 9.8
    b_c: ArrayLike = 0.0
    b_p: ArrayLike = 0.0

    @property
    def total_mass(self) -> Array:
        return jnp.asarray(self.M) + jnp.asarray(self.m)


def rho(params: CartPoleParams, theta: ArrayLike) -> Array:
    """``ρ(θ) = 4/3 (M+m) − m cos²θ`` (paper eq. 27); positive for every θ."""
    c = fm.cos(theta)
    return 4.0 / 3.0 * params.total_mass - params.m * c * c


def cart_pole_dynamics(
    params: CartPoleParams,
    x: ArrayLike,
    force: ArrayLike,
    delta2: ArrayLike = 0.0,
    delta4: ArrayLike = 0.0,
) -> Array:
    """State derivative of the cart-pendulum.

    With generalised forces ``Q_p = force − b_c ṗ`` and ``Q_θ = −b_p θ̇``::

        U  = Q_p + m l θ̇² sinθ
        p̈  = ((4/3) U − m g sinθ cosθ − cosθ Q_θ / l) / ρ(θ)
        θ̈  = ((M+m) (g sinθ + Q_θ / (m l)) − cosθ U) / (l ρ(θ))

    Without friction these are paper eq. 27 with the sign of ``(4/3)U`` corrected. The
    regular-form perturbations enter as ``ẏ2 += δ2`` and ``θ̈ += δ4``, i.e.
    ``θ̈ += δ4`` and ``p̈ += δ2 − 4l δ4 / (3 cosθ)``.

    Args:
        params: plant parameters.
        x: state ``(p, ṗ, θ, θ̇)``, shape ``(4,)``; θ is measured from upright [rad].
        force: total horizontal force on the cart [N] (control input plus disturbance).
        delta2: unmatched perturbation of ``ẏ2`` [m/s²].
        delta4: matched perturbation of ``θ̈`` [rad/s²].

    Returns:
        ``(ṗ, p̈, θ̇, θ̈)``, shape ``(4,)``.
    """
    _, p_dot, theta, theta_dot = unstack(x)
    M, m, l, g = params.M, params.m, params.l, params.g
    s, c = fm.sin(theta), fm.cos(theta)
    inv_r = 1.0 / (4.0 / 3.0 * (M + m) - m * c * c)  # 1/ρ(θ), one division shared
    inv_l = 1.0 / l
    Q_p = force - params.b_c * p_dot
    Q_theta = -params.b_p * theta_dot
    U = Q_p + m * l * theta_dot**2 * s
    p_ddot = (4.0 / 3.0 * U - m * g * s * c - c * Q_theta * inv_l) * inv_r
    theta_ddot = ((M + m) * (g * s + Q_theta * inv_l / m) - c * U) * inv_l * inv_r + delta4
    p_ddot = p_ddot + delta2 - 4.0 * l * delta4 / (3.0 * c)
    return jnp.stack([p_dot, p_ddot, theta_dot, theta_ddot])


def total_energy(params: CartPoleParams, x: ArrayLike) -> Array:
    """Kinetic plus potential energy [J]; conserved by the frictionless, unforced plant.

    ``E = ½(M+m)ṗ² + m l cosθ ṗ θ̇ + (2/3) m l² θ̇² + m g l cosθ``.
    """
    _, p_dot, theta, theta_dot = unstack(x)
    M, m, l, g = params.M, params.m, params.l, params.g
    c = fm.cos(theta)
    kinetic = (
        0.5 * (M + m) * p_dot**2
        + m * l * c * p_dot * theta_dot
        + 2.0 / 3.0 * m * l**2 * theta_dot**2
    )
    return kinetic + m * g * l * c


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CartPole(CartPoleInfo, TanProduct, System):
    """The cart-pendulum and its regular form (paper eqs. 28–29)::

        y1 = p + (4l/3) ln((1 + sinθ)/cosθ)      y2 = ṗ + 4l θ̇ / (3 cosθ)
        z1 = θ1 = θ                                z2 = θ2 = θ̇
        ẏ2 = Γ1(θ1, θ2) tanθ1,    Γ1 = g + 4 l θ2² / (3 cosθ1)
        θ̇2 = Γ2(θ1) + Υ2(θ1) U,   Γ2 = (M+m) g sinθ1 / (l ρ),  Υ2 = −cosθ1 / (l ρ)
        u  = U − m l θ2² sinθ1

    Virtual control (paper eq. 34): ``θ1* = atan(v / Γ̂1)`` with ``Γ̂1 = Γ1(θ1, ẑ2)``.
    Valid on ``|θ| < π/2``; ``Γ1 ≥ g > 0`` and ``Υ2 < 0`` there.

    Example:
        >>> sys = CartPole()                       # nominal parameters
        >>> sys.dynamics(jnp.array([0.0, 0.0, 0.1, 0.0]), 1.0)
    """

    params: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)

    def dynamics(self, x, force, delta2=0.0, delta4=0.0) -> Array:
        return cart_pole_dynamics(self.params, x, force, delta2, delta4)

    def energy(self, x: ArrayLike) -> Array:
        return total_energy(self.params, x)

    def to_regular(self, x: ArrayLike) -> Array:
        p, p_dot, theta, theta_dot = unstack(x)
        l = self.params.l
        s, c = fm.sin(theta), fm.cos(theta)
        y1 = p + 4.0 * l / 3.0 * fm.log((1.0 + s) / c)
        y2 = p_dot + 4.0 * l * theta_dot / (3.0 * c)
        return jnp.stack([y1, y2, theta, theta_dot])

    def from_regular(self, xi: ArrayLike) -> Array:
        y1, y2, theta, theta_dot = unstack(xi)
        l = self.params.l
        s, c = fm.sin(theta), fm.cos(theta)
        p = y1 - 4.0 * l / 3.0 * fm.log((1.0 + s) / c)
        p_dot = y2 - 4.0 * l * theta_dot / (3.0 * c)
        return jnp.stack([p, p_dot, theta, theta_dot])

    def Gamma1(self, theta1: Array, theta2: Array) -> Array:
        return self.params.g + 4.0 * self.params.l * theta2**2 / (3.0 * fm.cos(theta1))

    def Gamma2(self, theta1: Array) -> Array:
        P = self.params
        return P.total_mass * P.g * fm.sin(theta1) / (P.l * rho(P, theta1))

    def Upsilon2(self, theta1: Array) -> Array:
        P = self.params
        return -fm.cos(theta1) / (P.l * rho(P, theta1))

    def F2(self, xi) -> Array:
        return self.Gamma2(xi[2])

    def G2(self, xi) -> Array:
        return self.Upsilon2(xi[2])

    def input_from_U(self, xi, U: Array) -> Array:
        P = self.params
        return U - P.m * P.l * xi[3] ** 2 * fm.sin(xi[2])

    def in_domain(self, x: Array) -> Array:
        x = unstack(x)
        return all_finite(x) & (jnp.abs(x[2]) < 0.5 * jnp.pi)


def paper_scenario(
    theta0: float = 0.5,
    p0: float = 0.0,
    p_dot0: float = 0.0,
    theta_dot0: float = 0.0,
    disturbance: str = "paper",
):
    """The paper's test case (``θ0 = 0.5 rad``, ``0.3 cos t`` N on ``[20, 30] s``), or the
    same start with no disturbance (``disturbance="none"``)."""
    from ..sim.scenario import Scenario

    kw = CartPole.default_scenario_kwargs(disturbance)
    kw["x0"] = np.array([p0, p_dot0, theta0, theta_dot0], dtype=np.float64)
    return Scenario(**kw)
