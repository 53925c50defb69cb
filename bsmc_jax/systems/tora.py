"""The TORA: translational oscillator with a rotational actuator.

A cart of mass ``M`` on a linear spring ``k`` carries a rotor of inertia ``I`` with a proof
mass ``m`` at eccentricity ``e``; the torque ``N`` on the rotor is the input. The motion is in
a horizontal plane (no gravity). State ``x = (x, ẋ, θ, θ̇)``: cart displacement [m], cart
velocity [m/s], rotor angle [rad], rotor rate [rad/s]. Equations of motion (Euler–Lagrange,
proof mass at ``(x + e sinθ, e cosθ)``)::

    (M + m) ẍ + m e (θ̈ cosθ − θ̇² sinθ) + k x = −b_x ẋ
    (I + m e²) θ̈ + m e ẍ cosθ = N − b_θ θ̇

with viscous cart damping ``b_x`` and rotor friction ``b_θ`` (plant only).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .. import fastmath as fm
from .base import System, unstack
from .catalog import TORA_ETA as TORA_ETA
from .catalog import TORA_GAMMA as TORA_GAMMA
from .catalog import ToraInfo

#: Largest ``|sin z1*|`` the saturated virtual control asks for.
SIN_MAX = 0.9


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ToraParams:
    """Physical parameters of the TORA (defaults: the TORA benchmark).

    Attributes:
        M: cart mass [kg].
        m: proof mass [kg].
        e: eccentricity of the proof mass [m].
        I: rotor inertia [kg·m²].
        k: spring stiffness [N/m].
        b_x: viscous cart damping [N·s/m].
        b_theta: viscous rotor friction [N·m·s/rad].
    """

    M: ArrayLike = 1.3608
    m: ArrayLike = 0.096
    e: ArrayLike = 0.0592
    I: ArrayLike = 2.175e-4
    k: ArrayLike = 186.3
    b_x: ArrayLike = 0.0
    b_theta: ArrayLike = 0.0


def tora_dynamics(
    params: ToraParams,
    x: ArrayLike,
    force: ArrayLike,
    delta2: ArrayLike = 0.0,
    delta4: ArrayLike = 0.0,
) -> Array:
    """State derivative of the TORA; ``force`` is the total torque on the rotor [N·m].

    With ``F = m e θ̇² sinθ − k x − b_x ẋ``, ``N' = N − b_θ θ̇`` and
    ``D = (M + m)(I + m e²) − (m e cosθ)²`` (> 0)::

        ẍ = ((I + m e²) F − m e cosθ N') / D       θ̈ = ((M + m) N' − m e cosθ F) / D

    The regular-form perturbations enter as ``θ̈ += δ4`` and
    ``ẍ += δ2 − m e cosθ δ4 / (M + m)``.
    """
    pos, vel, theta, theta_dot = unstack(x)
    P = params
    s, c = fm.sin(theta), fm.cos(theta)
    me = P.m * P.e
    J = P.I + me * P.e
    Mt = P.M + P.m
    inv_D = 1.0 / (Mt * J - (me * c) ** 2)
    F = me * theta_dot**2 * s - P.k * pos - P.b_x * vel
    N = force - P.b_theta * theta_dot
    x_ddot = (J * F - me * c * N) * inv_D + delta2 - me * c * delta4 / Mt
    theta_ddot = (Mt * N - me * c * F) * inv_D + delta4
    return jnp.stack([vel, x_ddot, theta_dot, theta_ddot])


def tora_energy(params: ToraParams, x: ArrayLike) -> Array:
    """``E = ½(M+m)ẋ² + m e cosθ ẋ θ̇ + ½(I + m e²) θ̇² + ½ k x²`` [J]."""
    pos, vel, theta, theta_dot = unstack(x)
    P = params
    return (
        0.5 * (P.M + P.m) * vel**2
        + P.m * P.e * fm.cos(theta) * vel * theta_dot
        + 0.5 * (P.I + P.m * P.e**2) * theta_dot**2
        + 0.5 * P.k * pos**2
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tora(ToraInfo, System):
    """The TORA in regular form, with ``μ = m e / (M + m)``::

        y1 = x + μ sinθ                y2 = ẋ + μ θ̇ cosθ
        z1 = θ                         z2 = θ̇
        ẏ2 = −a y1 + b sin z1,         a = k/(M+m),  b = k m e/(M+m)²
        θ̈  = F2(ξ) + G2(ξ) N,          G2 = (M+m)/D > 0

    The ``y2`` drift is a *sum* with a bounded range: ``b sin z1`` can supply at most ``b``,
    so ``−a y1 + b sin z1* = v`` has a solution only while ``|v + a y1| ≤ b``. The virtual
    control saturates inside the invertible range:

        z1* = asin(w_s),   w_s = S tanh(w / S),   w = (v + a y1)/b,   S = 0.9

    (smooth, so the law's derivatives exist; ``w_s ≈ w`` for small ``w``). Where it saturates
    the ``s2`` dynamics carry the remainder ``b (w_s − w)`` as a perturbation, and the design
    holds only near the origin: with the benchmark values ``a ≈ 128 s⁻²`` and ``b ≈ 0.50 m/s²``,
    the spring force alone exceeds what the rotor can cancel once ``|y1| > S b / a ≈ 3.5 mm``.
    Both variants are the same here (``z2`` does not enter the ``y2`` drift). The law is defined
    for every finite state.
    """

    params: ToraParams = dataclasses.field(default_factory=ToraParams)

    def dynamics(self, x, force, delta2=0.0, delta4=0.0) -> Array:
        return tora_dynamics(self.params, x, force, delta2, delta4)

    def energy(self, x: ArrayLike) -> Array:
        return tora_energy(self.params, x)

    @property
    def mu(self) -> Array:
        P = self.params
        return P.m * P.e / (P.M + P.m)

    @property
    def a(self) -> Array:
        return self.params.k / (self.params.M + self.params.m)

    @property
    def b(self) -> Array:
        return self.a * self.mu

    def to_regular(self, x: ArrayLike) -> Array:
        pos, vel, theta, theta_dot = unstack(x)
        mu = self.mu
        s, c = fm.sin(theta), fm.cos(theta)
        return jnp.stack([pos + mu * s, vel + mu * theta_dot * c, theta, theta_dot])

    def from_regular(self, xi: ArrayLike) -> Array:
        y1, y2, theta, theta_dot = unstack(xi)
        mu = self.mu
        s, c = fm.sin(theta), fm.cos(theta)
        return jnp.stack([y1 - mu * s, y2 - mu * theta_dot * c, theta, theta_dot])

    def y2_drift(self, xi) -> Array:
        return -self.a * xi[0] + self.b * fm.sin(xi[2])

    def virtual_control(self, xi, v: Array, z2_hat: Array) -> Array:
        w = (v + self.a * xi[0]) / self.b
        return fm.arcsin(SIN_MAX * jnp.tanh(w / SIN_MAX))

    def _parts(self, xi):
        P = self.params
        me = P.m * P.e
        c = fm.cos(xi[2])
        Mt = P.M + P.m
        D = Mt * (P.I + me * P.e) - (me * c) ** 2
        pos = xi[0] - self.mu * fm.sin(xi[2])
        F = me * xi[3] ** 2 * fm.sin(xi[2]) - P.k * pos
        return me, c, Mt, D, F

    def F2(self, xi) -> Array:
        me, c, _, D, F = self._parts(xi)
        return -me * c * F / D

    def G2(self, xi) -> Array:
        _, _, Mt, D, _ = self._parts(xi)
        return Mt / D

    def input_from_U(self, xi, U: Array) -> Array:
        return U
