"""Metrics computed while the scan runs, without storing the trajectory: O(min(√N, 512))
checkpoints per scenario.

The metrics of :func:`~bsmc_jax.signal_metrics` are running quantities (extremes, peak,
band, settling) and first times: when ``|e|`` first reaches ``0.1 P``, ``0.9 P`` or ``P``
(a start at rest), first falls to ``0.9 |e_a|`` or ``0.1 |e_a|``, or first reaches the
largest excursion opposite to ``e_a`` (a displaced start). The start-at-rest thresholds
depend on the window's final peak ``P``, and a running first time costs the scan a few
operations per step, so the scan finds none of them: it keeps a checkpoint of the closed-loop
carry and of each window's running peak, least ``|e|`` and opposite excursion every ``C``
steps (:func:`segment_length`: ``C ≈ √(N / 9)`` for two outputs, at most ``MAX_SEGMENTS``
segments). After the scan the first sample with ``|e| ≥ level`` lies in the one segment
whose starting running peak is below the level and whose end is not (likewise for the
others); that segment alone is re-simulated from its checkpoint, three per (window, output)
pair, for the three times its kind of start needs. The result is exactly the metric of the
stored trajectory, for a few per cent more steps and one checkpoint per segment of memory.

The transient window (``t < t_on``) and the disturbance window (``t ≥ t_on``) split the run
in two, so the scan keeps one set of running quantities per output for both (see
:class:`_Streams`) and recovers the transient window's final values by re-simulating the one
segment in which it ended (one more segment per run). In float64 every metric checked came
out bit for bit as with one set per window; in float32 the re-simulated segment may round a
value differently in the last places (seen: 1 of 300 crane scenarios, one undershoot,
2·10⁻⁷ relative), as the rise time's re-simulation may.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..sim.loop import Limits, Sample, closed_loop, final_status, is_singular, tied_to
from .accumulators import (
    InputAccumulator,
    Settling,
    input_init,
    input_readout,
    input_update,
    settling_hard,
    settling_init,
    settling_update,
)
from .signal import SignalMetrics, TrajectoryMetrics, settling_bands

#: At most this many checkpoint segments per run: each keeps one closed-loop carry per
#: scenario and six running values (cart-pendulum, B = 2 000 in float64: about 0.3 MB per
#: segment).
MAX_SEGMENTS = 512

#: What the start of one segment costs, in steps of the scan: fitted to the float32 batch's
#: throughput at N = 4 000 for C = 4, 8, 16 and 32 (B = 10 000, two devices). With 13
#: re-simulated segments, C = 8, 16, 22, 40, 64 gave 1.74, 1.86, 2.01, 1.94, 1.89·10⁷
#: scenario-steps/s: the least cost is where this value puts it (C = 22).
_SEGMENT_START_STEPS = 1.5

#: Windows, in the order of the accumulators: transient, disturbance, recovery.
_WINDOWS = 3

#: Kinds of first time: ``|e|`` first reaches a level or falls to one, or first takes its
#: largest value (of the samples of sign opposite to the window's first, for ``_OPPOSITE``).
#: Each lies in the segment located by a running quantity kept at every segment start
#: (``_LOCATED_BY``: the peak, the opposite peak, the least ``|e|``). The largest values are
#: found as the first maximum within that segment, not as the first sample equal to the
#: scan's maximum: in float32 the re-simulated segment may round a sample differently.
_REACHES, _PEAK, _OPPOSITE, _FALLS = 0, 1, 2, 3
_LOCATED_BY = (0, 0, 1, 2)

#: Segments re-simulated after the scan per output: three first times in each of the
#: transient and disturbance windows (and one more per run, the transient window's end).
_RESIMULATED_PER_OUTPUT = 6


def segment_length(n: int, n_out: int) -> int:
    """Steps per checkpoint segment of an ``n``-step run of a system with ``n_out`` outputs.

    After the scan, ``r = 1 + 6 n_out`` segments are re-simulated (the transient window's end,
    and three first times in each of two windows per output), ``r C`` steps in all, while
    each of the ``n / C`` segment starts costs about ``_SEGMENT_START_STEPS`` steps. Their sum
    is least at ``C = √(1.5 n / r)``: for two outputs 68 steps at ``N = 40 000`` (589
    segments, capped at 512 of 79 steps; 128 segments of 313 steps ran 7 % slower in
    float32 when 9 segments were re-simulated) and 22 at ``N = 4 000``. At most
    :data:`MAX_SEGMENTS` segments, to bound the memory."""
    r = 1 + _RESIMULATED_PER_OUTPUT * n_out
    c = math.ceil(math.sqrt(_SEGMENT_START_STEPS * n / r))
    return max(1, c, math.ceil(n / MAX_SEGMENTS))


class SignalAccumulator(NamedTuple):
    """Running state of :func:`signal_metrics` for every (window, output) pair at once.

    The fields a settling time needs have shape ``(K,)``, the others (extremes, peak, least
    ``|e|``, largest opposite excursion) shape ``(R,)``, ``R ≤ K``: the last ``K − R`` pairs
    (the recovery window's) report only a settling time, so nothing else is carried for
    them. In the scan ``K = 2 × outputs`` (the current window's pairs, then the recovery
    window's) and ``R = outputs`` (see :class:`_Streams`); the metrics read all three
    windows, window-major (``K = 3 × outputs``, ``R = 2 × outputs``). One fused update per
    field per step, whatever the number of outputs and windows."""

    started: Array
    e_a: Array
    t_a: Array
    band: Array
    e_max: Array
    e_min: Array
    P: Array  # max |e|
    a_min: Array  # min |e|
    opp: Array  # max |e| over the samples of sign opposite to e_a (−1: none yet)
    settle: Settling


def _acc_init(dtype, K: int, R: int) -> SignalAccumulator:
    def c(v):
        return jnp.full((K,), v, dtype)

    def r(v):
        return jnp.full((R,), v, dtype)

    settle = settling_init(dtype)
    return SignalAccumulator(
        started=jnp.zeros((K,), bool),
        e_a=c(0.0),
        t_a=c(0.0),
        band=c(0.0),
        e_max=r(-jnp.inf),
        e_min=r(jnp.inf),
        P=r(-1.0),
        a_min=r(jnp.inf),
        opp=r(-1.0),
        settle=Settling(
            any_out=jnp.broadcast_to(settle.any_out, (K,)),
            t_after_out=c(jnp.nan),
            last_out=jnp.broadcast_to(settle.last_out, (K,)),
            lse=None,
        ),
    )


def _acc_update(
    acc: SignalAccumulator,
    w: Array,
    restart: Array,
    t: Array,
    t_next: Array,
    e: Array,
    b_abs: Array,
) -> SignalAccumulator:
    """Fold in one sample: ``e`` (``(K,)``, one per pair) at ``t``, followed by ``t_next``,
    for the pairs whose window holds it (``w``); a pair with ``restart`` begins afresh at
    this sample (the values a fresh :func:`_acc_init` would take from it)."""
    start = w & (restart | ~acc.started)
    e_a = jnp.where(start, e, acc.e_a)
    a = jnp.abs(e)
    band = jnp.where(start, jnp.maximum(0.02 * a, b_abs), acc.band)
    # The first R pairs also track their shape.
    R = acc.P.shape[0]
    wr, er, ar, e_ar, sr = w[:R], e[:R], a[:R], e_a[:R], start[:R]
    nan = jnp.asarray(jnp.nan, e.dtype)

    def prev(field, fresh):
        return jnp.where(sr, fresh, field)

    P, a_min, opp_prev = prev(acc.P, -1.0), prev(acc.a_min, jnp.inf), prev(acc.opp, -1.0)
    opp = wr & (er * jnp.sign(e_ar) < 0) & (ar > opp_prev)
    settle = acc.settle
    settle = settle._replace(
        any_out=settle.any_out & ~start, t_after_out=jnp.where(start, nan, settle.t_after_out)
    )
    return SignalAccumulator(
        started=acc.started | w,
        e_a=e_a,
        t_a=jnp.where(start, t, acc.t_a),
        band=band,
        e_max=jnp.where(wr, jnp.maximum(prev(acc.e_max, -jnp.inf), er), acc.e_max),
        e_min=jnp.where(wr, jnp.minimum(prev(acc.e_min, jnp.inf), er), acc.e_min),
        P=jnp.where(wr & (ar > P), ar, P),
        a_min=jnp.where(wr & (ar < a_min), ar, a_min),
        opp=jnp.where(opp, ar, opp_prev),
        settle=settling_update(settle, w, t_next, a, band),
    )


def _displaced(acc: SignalAccumulator) -> Array:
    """Whether each of the first ``R`` pairs' windows starts displaced (``|e_a| ≥ 0.1 P``)."""
    return jnp.abs(acc.e_a[: acc.P.shape[0]]) >= 0.1 * acc.P


def _first_levels(acc: SignalAccumulator) -> tuple[Array, Array]:
    """The three first times each of the first ``R`` pairs needs, as (kind, level), each
    ``(3, R)``: a displaced start, the first ``|e| ≤ 0.9 |e_a|`` and ``≤ 0.1 |e_a|`` (rise)
    and the first largest opposite ``|e|`` (peak); a start at rest, the first ``|e| ≥ 0.1 P``,
    ``≥ 0.9 P`` (rise) and the first largest ``|e|`` (peak). The levels of the largest values
    locate their segments only."""
    R = acc.P.shape[0]
    d = _displaced(acc)
    abs_ea = jnp.abs(acc.e_a[:R])
    kind = jnp.stack([jnp.where(d, _FALLS, _REACHES)] * 2 + [jnp.where(d, _OPPOSITE, _PEAK)])
    level = jnp.stack(
        [
            jnp.where(d, 0.9 * abs_ea, 0.1 * acc.P),
            jnp.where(d, 0.1 * abs_ea, 0.9 * acc.P),
            jnp.where(d, acc.opp, acc.P),
        ]
    )
    return kind, level


def _acc_finish(acc: SignalAccumulator, t_first: Array) -> tuple[SignalMetrics, Array]:
    """The metrics of the first ``R`` pairs (each field of shape ``(R,)``), given the times
    of :func:`_first_levels` (``(3, R)``; NaN where no sample qualifies), and the settling
    time of every pair (``(K,)``)."""
    nan = jnp.asarray(jnp.nan, acc.P.dtype)
    R = acc.P.shape[0]
    settling = jnp.where(acc.started, settling_hard(acc.settle, acc.t_a), nan)
    started, t_a = acc.started[:R], acc.t_a[:R]
    rise = t_first[1] - t_first[0]
    peak = jnp.where(_displaced(acc) & (acc.opp < 0), nan, t_first[2] - t_a)

    def win(v):
        return jnp.where(started, v, nan)

    shaped = SignalMetrics(
        overshoot=win(acc.e_max),
        undershoot=win(acc.e_min),
        rise_time=win(rise),
        peak_time=win(peak),
        settling_time=settling[:R],
        peak_abs=win(acc.P),
    )
    return shaped, settling


class _Streams(NamedTuple):
    """Accumulators of one run.

    The transient window (``t < t_on``) and the disturbance window (``t ≥ t_on``) split the
    run in two, so one (window, output) pair per output serves both: the transient
    window's until the first sample at or after ``t_on``, which restarts it for the
    disturbance window. Each step thus folds every output in once for those two windows
    instead of twice. ``acc`` holds those ``outputs`` pairs, then the recovery window's
    (settling fields only). The transient window's final values are recovered after the
    scan by re-simulating the one segment in which it ended, from ``before``: ``acc`` at that
    segment's start (kept once per segment, not per step)."""

    acc: SignalAccumulator
    disturbed: Array  # whether the disturbance window has begun
    before: SignalAccumulator  # acc at the start of the last segment begun before it
    u: InputAccumulator


#: The fields of :class:`SignalAccumulator` held for every pair; the others only for the
#: pairs that track their shape.
_EVERY_PAIR = ("started", "e_a", "t_a", "band", "settle")


def _windows(scenario, t: Array) -> Array:
    """Transient, disturbance and recovery window masks at ``t``, shape ``(3,)``."""
    return jnp.stack([t < scenario.t_on, t >= scenario.t_on, t >= scenario.t_off])


class StreamResult(NamedTuple):
    """Per-scenario output of :func:`stream_metrics`."""

    metrics: TrajectoryMetrics
    diverged: Array
    t_diverged: Array
    singular: Array
    min_abs_coeff: Array
    max_abs_u_demand: Array
    recovery_window: Array
    status: Array
    bound: Array


def stream_metrics(
    controller,
    scenario,
    plant,
    limits: Limits,
    *,
    n: int,
    dt: float,
    mode: str,
    features,
    bands: tuple | None = None,
) -> StreamResult:
    """Simulate one scenario and return its metrics without storing the trajectory.

    The metrics equal :func:`~bsmc_jax.trajectory_metrics` of the full-rate trajectory of the
    same run, for every output of ``plant`` (a :class:`~bsmc_jax.System`). Traceable; ``vmap``
    it over a batch of scenarios.
    """
    init, step, sample_at = closed_loop(
        controller, scenario, plant, limits, dt=dt, mode=mode, features=features
    )
    dtype = init.t_diverged.dtype
    outputs = plant.outputs
    n_out = len(outputs)
    bands = settling_bands(plant, bands)
    K = _WINDOWS * n_out  # accumulators, window-major
    n_rise = 2 * n_out  # the transient and disturbance windows need rise times

    b2 = jnp.asarray(bands * 2, dtype)
    every = jnp.ones((n_out,), bool)
    never = jnp.zeros((n_out,), bool)

    def fold(acc, smp: Sample, i: Array, in_shape: Array, restart: Array, in_recovery: Array):
        t_next = (i + 1).astype(dtype) * dt
        e = jnp.tile(jnp.stack([smp.x[o.state] for o in outputs]), 2)
        w = jnp.concatenate([in_shape, jnp.broadcast_to(in_recovery, (n_out,))])
        restart = jnp.concatenate([jnp.broadcast_to(restart, (n_out,)), never])
        return _acc_update(acc, w, restart, smp.t, t_next, e, b2)

    def observe(streams: _Streams, smp: Sample, i: Array, applied: Array) -> _Streams:
        on = smp.t >= scenario.t_on
        restart = on & ~streams.disturbed
        return streams._replace(
            acc=fold(streams.acc, smp, i, every, restart, smp.t >= scenario.t_off),
            disturbed=streams.disturbed | on,
            u=input_update(streams.u, smp.u, dt, applied, i == 0),
        )

    acc0 = _acc_init(dtype, 2 * n_out, n_out)
    streams0 = _Streams(acc=acc0, disturbed=jnp.array(False), before=acc0, u=input_init(dtype))
    streams0 = tied_to(streams0, init.t_diverged)
    C = segment_length(n, n_out)
    n_full, rem = divmod(n, C)

    def plain_step(state, i):
        carry, streams = state
        carry, smp = step(carry, i)
        return (carry, observe(streams, smp, i, jnp.array(True))), None

    def begin_segment(state):
        """The state with ``before`` kept, and the segment's record: its checkpoint, whether
        the disturbance window had begun, and the current window's running quantities that
        locate the first times (see ``_REACHES``)."""
        carry, streams = state
        d = streams.disturbed
        before = jax.tree.map(lambda b, c: jnp.where(d, b, c), streams.before, streams.acc)
        acc = streams.acc
        return (carry, streams._replace(before=before)), (
            carry,
            d,
            jnp.stack([acc.P, acc.opp, acc.a_min]),
        )

    def segment(state, j):
        state, record = begin_segment(state)
        new_state, _ = jax.lax.scan(plain_step, state, j * C + jnp.arange(C))
        return new_state, record

    # Whole segments, then the shorter last one (if any): no per-step masking.
    state, records = jax.lax.scan(segment, (init, streams0), jnp.arange(n_full))
    if rem:
        state, last = begin_segment(state)
        records = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), records, last)
        state, _ = jax.lax.scan(plain_step, state, n_full * C + jnp.arange(rem))
    checkpoints, seg_disturbed, seg_running = records
    carry, streams = state
    final = sample_at(carry, jnp.asarray(n))
    streams = observe(streams, final, jnp.asarray(n), jnp.array(False))

    def resimulate(j: Array, f, x0):
        """Segment ``j`` run again from its checkpoint, each of its samples ``smp`` (step
        ``i``; ``i ≥ n`` past the run's end) folded into ``x = f(x, i, smp)`` from ``x0``."""

        def body(state, m):
            c, x = state
            i = j * C + m
            c, smp = step(c, i)
            return (c, f(x, i, smp)), None

        start = jax.tree.map(lambda a: a[j], checkpoints)
        (_, x), _ = jax.lax.scan(body, (start, tied_to(x0, start.t_diverged)), jnp.arange(C))
        return x

    # The transient window's pairs where it ended: the segment from `before`, its samples
    # before t_on only.
    def transient_fold(acc, i, smp):
        in_transient = jnp.broadcast_to((i < n) & (smp.t < scenario.t_on), (n_out,))
        no = jnp.array(False)
        return fold(acc, smp, i, in_transient, no, no)

    j_end = jnp.maximum(jnp.sum(~seg_disturbed) - 1, 0)
    ended = resimulate(j_end, transient_fold, streams.before)
    d, acc = streams.disturbed, streams.acc
    fresh = _acc_init(dtype, n_out, n_out)

    def windows(v_ended, v, v_fresh, every_pair):
        """One field of every (window, output) pair, window-major."""
        cur = v[:n_out]
        parts = [jnp.where(d, v_ended[:n_out], cur), jnp.where(d, cur, v_fresh)]
        return jnp.concatenate(parts + [v[n_out:]] if every_pair else parts)

    signals = SignalAccumulator(
        **{
            name: jax.tree.map(
                lambda a, b, c, e=name in _EVERY_PAIR: windows(a, b, c, e),
                getattr(ended, name),
                getattr(acc, name),
                getattr(fresh, name),
            )
            for name in SignalAccumulator._fields
        }
    )
    # Each segment's starting running quantities, per kind and shaped pair (3, segments,
    # 2 n_out): the transient window's are its final values once it has ended, the
    # disturbance window's fresh until it begins.
    seg_running = jnp.moveaxis(seg_running, 0, 1)  # (3, segments, n_out)
    final_running = jnp.stack([signals.P, signals.opp, signals.a_min])[:, :n_out]
    fresh_running = jnp.asarray([-1.0, -1.0, jnp.inf], dtype)[:, None, None]
    begun = seg_disturbed[None, :, None]
    seg_stats = jnp.concatenate(
        [
            jnp.where(begun, final_running[:, None, :], seg_running),
            jnp.where(begun, seg_running, fresh_running),
        ],
        axis=2,
    )
    state_of = jnp.asarray([o.state for o in outputs])
    sign_a = jnp.sign(signals.e_a[:n_rise])

    def first_time(kind: Array, level: Array, k: Array) -> Array:
        """Time of shaped pair ``k``'s first sample of ``kind`` at ``level``; NaN if none."""
        stat = seg_stats[jnp.asarray(_LOCATED_BY)[kind], :, k]
        before_it = jnp.where(kind == _FALLS, stat > level, stat < level)
        j = jnp.maximum(jnp.sum(before_it) - 1, 0)
        largest = (kind == _PEAK) | (kind == _OPPOSITE)

        def take(smp, found, best):
            """Whether ``smp`` is the time so far, and its ``|e|``."""
            v = smp.x[state_of[k % n_out]]
            a = jnp.abs(v)
            wins = _windows(scenario, smp.t)
            w = jnp.where(k < n_out, wins[0], wins[1])
            opposite = (kind != _OPPOSITE) | (v * sign_a[k] < 0)
            crossed = jnp.where(kind == _FALLS, a <= level, (a >= level) | largest)
            better = jnp.where(largest, a > best, jnp.isnan(found))
            return w & opposite & crossed & better, a

        def f(x, i, smp):
            found, best = x
            new, a = take(smp, found, best)
            new = new & (i < n)
            return jnp.where(new, smp.t, found), jnp.where(new, a, best)

        x0 = (jnp.asarray(jnp.nan, dtype), jnp.asarray(-1.0, dtype))
        found, best = resimulate(j, f, x0)
        at_end, _ = take(final, found, best)
        return jnp.where(at_end, final.t, found)

    kinds, levels = _first_levels(signals)  # (3, n_rise) each
    pairs = jnp.broadcast_to(jnp.arange(n_rise), kinds.shape)
    # One after the other, not vmapped: each re-simulation then runs on the chunk's batch, not
    # on 6 n_out times it (measured, float32, T = 2 s, B = 1 000: 95.0 against 113.2 ns per
    # scenario-step).
    queries = (kinds.ravel(), levels.ravel(), pairs.ravel())
    t_first = jax.lax.map(lambda q: first_time(*q), queries)
    shaped, settling = _acc_finish(signals, t_first.reshape(kinds.shape))
    sig = [jax.tree.map(lambda v, k=k: v[k], shaped) for k in range(n_rise)]
    metrics = TrajectoryMetrics(
        names=tuple(o.name for o in outputs),
        signals=tuple(sig[:n_out]),
        disturbance=tuple(sig[n_out:]),
        recovery_time=tuple(settling[k] for k in range(n_rise, K)),
        input=input_readout(streams.u),
    )
    return StreamResult(
        metrics=metrics,
        diverged=carry.diverged,
        t_diverged=carry.t_diverged,
        singular=is_singular(carry, limits),
        min_abs_coeff=carry.min_abs_coeff,
        max_abs_u_demand=carry.max_abs_u_demand,
        recovery_window=signals.started[2 * n_out],
        status=final_status(carry, limits),
        bound=carry.bound,
    )
