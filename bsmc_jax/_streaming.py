"""SPEC §6 metrics computed while the scan runs, with O(1) memory per scenario.

Everything in :func:`~bsmc_jax.signal_metrics` is a running quantity except the start-at-rest
rise time, whose thresholds ``0.1 P`` and ``0.9 P`` depend on the window's final peak ``P``.
For it the scan stores a checkpoint of the closed-loop carry and of each window's running
peak every ``C`` steps (``C ≈ N / 128``). After the scan, the first sample with
``|e| ≥ c·P`` lies in the one segment whose starting running peak is below ``c·P`` and whose
end is not; that segment alone is re-simulated from its checkpoint. The result is exactly the
metric of the stored trajectory, for about 6 % more steps and 128 checkpoints of memory.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ._metrics import DEFAULT_BAND, InputMetrics, SignalMetrics, TrajectoryMetrics
from ._simulate import Sample, closed_loop, is_singular

#: Target number of checkpoint segments per run.
N_SEGMENTS = 128


class SignalAccumulator(NamedTuple):
    """Running state of :func:`signal_metrics` for one signal on one window."""

    started: Array
    e_a: Array
    t_a: Array
    band: Array
    e_max: Array
    e_min: Array
    P: Array
    t_P: Array
    t_in90: Array
    t_in10: Array
    opp: Array
    t_opp: Array
    any_out: Array
    t_after_out: Array
    last_out: Array


def _acc_init(dtype) -> SignalAccumulator:
    def c(v):
        return jnp.asarray(v, dtype)

    return SignalAccumulator(
        started=jnp.array(False),
        e_a=c(0.0),
        t_a=c(0.0),
        band=c(0.0),
        e_max=c(-jnp.inf),
        e_min=c(jnp.inf),
        P=c(-1.0),
        t_P=c(jnp.nan),
        t_in90=c(jnp.nan),
        t_in10=c(jnp.nan),
        opp=c(-1.0),
        t_opp=c(jnp.nan),
        any_out=jnp.array(False),
        t_after_out=c(jnp.nan),
        last_out=jnp.array(False),
    )


def _acc_update(
    acc: SignalAccumulator, w: Array, t: Array, t_next: Array, e: Array, b_abs
) -> SignalAccumulator:
    start = w & ~acc.started
    e_a = jnp.where(start, e, acc.e_a)
    a = jnp.abs(e)
    band = jnp.where(start, jnp.maximum(0.02 * a, b_abs), acc.band)
    new_peak = w & (a > acc.P)
    opp = w & (e * jnp.sign(e_a) < 0) & (a > acc.opp)
    out = a > band
    nan = jnp.isnan
    return SignalAccumulator(
        started=acc.started | w,
        e_a=e_a,
        t_a=jnp.where(start, t, acc.t_a),
        band=band,
        e_max=jnp.where(w, jnp.maximum(acc.e_max, e), acc.e_max),
        e_min=jnp.where(w, jnp.minimum(acc.e_min, e), acc.e_min),
        P=jnp.where(new_peak, a, acc.P),
        t_P=jnp.where(new_peak, t, acc.t_P),
        t_in90=jnp.where(w & nan(acc.t_in90) & (a <= 0.9 * jnp.abs(e_a)), t, acc.t_in90),
        t_in10=jnp.where(w & nan(acc.t_in10) & (a <= 0.1 * jnp.abs(e_a)), t, acc.t_in10),
        opp=jnp.where(opp, a, acc.opp),
        t_opp=jnp.where(opp, t, acc.t_opp),
        any_out=acc.any_out | (w & out),
        t_after_out=jnp.where(w & out, t_next, acc.t_after_out),
        last_out=jnp.where(w, out, acc.last_out),
    )


def _acc_finish(acc: SignalAccumulator, t_rest10: Array, t_rest90: Array) -> SignalMetrics:
    nan = jnp.asarray(jnp.nan, acc.P.dtype)
    displaced = jnp.abs(acc.e_a) >= 0.1 * acc.P
    rise = jnp.where(displaced, acc.t_in10 - acc.t_in90, t_rest90 - t_rest10)
    peak = jnp.where(
        displaced, jnp.where(acc.opp >= 0, acc.t_opp - acc.t_a, nan), acc.t_P - acc.t_a
    )
    settling = jnp.where(acc.last_out, nan, jnp.where(acc.any_out, acc.t_after_out - acc.t_a, 0.0))

    def win(v):
        return jnp.where(acc.started, v, nan)

    return SignalMetrics(
        overshoot=win(acc.e_max),
        undershoot=win(acc.e_min),
        rise_time=win(rise),
        peak_time=win(peak),
        settling_time=win(settling),
        peak_abs=win(acc.P),
    )


class _Streams(NamedTuple):
    """Accumulators: (θ, p) × (transient, disturbance, recovery), and the input's."""

    signals: tuple[SignalAccumulator, ...]
    energy: Array
    max_abs_u: Array
    tv: Array
    u_prev: Array


# Signal-window pairs, in the order of _Streams.signals: (state index, window kind).
_PAIRS = ((2, 0), (0, 0), (2, 1), (0, 1), (2, 2), (0, 2))
_RISE_PAIRS = 4  # the first four (transient and disturbance windows) need rise times


def _windows(scenario, t: Array) -> tuple[Array, Array, Array]:
    return (t < scenario.t_on, t >= scenario.t_on, t >= scenario.t_off)


class StreamResult(NamedTuple):
    """Per-scenario output of :func:`stream_metrics`."""

    metrics: TrajectoryMetrics
    diverged: Array
    t_diverged: Array
    singular: Array
    min_abs_coeff: Array
    max_abs_u_demand: Array
    recovery_window: Array


