"""Seeded scenario sampler with named ranges (SPEC §4)."""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import jax
import jax.numpy as jnp

from ._io import read_json
from ._scenario import N_DELTA_TERMS, Scenario

Range = tuple[float, float]
_TWO_PI = 2.0 * math.pi


@dataclasses.dataclass(frozen=True)
class ScenarioRanges:
    """Uniform sampling ranges ``(low, high)`` for every scenario field; ``low == high`` fixes
    the value. The defaults contain the paper's case (θ0 = 0.5 rad, 0.3 cos t N on
    [20, 30] s, nominal plant).

    Attributes:
        p0, p_dot0, theta0, theta_dot0: initial state [m, m/s, rad, rad/s]; ``|θ0| < π/2``.
        amplitude: force amplitude ``A`` [N], ≥ 0.
        omega: force frequency ``ω`` [rad/s], ≥ 0.
        phase: force phase ``φ`` [rad].
        t_on: start of the force window [s], ≥ 0.
        duration: ``t_off − t_on`` [s], ≥ 0.
        bias: constant force [N].
        delta2_amp, delta2_omega: amplitude [m/s²] (≥ 0) and frequency [rad/s] of each of the
            sinusoids of ``δ2``; phases are uniform on ``[0, 2π)``.
        delta4_amp, delta4_omega: the same for ``δ4`` [rad/s²].
        M_scale, m_scale, l_scale: true/nominal ratios, > 0.
        b_c, b_p: plant friction [N·s/m], [N·m·s/rad], ≥ 0.
        noise_p, noise_p_dot, noise_theta, noise_theta_dot: measurement-noise standard
            deviations [m, m/s, rad, rad/s], ≥ 0.
    """

    p0: Range = (-0.5, 0.5)
    p_dot0: Range = (-0.2, 0.2)
    theta0: Range = (-0.6, 0.6)
    theta_dot0: Range = (-0.3, 0.3)
    amplitude: Range = (0.0, 1.0)
    omega: Range = (0.5, 5.0)
    phase: Range = (0.0, _TWO_PI)
    t_on: Range = (15.0, 25.0)
    duration: Range = (5.0, 10.0)
    bias: Range = (-0.05, 0.05)
    delta2_amp: Range = (0.0, 0.01)
    delta2_omega: Range = (0.5, 5.0)
    delta4_amp: Range = (0.0, 0.05)
    delta4_omega: Range = (0.5, 5.0)
    M_scale: Range = (0.8, 1.2)
    m_scale: Range = (0.8, 1.2)
    l_scale: Range = (0.8, 1.2)
    b_c: Range = (0.0, 0.1)
    b_p: Range = (0.0, 0.01)
    noise_p: Range = (0.0, 0.0)
    noise_p_dot: Range = (0.0, 0.0)
    noise_theta: Range = (0.0, 0.0)
    noise_theta_dot: Range = (0.0, 0.0)

    def __post_init__(self) -> None:
        validate_ranges(self)

    def to_json(self) -> dict[str, list[float]]:
        return {f.name: [float(v) for v in getattr(self, f.name)] for f in dataclasses.fields(self)}


_NONNEGATIVE = {
    "amplitude", "omega", "t_on", "duration", "delta2_amp", "delta2_omega", "delta4_amp",
    "delta4_omega", "b_c", "b_p", "noise_p", "noise_p_dot", "noise_theta", "noise_theta_dot",
}  # fmt: skip
_POSITIVE = {"M_scale", "m_scale", "l_scale"}


def validate_ranges(r: ScenarioRanges) -> None:
    """Raise ``ValueError`` naming the first invalid field."""
    for f in dataclasses.fields(r):
        v = getattr(r, f.name)
        if not isinstance(v, tuple | list) or len(v) != 2:
            raise ValueError(f"range '{f.name}' must be a pair [low, high], got {v!r}")
        lo, hi = v
        for x in (lo, hi):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise ValueError(f"range '{f.name}' must hold two finite numbers, got {v!r}")
        if lo > hi:
            raise ValueError(f"range '{f.name}': low {lo} > high {hi}")
        if f.name in _NONNEGATIVE and lo < 0:
            raise ValueError(f"range '{f.name}' must be >= 0, got low {lo}")
        if f.name in _POSITIVE and lo <= 0:
            raise ValueError(f"range '{f.name}' must be > 0, got low {lo}")
    if max(abs(r.theta0[0]), abs(r.theta0[1])) >= 0.5 * math.pi:
        raise ValueError(f"range 'theta0' {list(r.theta0)} reaches |theta0| >= π/2 rad")


