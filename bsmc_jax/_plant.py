"""Cart with a uniform rod: the plant (SPEC §1, paper eq. 27 with its sign typo corrected)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CartPoleParams:
    """Physical parameters of the cart-pendulum.

    The rod is uniform, of mass ``m`` and half-length ``l`` (inertia ``m l²/3`` about its
    centre). Friction terms act on the plant only; the controller's model never sees them.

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

    def perturbed(
        self,
        M_scale: ArrayLike = 1.0,
        m_scale: ArrayLike = 1.0,
        l_scale: ArrayLike = 1.0,
        b_c: ArrayLike = 0.0,
        b_p: ArrayLike = 0.0,
    ) -> CartPoleParams:
        """The same plant with multiplicative mass/length errors and added friction."""
        return dataclasses.replace(
            self,
            M=self.M * M_scale,
            m=self.m * m_scale,
            l=self.l * l_scale,
            b_c=self.b_c + b_c,
            b_p=self.b_p + b_p,
        )


def rho(params: CartPoleParams, theta: ArrayLike) -> Array:
    """``ρ(θ) = 4/3 (M+m) − m cos²θ`` (paper eq. 27); positive for every θ."""
    c = jnp.cos(theta)
    return 4.0 / 3.0 * params.total_mass - params.m * c * c


def cart_pole_dynamics(
    params: CartPoleParams,
    x: ArrayLike,
    force: ArrayLike,
    delta2: ArrayLike = 0.0,
    delta4: ArrayLike = 0.0,
) -> Array:
    """State derivative of the cart-pendulum (SPEC §1).

    With generalised forces ``Q_p = force − b_c ṗ`` and ``Q_θ = −b_p θ̇``::

        U  = Q_p + m l θ̇² sinθ
        p̈  = ((4/3) U − m g sinθ cosθ − cosθ Q_θ / l) / ρ(θ)
        θ̈  = ((M+m) (g sinθ + Q_θ / (m l)) − cosθ U) / (l ρ(θ))

    Without friction these are paper eq. 27 with the sign of ``(4/3)U`` corrected. The
    regular-form perturbations enter as ``ẏ2 += δ2`` and ``θ̈ += δ4``, i.e.
    ``θ̈ += δ4`` and ``p̈ += δ2 − 4l δ4 / (3 cosθ)`` (SPEC §2, §4).

    Args:
        params: plant parameters.
        x: state ``(p, ṗ, θ, θ̇)``, shape ``(4,)``; θ is measured from upright [rad].
        force: total horizontal force on the cart [N] (control input plus disturbance).
        delta2: unmatched perturbation of ``ẏ2`` [m/s²].
        delta4: matched perturbation of ``θ̈`` [rad/s²].

    Returns:
        ``(ṗ, p̈, θ̇, θ̈)``, shape ``(4,)``.
    """
    x = jnp.asarray(x)
    _, p_dot, theta, theta_dot = x[0], x[1], x[2], x[3]
    M, m, l, g = params.M, params.m, params.l, params.g
    s, c = jnp.sin(theta), jnp.cos(theta)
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
    x = jnp.asarray(x)
    p_dot, theta, theta_dot = x[1], x[2], x[3]
    M, m, l, g = params.M, params.m, params.l, params.g
    c = jnp.cos(theta)
    kinetic = (
        0.5 * (M + m) * p_dot**2
        + m * l * c * p_dot * theta_dot
        + 2.0 / 3.0 * m * l**2 * theta_dot**2
    )
    return kinetic + m * g * l * c
