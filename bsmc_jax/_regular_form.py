"""Regular-form interface (paper §3, eq. 6) and its cart-pendulum instance (SPEC §2, eqs. 28–29).

A system in regular form has coordinates ``ξ = (y1, y2, z1, z2)`` with::

    ẏ1 = y2        ẏ2 = F̃11(ξ) F̃12(z1) + δ2
    ż1 = z2        ż2 = F̃2(ξ) + G̃2(ξ) U + δ4

where ``U`` is the (possibly transformed) input. The BSMC law is written against this interface
only, so another underactuated system is added by writing one more subclass.
"""

from __future__ import annotations

import abc
import dataclasses

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._plant import CartPoleParams, rho


class RegularForm(abc.ABC):
    """A system the BSMC law can control. Subclasses are pytrees (frozen dataclasses)."""

    @abc.abstractmethod
    def to_regular(self, x: ArrayLike) -> Array:
        """Physical state ``x`` → regular coordinates ``ξ = (y1, y2, z1, z2)``."""

    @abc.abstractmethod
    def from_regular(self, xi: ArrayLike) -> Array:
        """Inverse of :meth:`to_regular`."""

    @abc.abstractmethod
    def F11(self, xi: Array) -> Array:
        """Factor ``F̃11`` of the ``ẏ2`` drift; must not vanish on the domain."""

    @abc.abstractmethod
    def F12(self, z1: Array) -> Array:
        """Factor ``F̃12(z1)`` of the ``ẏ2`` drift."""

    @abc.abstractmethod
    def F12_inv(self, w: Array) -> Array:
        """Inverse of :meth:`F12`."""

    @abc.abstractmethod
    def F2(self, xi: Array) -> Array:
        """Drift ``F̃2`` of ``ż2``."""

    @abc.abstractmethod
    def G2(self, xi: Array) -> Array:
        """Input gain ``G̃2`` of ``ż2``."""

    @abc.abstractmethod
    def input_from_U(self, xi: Array, U: Array) -> Array:
        """Physical input ``u`` that realises the regular-form input ``U``."""

    @abc.abstractmethod
    def in_domain(self, x: Array) -> Array:
        """Boolean: is ``x`` inside the domain where the map is a diffeomorphism?"""

    def drift(self, xi: Array) -> Array:
        """Nominal vector field at ``U = 0`` (δ = 0)."""
        return jnp.stack([xi[1], self.F11(xi) * self.F12(xi[2]), xi[3], self.F2(xi)])

    def input_direction(self, xi: Array) -> Array:
        """``∂ξ̇/∂U``: the vector field is ``drift(ξ) + input_direction(ξ)·U``."""
        zero = jnp.zeros_like(xi[0])
        return jnp.stack([zero, zero, zero, self.G2(xi)])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CartPoleRegularForm(RegularForm):
    """The cart-pendulum in regular form (SPEC §2), with the controller's nominal parameters.

    ::

        y1 = p + (4l/3) ln((1 + sinθ)/cosθ)      y2 = ṗ + 4l θ̇ / (3 cosθ)
        z1 = θ                                     z2 = θ̇
        F̃11 = Γ1(θ1, θ2) = g + 4 l θ2² / (3 cosθ1),   F̃12 = tan
        F̃2 = Γ2(θ1) = (M+m) g sinθ1 / (l ρ),       G̃2 = Υ2(θ1) = −cosθ1 / (l ρ)
        u  = U − m l θ2² sinθ1

    Valid on ``|θ| < π/2``.
    """

    params: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)

    def to_regular(self, x: ArrayLike) -> Array:
        x = jnp.asarray(x)
        p, p_dot, theta, theta_dot = x[0], x[1], x[2], x[3]
        l = self.params.l
        s, c = jnp.sin(theta), jnp.cos(theta)
        y1 = p + 4.0 * l / 3.0 * jnp.log((1.0 + s) / c)
        y2 = p_dot + 4.0 * l * theta_dot / (3.0 * c)
        return jnp.stack([y1, y2, theta, theta_dot])

    def from_regular(self, xi: ArrayLike) -> Array:
        xi = jnp.asarray(xi)
        y1, y2, theta, theta_dot = xi[0], xi[1], xi[2], xi[3]
        l = self.params.l
        s, c = jnp.sin(theta), jnp.cos(theta)
        p = y1 - 4.0 * l / 3.0 * jnp.log((1.0 + s) / c)
        p_dot = y2 - 4.0 * l * theta_dot / (3.0 * c)
        return jnp.stack([p, p_dot, theta, theta_dot])

    def Gamma1(self, theta1: Array, theta2: Array) -> Array:
        return self.params.g + 4.0 * self.params.l * theta2**2 / (3.0 * jnp.cos(theta1))

    def Gamma2(self, theta1: Array) -> Array:
        P = self.params
        return P.total_mass * P.g * jnp.sin(theta1) / (P.l * rho(P, theta1))

    def Upsilon2(self, theta1: Array) -> Array:
        P = self.params
        return -jnp.cos(theta1) / (P.l * rho(P, theta1))

    def F11(self, xi: Array) -> Array:
        return self.Gamma1(xi[2], xi[3])

    def F12(self, z1: Array) -> Array:
        return jnp.tan(z1)

    def F12_inv(self, w: Array) -> Array:
        return jnp.arctan(w)

    def F2(self, xi: Array) -> Array:
        return self.Gamma2(xi[2])

    def G2(self, xi: Array) -> Array:
        return self.Upsilon2(xi[2])

    def input_from_U(self, xi: Array, U: Array) -> Array:
        P = self.params
        return U - P.m * P.l * xi[3] ** 2 * jnp.sin(xi[2])

    def in_domain(self, x: Array) -> Array:
        return jnp.all(jnp.isfinite(x)) & (jnp.abs(x[2]) < 0.5 * jnp.pi)
