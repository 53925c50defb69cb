"""Seeded scenario sampler for any system (the ranges: :mod:`bsmc_jax.sim.ranges`).

The range names are the system's state names with ``0`` appended (``p0``, ``theta_dot0``), the
disturbance fields (``amplitude``, ``omega``, ``phase``, ``t_on``, ``duration``, ``bias``,
``delta2_amp``, ``delta2_omega``, ``delta4_amp``, ``delta4_omega``), the system's parameter
errors (``M_scale``, ``b_c``, ...) and ``noise_`` + each state name.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from .ranges import Range as Range
from .ranges import ScenarioRanges as ScenarioRanges
from .ranges import default_ranges as default_ranges
from .ranges import load_ranges as load_ranges
from .ranges import parse_ranges as parse_ranges
from .ranges import range_names as range_names
from .ranges import validate_ranges as validate_ranges
from .scenario import N_DELTA_TERMS, Scenario

_TWO_PI = 2.0 * math.pi


def sample_scenarios(
    key: jax.Array, n: int, ranges: ScenarioRanges | None = None, dtype: Any = None
) -> Scenario:
    """Draw ``n`` scenarios uniformly from ``ranges`` (default: the cart-pendulum's).

    Every field has its own stream (``fold_in(key, field index)``): the same key and ``n``
    give the same batch, and a new range for one field leaves the others' draws unchanged.
    Each scenario also gets its own measurement-noise key.

    Args:
        key: a PRNG key (``jax.random.key(seed)``).
        n: batch size, ≥ 1.
        ranges: sampling ranges (they name their system).
        dtype: floating dtype of the leaves (default: JAX's default float).

    Returns:
        A :class:`Scenario` whose leaves have a leading axis of size ``n``.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    ranges = ScenarioRanges() if ranges is None else ranges
    cls = ranges.system
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    names = list(range_names(cls))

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
        x0=jnp.stack([draw(f"{s}0") for s in cls.state_names], axis=1),
        amplitude=draw("amplitude"),
        omega=draw("omega"),
        phase=draw("phase"),
        t_on=t_on,
        t_off=t_on + draw("duration"),
        bias=draw("bias"),
        errors={e.name: draw(e.name) for e in cls.errors},
        delta2_amp=draw("delta2_amp", (N_DELTA_TERMS,)),
        delta2_omega=draw("delta2_omega", (N_DELTA_TERMS,)),
        delta2_phase=phases(0),
        delta4_amp=draw("delta4_amp", (N_DELTA_TERMS,)),
        delta4_omega=draw("delta4_omega", (N_DELTA_TERMS,)),
        delta4_phase=phases(1),
        noise_std=jnp.stack([draw(f"noise_{s}") for s in cls.state_names], axis=1),
        key=jax.random.key_data(keys),
    )
