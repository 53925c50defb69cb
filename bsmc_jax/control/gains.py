"""The eight BSMC gains as an immutable pytree."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from jax import Array

from ..systems.cart_pole import TABLE1_ETA as _TABLE1_ETA
from ..systems.cart_pole import TABLE1_GAMMA as _TABLE1_GAMMA


def _frozen(values: tuple[float, ...]) -> np.ndarray:
    a = np.array(values, dtype=np.float64)
    a.flags.writeable = False
    return a


TABLE1_ETA = _frozen(_TABLE1_ETA)
TABLE1_GAMMA = _frozen(_TABLE1_GAMMA)


class Gains(NamedTuple):
    """Gains ``η1..η4 > 0`` and ``γ1..γ4 ≥ 0``; the default is the paper's Table 1 (for the
    cart-pendulum; :meth:`for_system` gives another system's defaults).

    Attributes:
        eta: ``(η1, η2, η3, η4)``, shape ``(4,)``: the linear (proportional) reaching gains.
        gamma: ``(γ1, γ2, γ3, γ4)``, shape ``(4,)``: the switching gains.

    Example:
        >>> g = Gains()                      # Table 1
        >>> g = Gains(eta=[3.0, 3.0, 3.0, 3.0], gamma=[0.0, 0.01, 0.0, 0.01])
    """

    eta: Array | np.ndarray = TABLE1_ETA
    gamma: Array | np.ndarray = TABLE1_GAMMA

    @classmethod
    def for_system(cls, system) -> Gains:
        """The default gains of ``system`` (a :class:`~bsmc_jax.System` or its class)."""
        return cls(eta=_frozen(system.default_eta), gamma=_frozen(system.default_gamma))


def validate_gains(eta: object, gamma: object, where: str = "gains") -> Gains:
    """Check concrete gains and return them as a :class:`Gains` of float64 NumPy arrays.

    Raises:
        ValueError: naming the offending field, for wrong lengths, non-finite values,
            ``η ≤ 0`` or ``γ < 0``.
    """
    out = []
    for name, values, positive in (("eta", eta, True), ("gamma", gamma, False)):
        field = f"{where}.{name}"
        try:
            a = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{field} must be a list of 4 numbers") from None
        if a.shape != (4,):
            raise ValueError(f"{field} must have 4 entries, got shape {a.shape}")
        for i, v in enumerate(a):
            label = f"{field}[{i}] ({name}{i + 1})"
            if not math.isfinite(v):
                raise ValueError(f"{label} is not finite: {v}")
            if positive and v <= 0:
                raise ValueError(f"{label} must be > 0, got {v}")
            if not positive and v < 0:
                raise ValueError(f"{label} must be >= 0, got {v}")
        out.append(a)
    return Gains(eta=out[0], gamma=out[1])
