"""Sampling ranges of scenarios, for any system, checked without JAX.

The range names are the system's state names with ``0`` appended (``p0``, ``theta_dot0``), the
disturbance fields (``amplitude``, ``omega``, ``phase``, ``t_on``, ``duration``, ``bias``,
``delta2_amp``, ``delta2_omega``, ``delta4_amp``, ``delta4_omega``), the system's parameter
errors (``M_scale``, ``b_c``, ...) and ``noise_`` + each state name.
"""

from __future__ import annotations

import math
import os
from typing import Any

from ..io.files import read_json
from ..systems import catalog

Range = tuple[float, float]

_NONNEGATIVE = {"amplitude", "omega", "t_on", "duration", "delta2_amp", "delta2_omega",
                "delta4_amp", "delta4_omega"}  # fmt: skip


def _system_cls(system: Any) -> Any:
    """The class of ``system`` (a name, a class or an instance; ``None``: the cart-pendulum).
    A name gives the model's class (this imports JAX); a metadata class
    (:mod:`bsmc_jax.systems.catalog`) is kept as it is, so ranges check without JAX."""
    if system is None or isinstance(system, str):
        from ..systems import system_class

        return system_class(catalog.DEFAULT_SYSTEM if system is None else system)
    return system if isinstance(system, type) else type(system)


def range_names(system: Any = None) -> tuple[str, ...]:
    """Every range name of ``system``, in sampling order."""
    return catalog.range_names(_system_cls(system))


def default_ranges(system: Any = None) -> dict[str, Range]:
    """The default ranges of ``system``: the system's own, then the shared ones; noise off."""
    return catalog.default_ranges(_system_cls(system))


class ScenarioRanges:
    """Uniform sampling ranges ``(low, high)`` for every scenario field of one system;
    ``low == high`` fixes the value. Missing fields keep the system's defaults (for the
    cart-pendulum they contain the paper's case: θ0 = 0.5 rad, 0.3 cos t N on [20, 30] s,
    nominal plant). Immutable; fields read as attributes (``ranges.theta0``).

    Args:
        system: a :class:`~bsmc_jax.System`, its class or its name (default: cart-pole).
        **ranges: ``name=(low, high)`` overrides.

    Raises:
        ValueError: naming the first invalid field (unknown name, low > high, a negative
            amplitude, frequency, time or noise, a scale ≤ 0, an initial state outside the
            law's domain).
    """

    __slots__ = ("_system", "_values")

    def __init__(self, system: Any = None, **ranges: Range) -> None:
        cls = _system_cls(system)
        values = default_ranges(cls)
        unknown = sorted(set(ranges) - set(values))
        if unknown:
            raise ValueError(f"unknown range '{unknown[0]}' for {cls.name}")
        for k, v in ranges.items():
            values[k] = tuple(v) if isinstance(v, list | tuple) else v
        object.__setattr__(self, "_system", cls)
        object.__setattr__(self, "_values", values)
        validate_ranges(self)

    @property
    def system(self) -> Any:
        """The system class the ranges were made for."""
        return self._system

    @property
    def values(self) -> dict[str, Range]:
        return dict(self._values)

    def __getattr__(self, name: str) -> Range:
        try:
            return object.__getattribute__(self, "_values")[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("ScenarioRanges is immutable")

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, ScenarioRanges)
            and self._system.name == other._system.name
            and self._values == other._values
        )

    def __hash__(self) -> int:
        return hash((self._system.name, tuple(self._values.items())))

    def __repr__(self) -> str:
        return f"ScenarioRanges({self._system.name!r}, {self._values})"

    def to_json(self) -> dict[str, list[float]]:
        return {k: [float(a) for a in v] for k, v in self._values.items()}


def validate_ranges(r: ScenarioRanges) -> None:
    """Raise ``ValueError`` naming the first invalid field."""
    cls = r.system
    nonneg = _NONNEGATIVE | {f"noise_{s}" for s in cls.state_names}
    nonneg |= {e.name for e in cls.errors if e.kind == "add"}
    positive = {e.name for e in cls.errors if e.kind == "scale"}
    for name, v in r.values.items():
        if not isinstance(v, tuple | list) or len(v) != 2:
            raise ValueError(f"range '{name}' must be a pair [low, high], got {v!r}")
        lo, hi = v
        for x in (lo, hi):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise ValueError(f"range '{name}' must hold two finite numbers, got {list(v)!r}")
        if lo > hi:
            raise ValueError(f"range '{name}': low {lo} > high {hi}")
        if name in nonneg and lo < 0:
            raise ValueError(f"range '{name}' must be >= 0, got low {lo}")
        if name in positive and lo <= 0:
            raise ValueError(f"range '{name}' must be > 0, got low {lo}")
    for s, (dlo, dhi) in zip(cls.state_names, cls.domain, strict=True):
        lo, hi = r.values[f"{s}0"]
        if lo <= dlo or hi >= dhi:
            raise ValueError(
                f"range '{s}0' {[lo, hi]} reaches the edge of the law's domain "
                f"({_fmt_bound(dlo)}, {_fmt_bound(dhi)})"
            )


def _fmt_bound(v: float) -> str:
    if abs(abs(v) - 0.5 * math.pi) < 1e-12:
        return "-π/2" if v < 0 else "π/2"
    return f"{v:g}"


def parse_ranges(doc: Any, source: str = "ranges", system: Any = None) -> ScenarioRanges:
    """Ranges from a JSON object ``{"field": [low, high], ...}``; missing fields keep their
    defaults. Raises ``ValueError`` naming the source and the field."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source}: top level must be a JSON object")
    values = {}
    for k, v in doc.items():
        if not isinstance(v, list | tuple):
            raise ValueError(f"{source}: range '{k}' must be a pair [low, high], got {v!r}")
        values[k] = tuple(v)
    try:
        return ScenarioRanges(system, **values)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def load_ranges(path: str | os.PathLike, system: Any = None) -> ScenarioRanges:
    """Read ranges from a JSON file (see :func:`parse_ranges`)."""
    source = f"ranges file {os.fspath(path)}"
    return parse_ranges(read_json(path, source, ValueError), source, system)
