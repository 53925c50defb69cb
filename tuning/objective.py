"""The tuning objective: a differentiable settling-time surrogate plus control effort, for any
system.

Per scenario, on the transient window ``[0, t_on)`` (the whole run when the force starts
after ``T``), with ``T̃s(o)`` the soft settling time of output ``o`` (see
:mod:`bsmc_jax.metrics.accumulators`)::

    c = Σ_o w_o·T̃s(o) + w_E·energy + w_TV·TV(u) + w_os·Σ_o overshoot(o)

and over a batch ``J = agg(c) + w_div·(fraction diverged)`` with ``agg`` the mean or
``CVaR_α`` (the mean of the worst ``1 − α`` fraction). A run that has not settled gets about
``T − t_a``: finite, and still with a gradient. The settling and input accumulators are the
ones the batch metrics use, read out soft here and hard there.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from bsmc_jax import (
    InputAccumulator,
    Settling,
    SoftSettling,
    closed_loop,
    input_init,
    input_update,
    settling_hard,
    settling_init,
    settling_soft,
    settling_update,
)

AGGREGATES = ("mean", "cvar")


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights, bands, temperatures and aggregation of the tuning cost.

    Output weights and bands follow the system's outputs, in its order (for the
    cart-pendulum: the rod angle θ, then the cart position p).

    Attributes:
        w_outputs: weight of each output's settling-time surrogate [1/s].
        w_energy: weight of ``Σ u² dt`` [1/(input unit²·s)].
        w_tv: weight of the input's total variation (chattering) [1/input unit].
        w_overshoot: weight of the outputs' overshoot [1/output unit] (the largest
            excursion of sign opposite to the initial error).
        w_div: cost of one diverged scenario (times the diverged fraction).
        bands: absolute settling band of each output, in its unit (``b_abs``).
        tau_t: time temperature of the soft last exit [s].
        tau_e: band temperature (of ``log(|e|/b)``, dimensionless).
        aggregate: ``"mean"`` or ``"cvar"``.
        alpha: CVaR level (the worst ``1 − α`` fraction is averaged).
    """

    w_outputs: tuple[float, ...] = (1.0, 1.0)
    w_energy: float = 0.01
    w_tv: float = 0.0
    w_overshoot: float = 0.0
    w_div: float = 20.0
    bands: tuple[float, ...] = (0.01, 0.01)
    tau_t: float = 0.5
    tau_e: float = 0.05
    aggregate: str = "mean"
    alpha: float = 0.9

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "aggregate":
                continue
            vs = getattr(self, f.name)
            for v in vs if isinstance(vs, tuple) else (vs,):
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ValueError(f"objective {f.name} must be finite numbers, got {vs!r}")
                if f.name.startswith("w_") and v < 0:
                    raise ValueError(f"objective weight {f.name} must be >= 0, got {v}")
                if f.name in ("bands", "tau_t", "tau_e") and v <= 0:
                    raise ValueError(f"objective {f.name} must be > 0, got {vs}")
        if len(self.w_outputs) != len(self.bands):
            raise ValueError("objective: one weight and one band per output")
        if self.aggregate not in AGGREGATES:
            raise ValueError(
                f"unknown aggregate {self.aggregate!r}; expected 'mean' or 'cvar:ALPHA'"
            )
        if not 0 <= self.alpha < 1:
            raise ValueError(f"CVaR alpha must be in [0, 1), got {self.alpha}")

    @classmethod
    def for_system(cls, system: Any, **kwargs) -> Objective:
        """Defaults for ``system``: weight 1 and the output's own band for every output."""
        n = len(system.outputs)
        kwargs.setdefault("w_outputs", (1.0,) * n)
        kwargs.setdefault("bands", tuple(float(o.band) for o in system.outputs))
        return cls(**kwargs)

    def to_json(self, system: Any) -> dict:
        """Named by the outputs' states: ``w_theta``, ``band_theta``, ... for the cart-pendulum."""
        d = {}
        names = [system.state_names[o.state] for o in system.outputs]
        for n, w in zip(names, self.w_outputs, strict=True):
            d[f"w_{n}"] = w
        d |= {k: getattr(self, k) for k in ("w_energy", "w_tv", "w_overshoot", "w_div")}
        for n, b in zip(names, self.bands, strict=True):
            d[f"band_{n}"] = b
        d |= {k: getattr(self, k) for k in ("tau_t", "tau_e", "aggregate", "alpha")}
        return d

    @property
    def aggregate_label(self) -> str:
        return "mean" if self.aggregate == "mean" else f"cvar:{self.alpha:g}"