def parse_ranges(doc: Any, source: str = "ranges") -> ScenarioRanges:
    """Ranges from a JSON object ``{"field": [low, high], ...}``; missing fields keep their
    defaults. Raises ``ValueError`` naming the source and the field."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source}: top level must be a JSON object")
    names = {f.name for f in dataclasses.fields(ScenarioRanges)}
    unknown = sorted(set(doc) - names)
    if unknown:
        raise ValueError(f"{source}: unknown range '{unknown[0]}'")
    values = {}
    for k, v in doc.items():
        if not isinstance(v, list | tuple):
            raise ValueError(f"{source}: range '{k}' must be a pair [low, high], got {v!r}")
        values[k] = tuple(v)
    try:
        return ScenarioRanges(**values)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def load_ranges(path: str | os.PathLike) -> ScenarioRanges:
    """Read ranges from a JSON file (see :func:`parse_ranges`)."""
    source = f"ranges file {os.fspath(path)}"
    return parse_ranges(read_json(path, source, ValueError), source)


def sample_scenarios(
    key: jax.Array, n: int, ranges: ScenarioRanges | None = None, dtype: Any = None
) -> Scenario:
    """Draw ``n`` scenarios uniformly from ``ranges`` (default :class:`ScenarioRanges`).

    Every field has its own stream (``fold_in(key, field index)``): the same key and ``n``
    give the same batch, and a new range for one field leaves the others' draws unchanged.
    Each scenario also gets its own measurement-noise key.

    Args:
        key: a PRNG key (``jax.random.key(seed)``).
        n: batch size, ≥ 1.
        ranges: sampling ranges.
        dtype: floating dtype of the leaves (default: JAX's default float).

    Returns:
        A :class:`Scenario` whose leaves have a leading axis of size ``n``.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    ranges = ScenarioRanges() if ranges is None else ranges
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    names = [f.name for f in dataclasses.fields(ScenarioRanges)]

    def draw(name: str, shape: tuple[int, ...] = ()) -> jax.Array:
        lo, hi = getattr(ranges, name)
        k = jax.random.fold_in(key, names.index(name))
        u = jax.random.uniform(k, (n, *shape), dtype)
        return jnp.asarray(lo, dtype) + (hi - lo) * u

    def phases(i: int) -> jax.Array:
        k = jax.random.fold_in(key, len(names) + i)
        return _TWO_PI * jax.random.uniform(k, (n, N_DELTA_TERMS), dtype)

    t_on = draw("t_on")
    keys = jax.random.split(jax.random.fold_in(key, len(names) + 2), n)
    return Scenario(
        x0=jnp.stack([draw("p0"), draw("p_dot0"), draw("theta0"), draw("theta_dot0")], axis=1),
        amplitude=draw("amplitude"),
        omega=draw("omega"),
        phase=draw("phase"),
        t_on=t_on,
        t_off=t_on + draw("duration"),
        bias=draw("bias"),
        M_scale=draw("M_scale"),
        m_scale=draw("m_scale"),
        l_scale=draw("l_scale"),
        b_c=draw("b_c"),
        b_p=draw("b_p"),
        delta2_amp=draw("delta2_amp", (N_DELTA_TERMS,)),
        delta2_omega=draw("delta2_omega", (N_DELTA_TERMS,)),
        delta2_phase=phases(0),
        delta4_amp=draw("delta4_amp", (N_DELTA_TERMS,)),
        delta4_omega=draw("delta4_omega", (N_DELTA_TERMS,)),
        delta4_phase=phases(1),
        noise_std=jnp.stack(
            [draw("noise_p"), draw("noise_p_dot"), draw("noise_theta"), draw("noise_theta_dot")],
            axis=1,
        ),
        key=jax.random.key_data(keys),
    )
