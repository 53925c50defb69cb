"""The tuning objective (SPEC §7): a differentiable settling-time surrogate plus control effort.

Per scenario, on the transient window ``[0, t_on)`` (the whole run when the force starts
after ``T``)::

    c = w_θ·T̃s(θ) + w_p·T̃s(p) + w_E·energy + w_TV·TV(u) + w_os·(overshoot(θ) + overshoot(p))

and over a batch ``J = agg(c) + w_div·(fraction diverged)`` with ``agg`` the mean or
``CVaR_α`` (the mean of the worst ``1 − α`` fraction).

The surrogate ``T̃s`` is a soft last-exit time. The hard settling time of SPEC §6 is
``t_{j+1} − t_a`` for the last sample ``j`` with ``|e_j| > b``. With ``o_k = 1`` for a sample
outside the band the sum ``Σ_k o_k (exp((t_{k+1} − t_a)/τ_t) − exp((t_k − t_a)/τ_t))``
telescopes to ``exp((t_{j+1} − t_a)/τ_t) − 1`` when the samples outside the band are the
first ``j + 1``, so::

    T̃s = τ_t · log(1 + Σ_k σ_k (exp((t_{k+1} − t_a)/τ_t) − exp((t_k − t_a)/τ_t)))

equals the hard settling time for any ``τ_t`` once ``σ_k`` is the hard indicator; with
re-entries it lies between the first and the last exit, tending to the last as ``τ_t → 0``.
The soft indicator is ``σ_k = σ(log(|e_k|/b)/τ_e)`` (``(|e|/b)^(1/τ_e)`` near 0, so samples
deep inside the band weigh nothing however late they come). As ``τ_t, τ_e → 0`` the
surrogate tends to the hard value (0 when the signal never leaves the band); a run that has
not settled gets about ``T − t_a``: finite, and still with a gradient. The sum is kept as a
running log-sum-exp in the scan: O(1) memory per scenario.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from bsmc_jax._simulate import closed_loop

AGGREGATES = ("mean", "cvar")


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights, bands, temperatures and aggregation of the tuning cost.

    Attributes:
        w_theta: weight of the settling-time surrogate of ``θ`` [1/s].
        w_p: weight of the settling-time surrogate of ``p`` [1/s].
        w_energy: weight of ``Σ u² dt`` [1/(N²·s)].
        w_tv: weight of the input's total variation (chattering) [1/N].
        w_overshoot: weight of the overshoot of ``θ`` [1/rad] and ``p`` [1/m] (the largest
            excursion of sign opposite to the initial error).
        w_div: cost of one diverged scenario (times the diverged fraction).
        band_theta: absolute settling band of ``θ`` [rad] (SPEC §6 ``b_abs``).
        band_p: absolute settling band of ``p`` [m].
        tau_t: time temperature of the soft last exit [s].
        tau_e: band temperature (of ``log(|e|/b)``, dimensionless).
        aggregate: ``"mean"`` or ``"cvar"``.
        alpha: CVaR level (the worst ``1 − α`` fraction is averaged).
    """

    w_theta: float = 1.0
    w_p: float = 1.0
    w_energy: float = 0.01
    w_tv: float = 0.0
    w_overshoot: float = 0.0
    w_div: float = 20.0
    band_theta: float = 0.01
    band_p: float = 0.01
    tau_t: float = 0.5
    tau_e: float = 0.05
    aggregate: str = "mean"
    alpha: float = 0.9

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "aggregate":
                continue
            v = getattr(self, f.name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"objective {f.name} must be a finite number, got {v!r}")
            if f.name.startswith("w_") and v < 0:
                raise ValueError(f"objective weight {f.name} must be >= 0, got {v}")
        for name in ("band_theta", "band_p", "tau_t", "tau_e"):
            if getattr(self, name) <= 0:
                raise ValueError(f"objective {name} must be > 0, got {getattr(self, name)}")
        if self.aggregate not in AGGREGATES:
            raise ValueError(
                f"unknown aggregate {self.aggregate!r}; expected 'mean' or 'cvar:ALPHA'"
            )
        if not 0 <= self.alpha < 1:
            raise ValueError(f"CVaR alpha must be in [0, 1), got {self.alpha}")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def aggregate_label(self) -> str:
        return "mean" if self.aggregate == "mean" else f"cvar:{self.alpha:g}"


