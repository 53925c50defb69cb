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
    return _simulate(controller, scenario, plant, limits, n=n, dt=float(dt), mode=mode, k=decimate)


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


@functools.partial(jax.jit, static_argnames=("n", "dt", "mode", "k"))
def _simulate(controller, scenario, plant, limits, *, n: int, dt: float, mode: str, k: int):
    u_max, theta_max, p_max, coeff_min = limits
    x0 = jnp.asarray(scenario.x0)
    dtype = x0.dtype
    true_plant = scenario.plant(plant)

    def control(x: Array, t: Array) -> tuple[Array, ControlOutput]:
        out = controller(x, t)
        return jnp.clip(out.u, -u_max, u_max), out

    def rhs_held(u: Array) -> Callable[[Array, Array], Array]:
        return lambda t, x: cart_pole_dynamics(true_plant, x, u + scenario.force(t))

    def advance(carry: _Carry, t: Array, u: Array) -> tuple[Array, Array]:
        """RK4 step from the carry's state; returns the new state and a law-domain flag.

        ``u`` is the law at the step's start; continuous mode reuses it as the first stage."""
        f_held = rhs_held(u)
        if mode == "sampled":
            return rk4_step(f_held, t, carry.x, dt), jnp.array(True)
        oks = []

        def f(tt: Array, xx: Array) -> Array:
            u_stage, out = control(xx, tt)
            oks.append(out.ok)
            return cart_pole_dynamics(true_plant, xx, u_stage + scenario.force(tt))

        x_next = rk4_step(f, t, carry.x, dt, k1=f_held(t, carry.x))
        return x_next, jnp.all(jnp.stack(oks))

    def step(carry: _Carry, i: Array) -> tuple[_Carry, tuple]:
        t = i.astype(dtype) * dt
        u, out = control(carry.x, t)
        live = ~carry.diverged
        x_next, law_ok = advance(carry, t, u)
        bad = (
            ~jnp.all(jnp.isfinite(x_next))
            | ~law_ok
            | ~out.ok
            | (jnp.abs(x_next[2]) >= theta_max)
            | (jnp.abs(x_next[0]) >= p_max)
        )
        diverged = carry.diverged | bad
        x_new = jnp.where(diverged, carry.x, x_next)
        new_carry = _Carry(
            x=x_new,
            diverged=diverged,
            t_diverged=jnp.where(bad & live, t + dt, carry.t_diverged),
            min_abs_coeff=jnp.where(
                live, jnp.minimum(carry.min_abs_coeff, jnp.abs(out.coeff)), carry.min_abs_coeff
            ),
            max_abs_u_demand=jnp.where(
                live, jnp.maximum(carry.max_abs_u_demand, jnp.abs(out.u)), carry.max_abs_u_demand
            ),
        )
        return new_carry, _record(carry, t, u, out)

    def _record(carry: _Carry, t: Array, u: Array, out: ControlOutput) -> tuple:
        live = ~carry.diverged
        zero = jnp.zeros_like(u)
        return (
            t,
            carry.x,
            jnp.where(live, u, zero),
            jnp.where(live, out.s, jnp.zeros_like(out.s)),
            out.coeff,
        )

    def final_record(carry: _Carry, i: int) -> tuple:
        t = jnp.asarray(i, dtype=dtype) * dt
        u, out = control(carry.x, t)
        return _record(carry, t, u, out)

    init = _Carry(
        x=x0,
        diverged=jnp.array(False),
        t_diverged=jnp.asarray(jnp.inf, dtype=dtype),
        min_abs_coeff=jnp.asarray(jnp.inf, dtype=dtype),
        max_abs_u_demand=jnp.zeros((), dtype=dtype),
    )

    n_chunks, rem = divmod(n, k)
    # Rematerialise each step in reverse mode: O(steps) memory for the carry only, and a much
    # smaller program to compile than with every stage's residuals stored.
    step_ckpt = jax.checkpoint(step)

    def chunk(carry: _Carry, j: Array) -> tuple[_Carry, tuple]:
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
        last = final_record(carry, n)
    recs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), recs, last)
    t, x, u, s, coeff = recs
    singular = (carry.min_abs_coeff < coeff_min) | (carry.max_abs_u_demand > u_max)
    return Trajectory(
        t=t,
        x=x,
        u=u,
        s=s,
        coeff=coeff,
        diverged=carry.diverged,
        t_diverged=carry.t_diverged,
        singular=singular,
        min_abs_coeff=carry.min_abs_coeff,
        max_abs_u_demand=carry.max_abs_u_demand,
    )
