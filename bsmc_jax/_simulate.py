"""Closed-loop simulation: fixed-step RK4 in ``lax.scan`` (SPEC §5)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._controller import ControlOutput
from ._plant import CartPoleParams, cart_pole_dynamics
from ._scenario import Scenario

MODES = ("sampled", "continuous")

Controller = Callable[[Array, Array], ControlOutput]


class Trajectory(NamedTuple):
    """A simulated closed loop, sampled every ``decimate`` steps.

    Sample ``k`` holds the state at ``t[k]`` and the controller's output for that state;
    in sampled mode ``u[k]`` is the input held over the following step. After divergence the
    state stays frozen at its last admissible value and ``u``, ``s`` read 0.

    Attributes:
        t: sample times [s], shape ``(K,)``.
        x: states ``(p, ṗ, θ, θ̇)``, shape ``(K, 4)``.
        u: applied input [N] (after the actuator limit), shape ``(K,)``.
        s: sliding variables ``s1..s4``, shape ``(K, 4)``.
        coeff: coefficient of ``U`` in ``ṡ4``, shape ``(K,)``.
        diverged: the state left the admissible set (non-finite, ``|θ| ≥ θ_max``,
            ``|p| ≥ p_max``, or the law's domain).
        t_diverged: time of divergence [s]; ``inf`` if it did not diverge.
        singular: ``|coeff|`` fell below ``coeff_min`` or the demanded ``|u|`` exceeded
            ``u_max`` at some step.
        min_abs_coeff: smallest ``|coeff|`` seen before divergence.
        max_abs_u_demand: largest ``|u|`` demanded by the law (before saturation) [N].
    """

    t: Array
    x: Array
    u: Array
    s: Array
    coeff: Array
    diverged: Array
    t_diverged: Array
    singular: Array
    min_abs_coeff: Array
    max_abs_u_demand: Array


def rk4_step(
    f: Callable[[Array, Array], Array], t: Array, x: Array, dt: float, k1: Array | None = None
) -> Array:
    """One classical Runge–Kutta step of ``ẋ = f(t, x)``; ``k1 = f(t, x)`` may be passed in
    when the caller already has it."""
    k1 = f(t, x) if k1 is None else k1
    k2 = f(t + 0.5 * dt, x + 0.5 * dt * k1)
    k3 = f(t + 0.5 * dt, x + 0.5 * dt * k2)
    k4 = f(t + dt, x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class _Carry(NamedTuple):
    x: Array
    waves: tuple[Array, Array]  # (cos, sin) of the scenario's sinusoid angles at this step
    diverged: Array
    t_diverged: Array
    min_abs_coeff: Array
    max_abs_u_demand: Array


def num_steps(T: float, dt: float) -> int:
    """Number of steps of length ``dt`` in the horizon ``T``; raises unless ``T/dt`` is whole."""
    for name, v in (("T", T), ("dt", dt)):
        if not (isinstance(v, int | float | np.floating) and math.isfinite(v)):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        if v <= 0:
            raise ValueError(f"{name} must be > 0, got {v}")
    if dt > T:
        raise ValueError(f"dt = {dt} s is larger than the horizon T = {T} s")
    n = round(T / dt)
    if abs(n * dt - T) > 1e-9 * max(T, 1.0):
        raise ValueError(f"T = {T} s is not a whole number of steps dt = {dt} s ({T / dt:.4g})")
    return n


def simulate(
    controller: Controller,
    scenario: Scenario | None = None,
    *,
    T: float = 40.0,
    dt: float = 1e-3,
    mode: str = "sampled",
    decimate: int = 1,
    plant: CartPoleParams | None = None,
    u_max: float | Array = math.inf,
    theta_max: float | Array = 1.4,
    p_max: float | Array = 50.0,
    coeff_min: float | Array = 1e-3,
) -> Trajectory:
    """Simulate one scenario in closed loop with fixed-step RK4.

    Written for one scenario; ``jax.vmap`` over a batched :class:`Scenario` (and ``jax.jit``
    around it) works unchanged. ``T``, ``dt``, ``mode`` and ``decimate`` are static; the
    controller, the scenario, the plant and the limits are traced.

    Args:
        controller: maps ``(x, t)`` to a :class:`ControlOutput`, e.g. :class:`BSMC`.
        scenario: initial state, disturbance and plant errors (default: the paper's test).
        T: horizon [s]; must be a whole number of steps.
        dt: step [s].
        mode: ``"sampled"`` (zero-order hold, one law evaluation per step) or
            ``"continuous"`` (the law evaluated at every RK4 stage).
        decimate: keep every ``decimate``-th sample (the first is always kept).
        plant: nominal plant the scenario's errors apply to (default: nominal parameters).
        u_max: actuator limit [N]; the law's demand is clipped to ``±u_max``.
        theta_max: divergence threshold on ``|θ|`` [rad].
        p_max: divergence threshold on ``|p|`` [m].
        coeff_min: ``|coeff|`` below this flags a singular point of the law.

    Returns:
        A :class:`Trajectory` with ``num_steps(T, dt) // decimate + 1`` samples when
        ``decimate`` divides the number of steps.

    Example:
        >>> traj = simulate(BSMC(), paper_scenario(), T=40.0, dt=1e-3)
        >>> traj.x[-1]
    """
    n = num_steps(T, dt)
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
    if not isinstance(decimate, int) or decimate < 1:
        raise ValueError(f"decimate must be a positive integer, got {decimate!r}")
    scenario = Scenario() if scenario is None else scenario
    plant = CartPoleParams() if plant is None else plant
    _check_concrete_limits(scenario, theta_max)
    limits = (u_max, theta_max, p_max, coeff_min)
    return _simulate(
        controller,
        scenario,
        plant,
        limits,
        n=n,
        dt=float(dt),
        mode=mode,
        k=decimate,
        features=scenario_features(scenario),
    )


def _check_concrete_limits(scenario: Scenario, theta_max: Any) -> None:
    """Reject out-of-domain settings when they are concrete (they are not under a trace)."""
    try:
        th0 = np.asarray(scenario.x0)[..., 2]
        tmax = float(theta_max)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return
    if not 0 < tmax < 0.5 * math.pi:
        raise ValueError(f"theta_max must be in (0, π/2) rad, got {tmax}")
    if not np.all(np.isfinite(np.asarray(scenario.x0))):
        raise ValueError("initial state x0 is not finite")
    if np.any(np.abs(th0) >= tmax):
        raise ValueError(
            f"|theta0| = {np.max(np.abs(th0)):.4g} rad is outside the admissible set "
            f"|theta| < theta_max = {tmax:.4g} rad (the law needs |theta| < π/2)"
        )


class Sample(NamedTuple):
    """What one step shows: the state at ``t``, the input applied from ``t``, the controller's
    sliding variables and ``U`` coefficient, and whether the run was still live at ``t``."""

    t: Array
    x: Array
    u: Array
    s: Array
    coeff: Array
    live: Array


class Features(NamedTuple):
    """Static switches for the optional scenario terms (skipped when all zero, to save work)."""

    deltas: bool = True
    noise: bool = True


def scenario_features(scenario: Scenario) -> Features:
    """Which optional terms a concrete scenario (or batch) uses; all of them when traced."""
    try:
        deltas = bool(
            np.any(np.asarray(scenario.delta2_amp) != 0)
            or np.any(np.asarray(scenario.delta4_amp) != 0)
        )
        noise = bool(np.any(np.asarray(scenario.noise_std) != 0))
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return Features()
    return Features(deltas=deltas, noise=noise)


def closed_loop(
    controller: Controller,
    scenario: Scenario,
    plant: CartPoleParams,
    limits: tuple,
    *,
    dt: float,
    mode: str,
    features: Features,
) -> tuple[_Carry, Callable[[_Carry, Array], tuple[_Carry, Sample]], Callable]:
    """The closed loop of one scenario as a scan body.

    Returns ``(init, step, sample_at)``: ``step(carry, i)`` advances from step ``i`` to
    ``i + 1`` and returns the :class:`Sample` at step ``i``; ``sample_at(carry, i)`` is that
    sample without advancing (for the final one). Divergence freezes the state (SPEC §5).
    """
    u_max, theta_max, p_max, coeff_min = limits
    x0 = jnp.asarray(scenario.x0)
    dtype = x0.dtype
    true_plant = scenario.plant(plant)

    # The force wave and the δ terms are cos(ω t + α). A transcendental whose argument grows
    # with t costs far more inside the fused step than its count suggests (measured: the
    # forcing alone doubled a step's time), so the carry holds (cos, sin) of each angle at
    # the step's start and the stages' values come from exact rotations by ω·dt/2 and ω·dt.
    omega, alpha = scenario.sinusoids(features.deltas)
    omega, alpha = omega.astype(dtype), alpha.astype(dtype)
    rot_half = (jnp.cos(0.5 * dt * omega), jnp.sin(0.5 * dt * omega))
    rot_full = (jnp.cos(dt * omega), jnp.sin(dt * omega))

    def rotate(waves: tuple[Array, Array], rot: tuple[Array, Array]) -> tuple[Array, Array]:
        (c, s), (cr, sr) = waves, rot
        return c * cr - s * sr, s * cr + c * sr

    def rates(x: Array, u: Array, t: Array, cos_waves: Array) -> Array:
        force, d2, d4 = scenario.forcing(t, cos_waves)
        if features.deltas:
            return cart_pole_dynamics(true_plant, x, u + force, d2, d4)
        return cart_pole_dynamics(true_plant, x, u + force)

    def control(x: Array, t: Array, noise: Array | None) -> tuple[Array, ControlOutput]:
        out = controller(x if noise is None else x + noise, t)
        return jnp.clip(out.u, -u_max, u_max), out

    def advance(
        x: Array, t: Array, u: Array, noise: Array | None, waves: tuple[Array, Array]
    ) -> tuple[Array, Array, tuple[Array, Array]]:
        """RK4 step; returns the new state, whether the law stayed in its domain, and the
        sinusoids' (cos, sin) at the next step.

        ``u`` is the law at the step's start; continuous mode reuses it as the first stage
        and holds the step's measurement noise over its stages."""
        mid, end = rotate(waves, rot_half), rotate(waves, rot_full)
        cos_at = {0.0: waves[0], 0.5: mid[0], 1.0: end[0]}  # by stage offset / dt
        oks = []

        def f(tt: Array, xx: Array, offset: float) -> Array:
            if mode == "sampled":
                return rates(xx, u, tt, cos_at[offset])
            u_stage, out = control(xx, tt, noise)
            oks.append(out.ok)
            return rates(xx, u_stage, tt, cos_at[offset])

        k1 = rates(x, u, t, waves[0])
        h = 0.5 * dt
        k2 = f(t + h, x + h * k1, 0.5)
        k3 = f(t + h, x + h * k2, 0.5)
        k4 = f(t + dt, x + dt * k3, 1.0)
        x_next = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        # One Newton step towards cos² + sin² = 1 keeps rounding from growing the amplitude.
        c, s = end
        k = 1.5 - 0.5 * (c * c + s * s)
        law_ok = jnp.all(jnp.stack(oks)) if oks else jnp.array(True)
        return x_next, law_ok, (c * k, s * k)

    def evaluate(carry: _Carry, i: Array) -> tuple[Array, Array, ControlOutput, Array | None]:
        t = jnp.asarray(i).astype(dtype) * dt
        noise = scenario.measurement_noise(i, dtype) if features.noise else None
        u, out = control(carry.x, t, noise)
        return t, u, out, noise

    def sample(carry: _Carry, t: Array, u: Array, out: ControlOutput) -> Sample:
        live = ~carry.diverged
        return Sample(
            t=t,
            x=carry.x,
            u=jnp.where(live, u, jnp.zeros_like(u)),
            s=jnp.where(live, out.s, jnp.zeros_like(out.s)),
            coeff=out.coeff,
            live=live,
        )

    def step(carry: _Carry, i: Array) -> tuple[_Carry, Sample]:
        t, u, out, noise = evaluate(carry, i)
        live = ~carry.diverged
        x_next, law_ok, waves = advance(carry.x, t, u, noise, carry.waves)
        bad = (
            ~jnp.all(jnp.isfinite(x_next))
            | ~law_ok
            | ~out.ok
            | (jnp.abs(x_next[2]) >= theta_max)
            | (jnp.abs(x_next[0]) >= p_max)
        )
        diverged = carry.diverged | bad
        new_carry = _Carry(
            x=jnp.where(diverged, carry.x, x_next),
            waves=waves,
            diverged=diverged,
            t_diverged=jnp.where(bad & live, t + dt, carry.t_diverged),
            min_abs_coeff=jnp.where(
                live, jnp.minimum(carry.min_abs_coeff, jnp.abs(out.coeff)), carry.min_abs_coeff
            ),
            max_abs_u_demand=jnp.where(
                live, jnp.maximum(carry.max_abs_u_demand, jnp.abs(out.u)), carry.max_abs_u_demand
            ),
        )
        return new_carry, sample(carry, t, u, out)

    def sample_at(carry: _Carry, i: Array) -> Sample:
        t, u, out, _ = evaluate(carry, i)
        return sample(carry, t, u, out)

    init = _Carry(
        x=x0,
        waves=(jnp.cos(alpha), jnp.sin(alpha)),
        diverged=jnp.array(False),
        t_diverged=jnp.asarray(jnp.inf, dtype=dtype),
        min_abs_coeff=jnp.asarray(jnp.inf, dtype=dtype),
        max_abs_u_demand=jnp.zeros((), dtype=dtype),
    )
    return init, step, sample_at


def is_singular(carry: _Carry, limits: tuple) -> Array:
    u_max, _, _, coeff_min = limits
    return (carry.min_abs_coeff < coeff_min) | (carry.max_abs_u_demand > u_max)


@functools.partial(jax.jit, static_argnames=("n", "dt", "mode", "k", "features"))
def _simulate(
    controller, scenario, plant, limits, *, n: int, dt: float, mode: str, k: int, features
):
    init, step, sample_at = closed_loop(
        controller, scenario, plant, limits, dt=dt, mode=mode, features=features
    )
    # Rematerialise each step in reverse mode: O(steps) memory for the carry only, and a much
    # smaller program to compile than with every stage's residuals stored.
    step_ckpt = jax.checkpoint(step)
    n_chunks, rem = divmod(n, k)

    def chunk(carry: _Carry, j: Array) -> tuple[_Carry, Sample]:
        carry, recs = jax.lax.scan(step_ckpt, carry, j * k + jnp.arange(k))
        return carry, jax.tree.map(lambda r: r[0], recs)

    if k == 1:
        carry, recs = jax.lax.scan(step_ckpt, init, jnp.arange(n))
    else:
        carry, recs = jax.lax.scan(chunk, init, jnp.arange(n_chunks))
    if rem:
        carry, tail = jax.lax.scan(step_ckpt, carry, n_chunks * k + jnp.arange(rem))
        last = jax.tree.map(lambda r: r[0], tail)
    else:
        last = sample_at(carry, n)
    recs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), recs, last)
    return Trajectory(
        t=recs.t,
        x=recs.x,
        u=recs.u,
        s=recs.s,
        coeff=recs.coeff,
        diverged=carry.diverged,
        t_diverged=carry.t_diverged,
        singular=is_singular(carry, limits),
        min_abs_coeff=carry.min_abs_coeff,
        max_abs_u_demand=carry.max_abs_u_demand,
    )
