"""The eight BSMC gains as an immutable pytree, constant or scheduled on a state."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..io.gains_doc import check_gain_values, check_schedule_values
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
    g = check_gain_values(eta, gamma, where)
    return Gains(eta=g.eta, gamma=g.gamma)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ScheduledGains:
    """Gains scheduled on the magnitude of one state: piecewise-linear in ``|x_variable|``
    between ``K`` knots, held at the end values outside them.

    At each evaluation the law reads the gains at the current ``|x_variable|`` and uses them
    as constants while it differentiates its virtual controls (a *frozen* schedule: the
    derivatives of the gains along the trajectory are not part of the law). ``K = 1`` is the
    constant law, bit for bit.

    Attributes:
        variable: the state the gains follow (static), e.g. ``"theta"``.
        knots: increasing ``|x_variable|`` values, shape ``(K,)``, in that state's unit.
        eta: ``η1..η4`` at each knot, shape ``(K, 4)``.
        gamma: ``γ1..γ4`` at each knot, shape ``(K, 4)``.

    Example:
        >>> g = ScheduledGains("theta", knots=[0.0, 0.7], eta=[[3.0] * 4, [6.0] * 4],
        ...                    gamma=[[0.01] * 4, [0.02] * 4])
    """

    variable: str = dataclasses.field(metadata={"static": True})
    knots: Array | np.ndarray
    eta: Array | np.ndarray
    gamma: Array | np.ndarray

    @property
    def n_knots(self) -> int:
        return int(np.shape(self.knots)[0])

    @classmethod
    def constant(cls, gains: Gains, variable: str, knots) -> ScheduledGains:
        """The schedule that equals ``gains`` at every one of ``knots``."""
        k = np.asarray(knots, np.float64)
        return cls(
            variable=variable,
            knots=k,
            eta=np.tile(np.asarray(gains.eta, np.float64), (k.shape[0], 1)),
            gamma=np.tile(np.asarray(gains.gamma, np.float64), (k.shape[0], 1)),
        )

    def at(self, value: Array) -> Gains:
        """The constant gains at ``|x_variable| = |value|`` (a scalar)."""
        eta, gamma = jnp.asarray(self.eta), jnp.asarray(self.gamma)
        if eta.shape[0] == 1:
            return Gains(eta=eta[0], gamma=gamma[0])
        w = hat_weights(jnp.abs(value), jnp.asarray(self.knots, eta.dtype))
        # Offsets from the first knot's gains: a schedule whose rows are all equal gives
        # exactly those gains (Σ w = 1 holds only to rounding).
        # A product and a sum, not a matrix product: a dot inside a loop keeps XLA's CPU
        # backend from compiling the loop as one function (the CLI's default; the tuning
        # step at 16 knots ran 1.6x slower with the dot; bsmc_jax.cli.common).
        w = w[:, None]
        return Gains(
            eta=eta[0] + jnp.sum(w * (eta - eta[0]), axis=0),
            gamma=gamma[0] + jnp.sum(w * (gamma - gamma[0]), axis=0),
        )


def hat_weights(v: Array, knots: Array) -> Array:
    """Weights ``(K,)`` of the piecewise-linear interpolant through ``knots`` at ``v``: two
    neighbouring weights ``1 − λ`` and ``λ``, the end weight 1 outside the knots; no gather,
    so it vectorises over a batch."""
    up = (v - knots[:-1]) / (knots[1:] - knots[:-1])  # (K-1,): 0 at knot j, 1 at knot j+1
    one = jnp.ones((1,), up.dtype)
    rising = jnp.concatenate([one, up])
    falling = jnp.concatenate([1.0 - up, one])
    return jnp.clip(jnp.minimum(rising, falling), 0.0, 1.0)


def validate_schedule(
    variable: str, knots: object, eta: object, gamma: object, states, where: str = "gains"
) -> ScheduledGains:
    """Check a concrete schedule; ``ValueError`` naming the field (knots not increasing or
    negative, values not finite, ``η ≤ 0``, ``γ < 0``, wrong shapes, unknown variable)."""
    g = check_schedule_values(variable, knots, eta, gamma, states, where)
    return ScheduledGains(variable=variable, knots=g.knots, eta=g.eta, gamma=g.gamma)
