"""Response metrics of one trajectory (SPEC §6; the rows of the paper's Table 2).

All functions work on JAX or NumPy arrays, under ``jit`` and ``vmap``; undefined values
(not settled, no sign change, empty window) are NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._scenario import Scenario
from ._simulate import Trajectory

DEFAULT_BAND = 0.01


class SignalMetrics(NamedTuple):
    """Step-response metrics of a signal ``e`` on one window (SPEC §6).

    Attributes:
        overshoot: ``max e_k`` (signed).
        undershoot: ``min e_k`` (signed).
        rise_time: [s]; see :func:`signal_metrics`.
        peak_time: [s] from the window start.
        settling_time: [s] from the window start; NaN if the last sample is outside the band.
        peak_abs: ``P = max |e_k|``.
    """

    overshoot: Array
    undershoot: Array
    rise_time: Array
    peak_time: Array
    settling_time: Array
    peak_abs: Array


class InputMetrics(NamedTuple):
    """Control-effort metrics (SPEC §6).

    Attributes:
        energy: ``Σ u_k² dt`` [N²·s].
        max_abs_u: ``max |u_k|`` [N].
        total_variation: ``Σ |u_{k+1} − u_k|`` [N] (chattering).
    """

    energy: Array
    max_abs_u: Array
    total_variation: Array


def _first_time(t: Array, cond: Array) -> Array:
    idx = jnp.argmax(cond)
    return jnp.where(jnp.any(cond), t[idx], jnp.nan)


def signal_metrics(
    t: ArrayLike, e: ArrayLike, window: ArrayLike | None = None, band: ArrayLike = DEFAULT_BAND
) -> SignalMetrics:
    """Metrics of samples ``e_k = e(t_k)`` on a window (SPEC §6).

    With ``e_a`` the first sample of the window, ``t_a`` its time and ``P = max |e_k|``:

    * displaced start (``|e_a| ≥ 0.1 P``): ``rise_time`` runs from the first sample with
      ``|e| ≤ 0.9|e_a|`` to the first with ``|e| ≤ 0.1|e_a|``; ``peak_time`` is the time of the
      extreme sample of sign opposite to ``e_a`` (NaN if ``e`` never changes sign);
    * start at rest: ``rise_time`` runs from the first ``|e| ≥ 0.1 P`` to the first
      ``|e| ≥ 0.9 P``; ``peak_time`` is the time of ``max |e|``;
    * ``settling_time = t_{j+1} − t_a`` with ``j`` the last sample outside the band
      ``max(0.02|e_a|, band)`` (0 if none, NaN if the last sample is outside).

    On a unit step response ``y``, ``e = 1 − y`` reproduces ``control.step_info``'s rise,
    settling and peak times, and its overshoot as ``−100·undershoot``.

    Args:
        t: sample times [s], shape ``(K,)``.
        e: signal, shape ``(K,)``.
        window: boolean mask of the samples in the window (default: all).
        band: absolute settling band ``b_abs`` in the signal's unit.

    Returns:
        :class:`SignalMetrics`.
    """
    t = jnp.asarray(t)
    e = jnp.asarray(e, dtype=t.dtype)
    w = jnp.ones(e.shape, bool) if window is None else jnp.asarray(window, bool)
    n = e.shape[0]
    nan = jnp.asarray(jnp.nan, e.dtype)
    has = jnp.any(w)

    ia = jnp.argmax(w)
    il = n - 1 - jnp.argmax(w[::-1])
    e_a, t_a = e[ia], t[ia]
    a = jnp.abs(e)
    aw = jnp.where(w, a, 0.0)
    P = jnp.max(aw)
    overshoot = jnp.max(jnp.where(w, e, -jnp.inf))
    undershoot = jnp.min(jnp.where(w, e, jnp.inf))

    displaced = jnp.abs(e_a) >= 0.1 * P
    rise_displaced = _first_time(t, w & (a <= 0.1 * jnp.abs(e_a))) - _first_time(
        t, w & (a <= 0.9 * jnp.abs(e_a))
    )
    rise_rest = _first_time(t, w & (a >= 0.9 * P)) - _first_time(t, w & (a >= 0.1 * P))
    rise_time = jnp.where(displaced, rise_displaced, rise_rest)

    opposite = w & (e * jnp.sign(e_a) < 0)
    i_opp = jnp.argmax(jnp.where(opposite, a, -1.0))
    peak_displaced = jnp.where(jnp.any(opposite), t[i_opp] - t_a, nan)
    peak_rest = t[jnp.argmax(jnp.where(w, a, -1.0))] - t_a
    peak_time = jnp.where(displaced, peak_displaced, peak_rest)

    b = jnp.maximum(0.02 * jnp.abs(e_a), band)
    outside = w & (a > b)
    j = n - 1 - jnp.argmax(outside[::-1])
    settled_at = jnp.where(jnp.any(outside), t[jnp.minimum(j + 1, n - 1)] - t_a, 0.0)
    settling_time = jnp.where(a[il] > b, nan, settled_at)

    def win(v: Array) -> Array:
        return jnp.where(has, v, nan)

    return SignalMetrics(
        overshoot=win(overshoot),
        undershoot=win(undershoot),
        rise_time=win(rise_time),
        peak_time=win(peak_time),
        settling_time=win(settling_time),
        peak_abs=win(P),
    )


def input_metrics(u: ArrayLike, dt: ArrayLike) -> InputMetrics:
    """Energy, peak and total variation of the inputs ``u_k`` applied over steps of ``dt``."""
    u = jnp.asarray(u)
    return InputMetrics(
        energy=jnp.sum(u * u) * dt,
        max_abs_u=jnp.max(jnp.abs(u)),
        total_variation=jnp.sum(jnp.abs(jnp.diff(u))),
    )


class TrajectoryMetrics(NamedTuple):
    """The SPEC §6 metrics of one closed-loop run.

    Attributes:
        pendulum: :class:`SignalMetrics` of ``θ`` [rad] on the transient window ``[0, t_on)``.
        cart: :class:`SignalMetrics` of ``p`` [m] on the transient window.
        pendulum_disturbance: ``θ`` on the disturbance window ``[t_on, T]``; its
            ``peak_abs`` is the peak deviation (NaN everywhere if there is no such window).
        cart_disturbance: ``p`` on the disturbance window.
        pendulum_recovery_time: settling time of ``θ`` on ``[t_off, T]`` [s].
        cart_recovery_time: settling time of ``p`` on ``[t_off, T]`` [s].
        input: :class:`InputMetrics` over the whole horizon.
    """

    pendulum: SignalMetrics
    cart: SignalMetrics
    pendulum_disturbance: SignalMetrics
    cart_disturbance: SignalMetrics
    pendulum_recovery_time: Array
    cart_recovery_time: Array
    input: InputMetrics


def trajectory_metrics(
    traj: Trajectory,
    scenario: Scenario,
    band_theta: ArrayLike = DEFAULT_BAND,
    band_p: ArrayLike = DEFAULT_BAND,
) -> TrajectoryMetrics:
    """All SPEC §6 metrics of a trajectory, with windows from the scenario's force window.

    The trajectory must be sampled uniformly (any ``decimate``); energy and total variation
    use the inputs applied over the horizon, i.e. every sample but the last.
    """
    t = traj.t
    theta, p = traj.x[:, 2], traj.x[:, 0]
    transient = t < scenario.t_on
    disturbance = t >= scenario.t_on
    after = t >= scenario.t_off
    return TrajectoryMetrics(
        pendulum=signal_metrics(t, theta, transient, band_theta),
        cart=signal_metrics(t, p, transient, band_p),
        pendulum_disturbance=signal_metrics(t, theta, disturbance, band_theta),
        cart_disturbance=signal_metrics(t, p, disturbance, band_p),
        pendulum_recovery_time=signal_metrics(t, theta, after, band_theta).settling_time,
        cart_recovery_time=signal_metrics(t, p, after, band_p).settling_time,
        input=input_metrics(traj.u[:-1], t[1] - t[0]),
    )