def stream_metrics(
    controller,
    scenario,
    plant,
    limits: tuple,
    *,
    n: int,
    dt: float,
    mode: str,
    features,
    bands: tuple = (DEFAULT_BAND, DEFAULT_BAND),
) -> StreamResult:
    """Simulate one scenario and return its SPEC §6 metrics without storing the trajectory.

    The metrics equal :func:`~bsmc_jax.trajectory_metrics` of the full-rate trajectory of the
    same run. Traceable; ``vmap`` it over a batch of scenarios.
    """
    init, step, sample_at = closed_loop(
        controller, scenario, plant, limits, dt=dt, mode=mode, features=features
    )
    dtype = init.x.dtype
    band_theta, band_p = bands

    def b_abs(state_index: int):
        return band_theta if state_index == 2 else band_p

    def observe(streams: _Streams, smp: Sample, i: Array, applied: Array) -> _Streams:
        t_next = (i + 1).astype(dtype) * dt
        wins = _windows(scenario, smp.t)
        signals = tuple(
            _acc_update(acc, wins[kind], smp.t, t_next, smp.x[idx], b_abs(idx))
            for acc, (idx, kind) in zip(streams.signals, _PAIRS, strict=True)
        )
        u = smp.u
        first = i == 0
        return _Streams(
            signals=signals,
            energy=streams.energy + jnp.where(applied, u * u * dt, 0.0),
            max_abs_u=jnp.where(
                applied, jnp.maximum(streams.max_abs_u, jnp.abs(u)), streams.max_abs_u
            ),
            tv=streams.tv + jnp.where(applied & ~first, jnp.abs(u - streams.u_prev), 0.0),
            u_prev=jnp.where(applied, u, streams.u_prev),
        )

    zero = jnp.zeros((), dtype)
    streams0 = _Streams(
        signals=tuple(_acc_init(dtype) for _ in _PAIRS),
        energy=zero,
        max_abs_u=zero,
        tv=zero,
        u_prev=zero,
    )
    C = max(1, math.ceil(n / N_SEGMENTS))
    n_full, rem = divmod(n, C)

    def plain_step(state, i):
        carry, streams = state
        carry, smp = step(carry, i)
        return (carry, observe(streams, smp, i, jnp.array(True))), None

    def segment(state, j):
        peaks = jnp.stack([state[1].signals[k].P for k in range(_RISE_PAIRS)])
        new_state, _ = jax.lax.scan(plain_step, state, j * C + jnp.arange(C))
        return new_state, (state[0], peaks)

    # Whole segments, then the shorter last one (if any): no per-step masking.
    state, (checkpoints, seg_peaks) = jax.lax.scan(segment, (init, streams0), jnp.arange(n_full))
    if rem:
        last_peaks = jnp.stack([state[1].signals[k].P for k in range(_RISE_PAIRS)])
        checkpoints = jax.tree.map(
            lambda a, b: jnp.concatenate([a, b[None]]), checkpoints, state[0]
        )
        seg_peaks = jnp.concatenate([seg_peaks, last_peaks[None]])
        state, _ = jax.lax.scan(plain_step, state, n_full * C + jnp.arange(rem))
    carry, streams = state
    final = sample_at(carry, jnp.asarray(n))
    streams = observe(streams, final, jnp.asarray(n), jnp.array(False))

    def first_crossing(k: Array, level: Array) -> Array:
        """Time of the first sample of pair ``k``'s window with ``|e| ≥ level``."""
        idx = jnp.where(k % 2 == 0, 2, 0)
        kind = k // 2
        j = jnp.maximum(jnp.sum(seg_peaks[:, k] < level) - 1, 0)
        start = jax.tree.map(lambda a: a[j], checkpoints)

        def body(state, m):
            c, found = state
            i = j * C + m
            c_new, smp = step(c, i)
            wins = _windows(scenario, smp.t)
            w = jnp.where(kind == 0, wins[0], wins[1])
            hit = (i < n) & w & (jnp.abs(smp.x[idx]) >= level) & jnp.isnan(found)
            return (c_new, jnp.where(hit, smp.t, found)), None

        (_, found), _ = jax.lax.scan(body, (start, jnp.asarray(jnp.nan, dtype)), jnp.arange(C))
        return jnp.where(jnp.isnan(found), final.t, found)

    peaks = jnp.stack([streams.signals[k].P for k in range(_RISE_PAIRS)])
    ks = jnp.arange(_RISE_PAIRS)
    levels = jnp.concatenate([0.1 * peaks, 0.9 * peaks])
    crossings = jax.vmap(first_crossing)(jnp.concatenate([ks, ks]), levels)
    t10, t90 = crossings[:_RISE_PAIRS], crossings[_RISE_PAIRS:]

    sig = [
        _acc_finish(acc, t10[k], t90[k]) if k < _RISE_PAIRS else _acc_finish(acc, 0.0, 0.0)
        for k, acc in enumerate(streams.signals)
    ]
    metrics = TrajectoryMetrics(
        pendulum=sig[0],
        cart=sig[1],
        pendulum_disturbance=sig[2],
        cart_disturbance=sig[3],
        pendulum_recovery_time=sig[4].settling_time,
        cart_recovery_time=sig[5].settling_time,
        input=InputMetrics(
            energy=streams.energy, max_abs_u=streams.max_abs_u, total_variation=streams.tv
        ),
    )
    return StreamResult(
        metrics=metrics,
        diverged=carry.diverged,
        t_diverged=carry.t_diverged,
        singular=is_singular(carry, limits),
        min_abs_coeff=carry.min_abs_coeff,
        max_abs_u_demand=carry.max_abs_u_demand,
        recovery_window=streams.signals[4].started,
    )
