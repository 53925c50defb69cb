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

#: Number of sinusoids in each of δ2(t) and δ4(t).
N_DELTA_TERMS = 2


def _zeros(n: int):
    return dataclasses.field(default_factory=lambda: np.zeros(n))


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
        delta2_amp, delta2_omega, delta2_phase: ``δ2(t) = Σ a_i sin(ω_i t + φ_i)``, the
            unmatched term added to ``ẏ2`` [m/s²], shape ``(N_DELTA_TERMS,)`` each.
        delta4_amp, delta4_omega, delta4_phase: ``δ4(t)``, the matched term added to
            ``θ̇2 = θ̈`` [rad/s²].
        noise_std: standard deviation of Gaussian measurement noise on ``(p, ṗ, θ, θ̇)`` as
            seen by the controller, shape ``(4,)``; the plant is not affected.
        key: raw PRNG key data (``jax.random.key_data``) for this scenario's noise, shape
            ``(2,)`` uint32.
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
    delta2_amp: ArrayLike = _zeros(N_DELTA_TERMS)
    delta2_omega: ArrayLike = _zeros(N_DELTA_TERMS)
    delta2_phase: ArrayLike = _zeros(N_DELTA_TERMS)
    delta4_amp: ArrayLike = _zeros(N_DELTA_TERMS)
    delta4_omega: ArrayLike = _zeros(N_DELTA_TERMS)
    delta4_phase: ArrayLike = _zeros(N_DELTA_TERMS)
    noise_std: ArrayLike = _zeros(4)
    key: ArrayLike = dataclasses.field(default_factory=lambda: np.zeros(2, np.uint32))

    def force(self, t: ArrayLike) -> Array:
        """Disturbance force on the cart at time ``t`` [N]."""
        on = (t >= self.t_on) & (t <= self.t_off)
        wave = self.amplitude * jnp.cos(self.omega * t + self.phase)
        return jnp.where(on, wave, jnp.zeros_like(wave)) + self.bias

    def deltas(self, t: ArrayLike) -> tuple[Array, Array]:
        """``(δ2(t), δ4(t))``: the regular-form perturbations of SPEC §4 at time ``t``."""

        def series(a, w, ph):
            return jnp.sum(jnp.asarray(a) * jnp.sin(jnp.asarray(w) * t + jnp.asarray(ph)))

        return (
            series(self.delta2_amp, self.delta2_omega, self.delta2_phase),
            series(self.delta4_amp, self.delta4_omega, self.delta4_phase),
        )

    def sinusoids(self, deltas: bool = True) -> tuple[Array, Array]:
        """Frequencies and initial angles of the scenario's sinusoids, each written as
        ``cos(ω t + α)``: the force wave first, then (if ``deltas``) the δ2 and δ4 terms
        (``sin(ω t + φ) = cos(ω t + φ − π/2)``). Shapes ``(K,)``; see :meth:`forcing`."""
        omegas = [jnp.reshape(jnp.asarray(self.omega), (1,))]
        angles = [jnp.reshape(jnp.asarray(self.phase), (1,))]
        if deltas:
            for w, ph in (
                (self.delta2_omega, self.delta2_phase),
                (self.delta4_omega, self.delta4_phase),
            ):
                omegas.append(jnp.asarray(w))
                angles.append(jnp.asarray(ph) - 0.5 * jnp.pi)
        return jnp.concatenate(omegas), jnp.concatenate(angles)

    def forcing(self, t: ArrayLike, waves: Array) -> tuple[Array, Array, Array]:
        """``(force(t), δ2(t), δ4(t))`` given ``waves = cos(ω t + α)`` of :meth:`sinusoids`
        (with the δ terms, or only the force wave, in which case δ2 = δ4 = 0). Lets the
        simulator advance the sinusoids by exact rotations instead of calling ``cos``."""
        on = (t >= self.t_on) & (t <= self.t_off)
        wave = self.amplitude * waves[0]
        force = jnp.where(on, wave, jnp.zeros_like(wave)) + self.bias
        if waves.shape[0] == 1:
            zero = jnp.zeros_like(force)
            return force, zero, zero
        n = N_DELTA_TERMS
        d2 = jnp.sum(jnp.asarray(self.delta2_amp) * waves[1 : 1 + n])
        d4 = jnp.sum(jnp.asarray(self.delta4_amp) * waves[1 + n : 1 + 2 * n])
        return force, d2, d4

    def measurement_noise(self, step: ArrayLike, dtype) -> Array:
        """Noise on the state seen by the controller at integration step ``step``; the same
        step always gets the same noise, so a scenario replays exactly."""
        k = jax.random.fold_in(jax.random.wrap_key_data(jnp.asarray(self.key, jnp.uint32)), step)
        return jnp.asarray(self.noise_std, dtype) * jax.random.normal(k, (4,), dtype)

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