class ScenarioCost(NamedTuple):
    """Per-scenario parts of the objective, surrogate and hard (SPEC §6) side by side."""

    cost: Array
    soft_settling_theta: Array
    soft_settling_p: Array
    settling_theta: Array  # hard; NaN if not settled
    settling_p: Array
    energy: Array
    total_variation: Array
    max_abs_u: Array
    overshoot: Array  # overshoot(θ) + overshoot(p)
    diverged: Array


class _Soft(NamedTuple):
    lse: Array  # log Σ σ_k (exp(t_{k+1}/τ_t) − exp(t_k/τ_t)), t_a = 0
    t_after_out: Array  # hard: t_{j+1} of the last sample outside the band
    last_out: Array
    opp: Array  # largest excursion of sign opposite to e_a


def _signal_init(dtype) -> _Soft:
    z = jnp.zeros((), dtype)
    return _Soft(lse=jnp.asarray(-jnp.inf, dtype), t_after_out=z, last_out=jnp.array(False), opp=z)


def _signal_update(
    acc: _Soft, w: Array, t: Array, dt: float, e: Array, e_a: Array, band: Array, obj: Objective
) -> _Soft:
    a = jnp.abs(e)
    tiny = jnp.asarray(1e-30, a.dtype) * band
    log_out = jax.nn.log_sigmoid(jnp.log(jnp.maximum(a, tiny) / band) / obj.tau_e)
    # log(exp(t_{k+1}/τ) − exp(t_k/τ)) = t_{k+1}/τ + log(1 − exp(−dt/τ)).
    log_inc = log_out + (t + dt) / obj.tau_t + math.log(-math.expm1(-dt / obj.tau_t))
    out = a > band
    return _Soft(
        lse=jnp.where(w, jnp.logaddexp(acc.lse, log_inc), acc.lse),
        t_after_out=jnp.where(w & out, t + dt, acc.t_after_out),
        last_out=jnp.where(w, out, acc.last_out),
        opp=jnp.where(w, jnp.maximum(acc.opp, -jnp.sign(e_a) * e), acc.opp),
    )


class _Acc(NamedTuple):
    theta: _Soft
    p: _Soft
    energy: Array
    tv: Array
    max_abs_u: Array
    u_prev: Array


