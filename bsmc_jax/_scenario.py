"""One simulation case: initial state, disturbance force and plant errors (SPEC §4)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ._plant import CartPoleParams

DISTURBANCE_PRESETS = ("paper", "none")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """A single scenario; a batch is the same pytree with a leading axis on every leaf.

    The disturbance force on the cart is ``A cos(ω t + φ)`` for ``t_on ≤ t ≤ t_off`` plus a
    constant ``bias``. Plant errors scale the true plant's ``M``, ``m``, ``l`` and add
    friction; the controller does not know them. The default is the paper's test:
    ``θ0 = 0.5 rad``, ``0.3 cos t`` on ``[20, 30] s``, nominal plant.

    Attributes:
        x0: initial state ``(p0, ṗ0, θ0, θ̇0)`` [m, m/s, rad, rad/s], shape ``(4,)``.
        amplitude: ``A`` [N].
        omega: ``ω`` [rad/s].
        phase: ``φ`` [rad].
        t_on: start of the force window [s].
        t_off: end of the force window [s].
        bias: constant force on the cart [N], always on.
        M_scale, m_scale, l_scale: true/nominal ratios of cart mass, rod mass, half-length.
        b_c: viscous cart friction of the true plant [N·s/m].
        b_p: viscous pivot friction of the true plant [N·m·s/rad].
    """

    x0: ArrayLike = dataclasses.field(default_factory=lambda: np.array([0.0, 0.0, 0.5, 0.0]))
    amplitude: ArrayLike = 0.3
    omega: ArrayLike = 1.0
    phase: ArrayLike = 0.0
    t_on: ArrayLike = 20.0
    t_off: ArrayLike = 30.0
    bias: ArrayLike = 0.0
    M_scale: ArrayLike = 1.0
    m_scale: ArrayLike = 1.0
    l_scale: ArrayLike = 1.0
    b_c: ArrayLike = 0.0
    b_p: ArrayLike = 0.0

    def force(self, t: ArrayLike) -> Array:
        """Disturbance force on the cart at time ``t`` [N]."""
        on = (t >= self.t_on) & (t <= self.t_off)
        wave = self.amplitude * jnp.cos(self.omega * t + self.phase)
        return jnp.where(on, wave, jnp.zeros_like(wave)) + self.bias

    def plant(self, nominal: CartPoleParams) -> CartPoleParams:
        """The true plant of this scenario."""
        return nominal.perturbed(self.M_scale, self.m_scale, self.l_scale, self.b_c, self.b_p)


def paper_scenario(
    theta0: float = 0.5,
    p0: float = 0.0,
    p_dot0: float = 0.0,
    theta_dot0: float = 0.0,
    disturbance: str = "paper",
) -> Scenario:
    """The paper's test case, or the same start with no disturbance (``disturbance="none"``)."""
    if disturbance not in DISTURBANCE_PRESETS:
        raise ValueError(
            f"unknown disturbance preset {disturbance!r}; expected one of {DISTURBANCE_PRESETS}"
        )
    x0 = np.array([p0, p_dot0, theta0, theta_dot0], dtype=np.float64)
    if disturbance == "none":
        return Scenario(x0=x0, amplitude=0.0, t_on=np.inf, t_off=np.inf)
    return Scenario(x0=x0)
