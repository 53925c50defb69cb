"""The overhead crane: a trolley with a point-mass load on a massless rigid rope.

State ``x = (p, ṗ, φ, φ̇)``: trolley position [m], trolley velocity [m/s], swing angle from
the downward vertical [rad], swing rate [rad/s]. Input ``u``: horizontal force on the trolley
[N]. Equations of motion (Euler–Lagrange, load at ``(p + l sinφ, −l cosφ)``)::

    (M + m) p̈ + m l (φ̈ cosφ − φ̇² sinφ) = u − b_c ṗ
    l φ̈ + p̈ cosφ + g sinφ = −b_p φ̇ / (m l)

with viscous trolley friction ``b_c`` and rope-pivot damping ``b_p`` (plant only).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .. import fastmath as fm
from .base import System, TanProduct, unstack
from .catalog import CRANE_ETA as CRANE_ETA
from .catalog import CRANE_GAMMA as CRANE_GAMMA
from .catalog import CraneInfo


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CraneParams:
    """Physical parameters of the overhead crane.

    Attributes:
        M: trolley mass [kg].
        m: load mass [kg].
        l: rope length [m].
        g: gravitational acceleration [m/s²].
        b_c: viscous trolley friction [N·s/m].
        b_p: viscous damping at the rope pivot [N·m·s/rad].
    """

    M: ArrayLike = 1.0
    m: ArrayLike = 0.5
    l: ArrayLike = 1.0
    g: ArrayLike = 9.8
    b_c: ArrayLike = 0.0
    b_p: ArrayLike = 0.0


def crane_dynamics(
    params: CraneParams,
    x: ArrayLike,
    force: ArrayLike,
    delta2: ArrayLike = 0.0,
    delta4: ArrayLike = 0.0,
) -> Array:
    """State derivative of the crane.

    With ``U = u − b_c ṗ + m l φ̇² sinφ``, ``R = −g sinφ − b_p φ̇ / (m l)`` and
    ``ρ = M + m sin²φ`` (> 0 for every φ)::

        p̈ = (U − m cosφ R) / ρ          φ̈ = ((M + m) R − cosφ U) / (l ρ)

    The regular-form perturbations enter as ``φ̈ += δ4`` and ``p̈ += δ2 − l δ4 / cosφ``.

    Args:
        params: plant parameters.
        x: state ``(p, ṗ, φ, φ̇)``, shape ``(4,)``.
        force: total horizontal force on the trolley [N].
        delta2: unmatched perturbation of ``ẏ2`` [m/s²].
        delta4: matched perturbation of ``φ̈`` [rad/s²].
    """
    _, p_dot, phi, phi_dot = unstack(x)
    M, m, l, g = params.M, params.m, params.l, params.g
    s, c = fm.sin(phi), fm.cos(phi)
    inv_r = 1.0 / (M + m * s * s)
    U = force - params.b_c * p_dot + m * l * phi_dot**2 * s
    R = -g * s - params.b_p * phi_dot / (m * l)
    p_ddot = (U - m * c * R) * inv_r + delta2 - l * delta4 / c
    phi_ddot = ((M + m) * R - c * U) * inv_r / l + delta4
    return jnp.stack([p_dot, p_ddot, phi_dot, phi_ddot])


def crane_energy(params: CraneParams, x: ArrayLike) -> Array:
    """``E = ½(M+m)ṗ² + m l cosφ ṗ φ̇ + ½ m l² φ̇² − m g l cosφ`` [J]."""
    _, p_dot, phi, phi_dot = unstack(x)
    M, m, l, g = params.M, params.m, params.l, params.g
    c = fm.cos(phi)
    return (
        0.5 * (M + m) * p_dot**2
        + m * l * c * p_dot * phi_dot
        + 0.5 * m * l**2 * phi_dot**2
        - (m * g * l * c)
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Crane(CraneInfo, TanProduct, System):
    """The overhead crane and its regular form::

        y1 = p + l ln((1 + sinφ)/cosφ)           y2 = ṗ + l φ̇ / cosφ
        z1 = φ                                     z2 = φ̇
        ẏ2 = Γ1(φ, φ̇) tanφ,      Γ1 = −g + l φ̇² / cosφ
        φ̈  = Γ2(φ) + Υ2(φ) U,    Γ2 = −(M+m) g sinφ / (l ρ),   Υ2 = −cosφ / (l ρ)
        u  = U − m l φ̇² sinφ,    ρ = M + m sin²φ

    (``d/dφ ln((1 + sinφ)/cosφ) = 1/cosφ``, so ``ẏ1 = y2``; with ``l φ̈ = −p̈ cosφ − g sinφ``,
    ``ẏ2 = p̈ + l φ̈/cosφ + l φ̇² sinφ/cos²φ`` has no ``p̈``, hence no input.) The virtual
    control is ``φ* = atan(v / Γ̂1)``, ``Γ̂1 = Γ1(φ, ẑ2)``; with the ``"exact"`` variant
    ``Γ̂1 = −g`` never vanishes, while the ``"paper"`` variant's ``Γ̂1`` passes through 0 where
    ``l φ̇² = g cosφ``, so ``"exact"`` is the crane's default. Valid on ``|φ| < π/2``.
    """

    params: CraneParams = dataclasses.field(default_factory=CraneParams)

    def dynamics(self, x, force, delta2=0.0, delta4=0.0) -> Array:
        return crane_dynamics(self.params, x, force, delta2, delta4)

    def energy(self, x: ArrayLike) -> Array:
        return crane_energy(self.params, x)

    def to_regular(self, x: ArrayLike) -> Array:
        p, p_dot, phi, phi_dot = unstack(x)
        l = self.params.l
        s, c = fm.sin(phi), fm.cos(phi)
        return jnp.stack([p + l * fm.log((1.0 + s) / c), p_dot + l * phi_dot / c, phi, phi_dot])

    def from_regular(self, xi: ArrayLike) -> Array:
        y1, y2, phi, phi_dot = unstack(xi)
        l = self.params.l
        s, c = fm.sin(phi), fm.cos(phi)
        return jnp.stack([y1 - l * fm.log((1.0 + s) / c), y2 - l * phi_dot / c, phi, phi_dot])

    def Gamma1(self, phi: Array, phi_dot: Array) -> Array:
        return -self.params.g + self.params.l * phi_dot**2 / fm.cos(phi)

    def _rho(self, phi: Array) -> Array:
        s = fm.sin(phi)
        return self.params.M + self.params.m * s * s

    def F2(self, xi) -> Array:
        P = self.params
        return -(P.M + P.m) * P.g * fm.sin(xi[2]) / (P.l * self._rho(xi[2]))

    def G2(self, xi) -> Array:
        return -fm.cos(xi[2]) / (self.params.l * self._rho(xi[2]))

    def input_from_U(self, xi, U: Array) -> Array:
        P = self.params
        return U - P.m * P.l * xi[3] ** 2 * fm.sin(xi[2])