class ScenarioCost(NamedTuple):
    """Per-scenario parts of the objective, surrogate and hard side by side (one entry per
    output in ``soft_settling`` and ``settling``)."""

    cost: Array
    soft_settling: tuple[Array, ...]
    settling: tuple[Array, ...]  # hard; NaN if not settled
    energy: Array
    total_variation: Array
    max_abs_u: Array
    overshoot: Array  # Σ over outputs
    diverged: Array


class _Signal(NamedTuple):
    settle: Settling
    opp: Array  # largest excursion of sign opposite to e_a


def _signal_update(acc: _Signal, w, t_next, e, e_a, band, soft: SoftSettling) -> _Signal:
    return _Signal(
        settle=settling_update(acc.settle, w, t_next, jnp.abs(e), band, soft),
        opp=jnp.where(w, jnp.maximum(acc.opp, -jnp.sign(e_a) * e), acc.opp),
    )


class _Acc(NamedTuple):
    signals: tuple[_Signal, ...]
    u: InputAccumulator


def scenario_cost(
    controller,
    scenario,
    plant,
    limits,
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
    dtype = init.t_diverged.dtype
    x0 = init.x
    soft = SoftSettling(tau_t=objective.tau_t, tau_e=objective.tau_e, dt=dt)
    states = [o.state for o in plant.outputs]
    e_a = tuple(x0[i] for i in states)
    bands = tuple(
        jnp.maximum(0.02 * jnp.abs(e), b) for e, b in zip(e_a, objective.bands, strict=True)
    )
    zero = jnp.zeros((), dtype)
    acc0 = _Acc(
        signals=tuple(_Signal(settling_init(dtype, soft=True), zero) for _ in states),
        u=input_init(dtype),
    )

    def body(state, i):
        carry, acc = state
        carry, smp = step(carry, i)
        w = smp.t < scenario.t_on
        t_next = smp.t + dt
        acc = _Acc(
            signals=tuple(
                _signal_update(a, w, t_next, smp.x[j], ea, b, soft)
                for a, j, ea, b in zip(acc.signals, states, e_a, bands, strict=True)
            ),
            u=input_update(acc.u, smp.u, dt, jnp.array(True), i == 0),
        )
        return (carry, acc), None

    (carry, acc) = _checkpointed_scan(body, (init, acc0), n, segment)

    soft_ts = tuple(settling_soft(a.settle, soft) for a in acc.signals)
    overshoot = acc.signals[0].opp
    for a in acc.signals[1:]:
        overshoot = overshoot + a.opp
    cost = objective.w_outputs[0] * soft_ts[0]
    for w, st in zip(objective.w_outputs[1:], soft_ts[1:], strict=True):
        cost = cost + w * st
    cost = (
        cost
        + objective.w_energy * acc.u.energy
        + objective.w_tv * acc.u.tv
        + objective.w_overshoot * overshoot
    )
    return ScenarioCost(
        cost=cost,
        soft_settling=soft_ts,
        settling=tuple(settling_hard(a.settle, 0.0) for a in acc.signals),
        energy=acc.u.energy,
        total_variation=acc.u.tv,
        max_abs_u=acc.u.max_abs_u,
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
    soft = SoftSettling(tau_t=tau_t, tau_e=tau_e, dt=dt)
    e_a = e[0]
    band = jnp.maximum(0.02 * jnp.abs(e_a), b_abs)

    def body(acc, te):
        tk, ek = te
        return settling_update(acc, jnp.array(True), tk + dt, jnp.abs(ek), band, soft), None

    acc, _ = jax.lax.scan(body, settling_init(e.dtype, soft=True), (t, e))
    return settling_soft(acc, soft), settling_hard(acc, 0.0)
