"""Running accumulators over the closed loop's sample stream, each written once and read two
ways: a hard readout (the batch metrics) and, for settling, a soft one (the tuning objective).

Settling time (hard): ``t_{j+1} − t_a`` for the last sample ``j`` outside the band, 0 if none,
NaN if the last sample is outside. Soft: with ``o_k = 1`` for a sample outside the band the sum
``Σ_k o_k (exp((t_{k+1} − t_a)/τ_t) − exp((t_k − t_a)/τ_t))`` telescopes to
``exp((t_{j+1} − t_a)/τ_t) − 1`` when the samples outside are the first ``j + 1``, so::

    T̃s = τ_t · log(1 + Σ_k σ_k (exp((t_{k+1} − t_a)/τ_t) − exp((t_k − t_a)/τ_t)))

equals the hard settling time for any ``τ_t`` once ``σ_k`` is the hard indicator; with
re-entries it lies between the first and the last exit, tending to the last as ``τ_t → 0``.
The soft indicator is ``σ_k = σ(log(|e_k|/b)/τ_e)`` (``(|e|/b)^(1/τ_e)`` near 0, so samples
deep inside the band weigh nothing however late they come). The sum is kept as a running
log-sum-exp: O(1) memory per scenario.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from .signal import InputMetrics


class SoftSettling(NamedTuple):
    """Temperatures of the soft settling readout (static Python floats)."""

    tau_t: float  # time temperature [s]
    tau_e: float  # band temperature (of log(|e|/b), dimensionless)
    dt: float  # sample spacing [s]


class Settling(NamedTuple):
    """Running settling state of one signal on one window (``t_a = 0`` for the soft part)."""

    any_out: Array
    t_after_out: Array  # t_{j+1} of the last sample outside the band
    last_out: Array
    lse: Array | None  # log Σ σ_k (exp(t_{k+1}/τ_t) − exp(t_k/τ_t)); None: hard only


def settling_init(dtype, soft: bool = False) -> Settling:
    """An empty settling accumulator (nothing seen yet) in ``dtype``; ``soft`` also keeps the
    differentiable surrogate's running sum."""
    return Settling(
        any_out=jnp.array(False),
        t_after_out=jnp.zeros((), dtype),
        last_out=jnp.array(False),
        lse=jnp.asarray(-jnp.inf, dtype) if soft else None,
    )


def settling_update(
    acc: Settling,
    w: Array,
    t_next: Array,
    a: Array,
    band: Array,
    soft: SoftSettling | None = None,
) -> Settling:
    """Fold in the sample ``|e| = a`` (in the window when ``w``), followed by ``t_next``."""
    out = a > band
    lse = acc.lse
    if soft is not None:
        tiny = jnp.asarray(1e-30, a.dtype) * band
        log_out = jax.nn.log_sigmoid(jnp.log(jnp.maximum(a, tiny) / band) / soft.tau_e)
        # log(exp(t_{k+1}/τ) − exp(t_k/τ)) = t_{k+1}/τ + log(1 − exp(−dt/τ)).
        log_inc = log_out + t_next / soft.tau_t + math.log(-math.expm1(-soft.dt / soft.tau_t))
        lse = jnp.where(w, jnp.logaddexp(acc.lse, log_inc), acc.lse)
    return Settling(
        any_out=acc.any_out | (w & out),
        t_after_out=jnp.where(w & out, t_next, acc.t_after_out),
        last_out=jnp.where(w, out, acc.last_out),
        lse=lse,
    )


def settling_hard(acc: Settling, t_a: Array) -> Array:
    """The settling time [s] from ``t_a``; NaN if the last sample is outside the band."""
    nan = jnp.asarray(jnp.nan, acc.t_after_out.dtype)
    return jnp.where(acc.last_out, nan, jnp.where(acc.any_out, acc.t_after_out - t_a, 0.0))


def settling_soft(acc: Settling, soft: SoftSettling) -> Array:
    """The differentiable surrogate ``T̃s`` [s] (window starting at 0)."""
    return soft.tau_t * jax.nn.softplus(acc.lse)


class InputAccumulator(NamedTuple):
    """Running energy, peak and total variation of the applied input."""

    energy: Array
    max_abs_u: Array
    tv: Array
    u_prev: Array


def input_init(dtype) -> InputAccumulator:
    """An empty input accumulator (energy, max |u|, total variation all 0) in ``dtype``."""
    zero = jnp.zeros((), dtype)
    return InputAccumulator(energy=zero, max_abs_u=zero, tv=zero, u_prev=zero)


def input_update(
    acc: InputAccumulator, u: Array, dt: float, applied: Array, first: Array
) -> InputAccumulator:
    """Fold in the input ``u`` held over one step of ``dt`` (when ``applied``)."""
    return InputAccumulator(
        energy=acc.energy + jnp.where(applied, u * u * dt, 0.0),
        max_abs_u=jnp.where(applied, jnp.maximum(acc.max_abs_u, jnp.abs(u)), acc.max_abs_u),
        tv=acc.tv + jnp.where(applied & ~first, jnp.abs(u - acc.u_prev), 0.0),
        u_prev=jnp.where(applied, u, acc.u_prev),
    )


def input_readout(acc: InputAccumulator) -> InputMetrics:
    """The :class:`InputMetrics` an input accumulator has gathered."""
    return InputMetrics(energy=acc.energy, max_abs_u=acc.max_abs_u, total_variation=acc.tv)
