"""One simulation case: initial state, disturbance force, plant errors, noise."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

#: Number of sinusoids in each of δ2(t) and δ4(t).
N_DELTA_TERMS = 2


def _zeros(n: int):
    return dataclasses.field(default_factory=lambda: np.zeros(n))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """A single scenario; a batch is the same pytree with a leading axis on every leaf.

    The disturbance on the actuated coordinate (a force [N] or a torque [N·m], the unit of the
    system's input) is ``A cos(ω t + φ)`` for ``t_on ≤ t ≤ t_off`` plus a constant ``bias``.
    Plant errors (``errors``, named by the system, e.g. ``{"M_scale": 1.1, "b_c": 0.05}`` for
    the cart-pendulum; a missing name is neutral) change the true plant; the controller does
    not know them. A system's default scenario comes from
    :meth:`~bsmc_jax.Scenario.default_for`.

    Attributes:
        x0: initial state in the system's state order, shape ``(4,)``.
        amplitude: ``A`` [input unit].
        omega: ``ω`` [rad/s].
        phase: ``φ`` [rad].
        t_on: start of the force window [s].
        t_off: end of the force window [s].
        bias: constant disturbance [input unit], always on.
        errors: plant-parameter errors by name (the system's ``errors``).
        delta2_amp, delta2_omega, delta2_phase: ``δ2(t) = Σ a_i sin(ω_i t + φ_i)``, the
            unmatched term added to ``ẏ2`` [m/s²], shape ``(N_DELTA_TERMS,)`` each.
        delta4_amp, delta4_omega, delta4_phase: ``δ4(t)``, the matched term added to
            ``ż2`` [rad/s²].
        noise_std: standard deviation of Gaussian measurement noise on each state as seen
            by the controller, shape ``(4,)``; the plant is not affected.
        key: raw PRNG key data (``jax.random.key_data``) for this scenario's noise, shape
            ``(2,)`` uint32.
    """

    x0: ArrayLike = None
    amplitude: ArrayLike = 0.3
    omega: ArrayLike = 1.0
    phase: ArrayLike = 0.0
    t_on: ArrayLike = 20.0
    t_off: ArrayLike = 30.0
    bias: ArrayLike = 0.0
    errors: dict[str, ArrayLike] = dataclasses.field(default_factory=dict)
    delta2_amp: ArrayLike = _zeros(N_DELTA_TERMS)
    delta2_omega: ArrayLike = _zeros(N_DELTA_TERMS)
    delta2_phase: ArrayLike = _zeros(N_DELTA_TERMS)
    delta4_amp: ArrayLike = _zeros(N_DELTA_TERMS)
    delta4_omega: ArrayLike = _zeros(N_DELTA_TERMS)
    delta4_phase: ArrayLike = _zeros(N_DELTA_TERMS)
    noise_std: ArrayLike = _zeros(4)
    key: ArrayLike = dataclasses.field(default_factory=lambda: np.zeros(2, np.uint32))

    @classmethod
    def default_for(cls, system, disturbance: str | None = None, **overrides) -> Scenario:
        """``system``'s default scenario (initial state and disturbance preset)."""
        kw = system.default_scenario_kwargs(disturbance)
        kw.update(overrides)
        return cls(**kw)

    def with_initial_states(self, x0s: ArrayLike) -> Scenario:
        """A batch: this scenario once per row of ``x0s`` (shape ``(B, 4)``), e.g. a grid of
        initial states for a region-of-attraction map."""
        x0s = np.asarray(x0s)
        B = x0s.shape[0]
        batch = jax.tree.map(lambda v: np.broadcast_to(np.asarray(v), (B, *np.shape(v))), self)
        return dataclasses.replace(batch, x0=x0s)

    def force(self, t: ArrayLike) -> Array:
        """Disturbance on the actuated coordinate at time ``t``."""
        on = (t >= self.t_on) & (t <= self.t_off)
        wave = self.amplitude * jnp.cos(self.omega * t + self.phase)
        return jnp.where(on, wave, jnp.zeros_like(wave)) + self.bias

    def deltas(self, t: ArrayLike) -> tuple[Array, Array]:
        """``(δ2(t), δ4(t))``: the regular-form perturbations at time ``t``."""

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

    def plant(self, nominal):
        """The true plant of this scenario: ``nominal`` (a System) with its errors applied."""
        return nominal.perturbed(self.errors)