def scenario_cost(
    controller,
    scenario,
    plant,
    limits: tuple,
    objective: Objective,
    *,
    n: int,
    dt: float,
    mode: str,
    features,
    segment: int | None = None,
) -> ScenarioCost:
    """Simulate one scenario and return its cost parts; traceable, ``vmap`` it over a batch.

    The scan body is rematerialised in reverse mode (``jax.checkpoint``), so a gradient keeps
    only the per-step carry, O(steps) per scenario. With ``segment = S`` the steps are also
    grouped in checkpointed segments of ``S``: a gradient then stores ``N/S + S`` carries
    instead of ``N``, for one more forward pass.
    """
    init, step, _ = closed_loop(
        controller, scenario, plant, limits, dt=dt, mode=mode, features=features
    )
    dtype = init.x.dtype
    x0 = init.x
    e_a = (x0[2], x0[0])
    bands = (
        jnp.maximum(0.02 * jnp.abs(e_a[0]), objective.band_theta),
        jnp.maximum(0.02 * jnp.abs(e_a[1]), objective.band_p),
    )
    zero = jnp.zeros((), dtype)
    acc0 = _Acc(
        theta=_signal_init(dtype),
        p=_signal_init(dtype),
        energy=zero,
        tv=zero,
        max_abs_u=zero,
        u_prev=zero,
    )

    def body(state, i):
        carry, acc = state
        carry, smp = step(carry, i)
        w = smp.t < scenario.t_on
        u = smp.u
        acc = _Acc(
            theta=_signal_update(acc.theta, w, smp.t, dt, smp.x[2], e_a[0], bands[0], objective),
            p=_signal_update(acc.p, w, smp.t, dt, smp.x[0], e_a[1], bands[1], objective),
            energy=acc.energy + u * u * dt,
            tv=acc.tv + jnp.where(i > 0, jnp.abs(u - acc.u_prev), zero),
            max_abs_u=jnp.maximum(acc.max_abs_u, jnp.abs(u)),
            u_prev=u,
        )
        return (carry, acc), None

    (carry, acc) = _checkpointed_scan(body, (init, acc0), n, segment)

    def soft(s: _Soft) -> Array:
        return objective.tau_t * jax.nn.softplus(s.lse)

    def hard(s: _Soft) -> Array:
        return jnp.where(s.last_out, jnp.nan, s.t_after_out)

    st, sp = soft(acc.theta), soft(acc.p)
    overshoot = acc.theta.opp + acc.p.opp
    cost = (
        objective.w_theta * st
        + objective.w_p * sp
        + objective.w_energy * acc.energy
        + objective.w_tv * acc.tv
        + objective.w_overshoot * overshoot
    )
    return ScenarioCost(
        cost=cost,
        soft_settling_theta=st,
        soft_settling_p=sp,
        settling_theta=hard(acc.theta),
        settling_p=hard(acc.p),
        energy=acc.energy,
        total_variation=acc.tv,
        max_abs_u=acc.max_abs_u,
        overshoot=overshoot,
        diverged=carry.diverged,
    )


def _checkpointed_scan(body, state, n: int, segment: int | None):
    step = jax.checkpoint(body)
    if not segment or segment >= n:
        return jax.lax.scan(step, state, jnp.arange(n))[0]
    n_seg, rem = divmod(n, segment)

    @jax.checkpoint
    def seg(st, j):
        return jax.lax.scan(step, st, j * segment + jnp.arange(segment))[0], None

    state, _ = jax.lax.scan(seg, state, jnp.arange(n_seg))
    if rem:
        state, _ = jax.lax.scan(step, state, n_seg * segment + jnp.arange(rem))
    return state


def aggregate(costs: Array, diverged: Array, objective: Objective) -> Array:
    """``J = agg(costs) + w_div · mean(diverged)`` over the batch axis."""
    if objective.aggregate == "mean":
        agg = jnp.mean(costs)
    else:
        k = max(1, math.ceil((1.0 - objective.alpha) * costs.shape[0]))
        agg = jnp.mean(jax.lax.top_k(costs, k)[0])
    return agg + objective.w_div * jnp.mean(diverged.astype(costs.dtype))


def soft_settling_time(
    t: Array, e: Array, dt: float, b_abs: float, tau_t: float, tau_e: float
) -> tuple[Array, Array]:
    """``(surrogate, hard)`` settling time of a stored signal ``e`` sampled at ``t``
    (window starting at ``t[0] = 0``), by the same running update the tuner's scan uses."""
    obj = Objective(tau_t=tau_t, tau_e=tau_e)
    e_a = e[0]
    band = jnp.maximum(0.02 * jnp.abs(e_a), b_abs)

    def body(acc, te):
        tk, ek = te
        return _signal_update(acc, jnp.array(True), tk, dt, ek, e_a, band, obj), None

    acc, _ = jax.lax.scan(body, _signal_init(e.dtype), (t, e))
    soft = tau_t * jax.nn.softplus(acc.lse)
    return soft, jnp.where(acc.last_out, jnp.nan, acc.t_after_out)
