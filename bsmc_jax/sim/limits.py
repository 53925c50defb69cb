"""Actuator limit, divergence bounds and the step count of a run, checked without JAX."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np


class Limits(NamedTuple):
    """Actuator limit and divergence set of a run.

    Attributes:
        u_max: actuator limit (the law's demand is clipped to ``±u_max``) [input unit].
        coeff_min: ``|coeff|`` below this flags a singular point of the law.
        bounds: divergence bounds by state name (``|x_i| ≥ bound`` diverges), overriding the
            system's defaults (e.g. ``{"theta": 1.4, "p": 50.0}`` for the cart-pendulum).
    """

    u_max: Any = math.inf
    coeff_min: Any = 1e-3
    bounds: Mapping[str, Any] | None = None

    def resolve(self, system: Any) -> tuple[tuple[int, ...], tuple[Any, ...]]:
        """``(state indices, bound values)`` of every bounded state, in state order."""
        given = dict(self.bounds or {})
        unknown = sorted(set(given) - set(system.state_names))
        if unknown:
            raise ValueError(
                f"bound on {unknown[0]!r}: not a state of {system.name} "
                f"(states: {', '.join(system.state_names)})"
            )
        idx, vals = [], []
        for i, name in enumerate(system.state_names):
            b = given.get(name, system.bounds[i])
            if name in given or math.isfinite(system.bounds[i]):
                idx.append(i)
                vals.append(b)
        return tuple(idx), tuple(vals)


def _concrete_bounds(system: Any, limits: Limits):
    """``(state index, bound)`` of every bounded state whose bound is a concrete number."""
    idx, vals = limits.resolve(system)
    for i, b in zip(idx, vals, strict=True):
        try:
            yield i, float(b)
        except TypeError:  # a traced value (jax.errors.ConcretizationTypeError is one)
            continue


def check_limits(system: Any, limits: Limits) -> None:
    """Validate concrete limits against ``system`` (``ValueError`` naming the bound)."""
    for i, b in _concrete_bounds(system, limits):
        name = system.state_names[i]
        lo, hi = system.domain[i]
        edge = min(-lo, hi)
        if not b > 0 or math.isnan(b):
            raise ValueError(f"the divergence bound {name}_max must be > 0, got {b}")
        if b >= edge:
            raise ValueError(
                f"the divergence bound {name}_max must be inside the law's domain "
                f"|{name}| < {edge:.4g}, got {b}"
            )
    for label, v in (("u_max", limits.u_max), ("coeff_min", limits.coeff_min)):
        try:
            v = float(v)
        except TypeError:  # a traced value (jax.errors.ConcretizationTypeError is one)
            continue
        if not v > 0 and not (label == "coeff_min" and v == 0):
            raise ValueError(f"{label} must be > 0, got {v}")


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
