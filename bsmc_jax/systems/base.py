"""The ``System`` interface: everything the pipeline needs to know about one underactuated plant.

A system is a registered pytree (a frozen dataclass) whose only array leaf is its parameter
record ``params``; everything else about it (names, units, outputs, default ranges, default
gains, bounds) is class-level metadata. The law, the simulator, the scenarios, the metrics, the
objective, the tuner, the gains file and the CLI take a ``System`` and never look inside one:
adding a system is one module in ``bsmc_jax/systems/`` plus its tests (see
``docs/add_a_system.md``).

A system must have a *regular form* (paper §3, eq. 6) with coordinates
``ξ = (y1, y2, z1, z2)``::

    ẏ1 = y2        ẏ2 = f(ξ) + δ2                      (no input in the y2 drift)
    ż1 = z2        ż2 = F2(ξ) + G2(ξ) U + δ4

and a *virtual control* ``z1* = κ(ξ, v, ẑ2)``: the ``z1`` that makes the ``y2`` drift equal a
demanded ``v`` (exactly, or as close as the system allows, e.g. saturated), where ``ẑ2`` is the
value of ``z2`` the law uses inside it (the current ``z2`` frozen, or 0; see
:class:`~bsmc_jax.BSMC`).
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .. import fastmath as fm
from .catalog import NO_DISTURBANCE as NO_DISTURBANCE
from .catalog import Disturbance as Disturbance
from .catalog import Output as Output
from .catalog import ParamError as ParamError
from .catalog import SystemInfo


class System(SystemInfo, abc.ABC):
    """A system the BSMC law can control, and the pipeline can simulate, measure and tune.

    Subclasses are registered frozen dataclasses with one field, ``params``; their class
    attributes (names, units, outputs, bounds, defaults) come from a
    :class:`~bsmc_jax.systems.catalog.SystemInfo` subclass, which lists them. Methods are
    written for one state (shape ``(n,)``); batch with ``jax.vmap``.
    """

    params: Any

    # --- physical model -------------------------------------------------------------------

    @abc.abstractmethod
    def dynamics(
        self, x: ArrayLike, force: ArrayLike, delta2: ArrayLike = 0.0, delta4: ArrayLike = 0.0
    ) -> Array:
        """``ẋ = f(x, u, w)``: ``force`` is the total input on the actuated coordinate (control
        plus disturbance); ``δ2``, ``δ4`` add to ``ẏ2`` and ``ż2`` of the regular form."""

    def perturbed(self, errors: dict[str, ArrayLike]) -> System:
        """The same system with the scenario's parameter errors applied (missing = neutral)."""
        new = {}
        for err in self.errors:
            v = errors.get(err.name, err.neutral)
            old = getattr(self.params, err.param)
            new[err.param] = old * v if err.kind == "scale" else old + v
        return dataclasses.replace(self, params=dataclasses.replace(self.params, **new))

    # --- regular form ---------------------------------------------------------------------

    @abc.abstractmethod
    def to_regular(self, x: ArrayLike) -> Array:
        """Physical state ``x`` → regular coordinates ``ξ = (y1, y2, z1, z2)``."""

    @abc.abstractmethod
    def from_regular(self, xi: ArrayLike) -> Array:
        """Inverse of :meth:`to_regular`."""

    @abc.abstractmethod
    def y2_drift(self, xi: Any) -> Array:
        """``f(ξ)``: the nominal ``ẏ2`` (it contains no input)."""

    @abc.abstractmethod
    def virtual_control(self, xi: Any, v: Array, z2_hat: Array) -> Array:
        """``z1*``: the ``z1`` whose ``y2`` drift (with ``z2 = ẑ2``) is the demanded ``v``."""

    @abc.abstractmethod
    def F2(self, xi: Any) -> Array:
        """Drift of ``ż2``."""

    @abc.abstractmethod
    def G2(self, xi: Any) -> Array:
        """Input gain of ``ż2``: ``ż2 = F2 + G2·U``."""

    @abc.abstractmethod
    def input_from_U(self, xi: Any, U: Array) -> Array:
        """Physical input that realises the regular-form input ``U``."""

    def in_domain(self, x: Array) -> Array:
        """Boolean: is ``x`` finite and inside the law's domain (:attr:`domain`)?"""
        x = unstack(x)
        ok = all_finite(x)
        for i, (lo, hi) in enumerate(self.domain):
            if lo > -math.inf:
                ok = ok & (x[i] > lo)
            if hi < math.inf:
                ok = ok & (x[i] < hi)
        return ok

    def drift(self, xi: Any) -> Array:
        """Nominal regular-form vector field at ``U = 0`` (δ = 0)."""
        return jnp.stack([xi[1], self.y2_drift(xi), xi[3], self.F2(xi)])

    def input_direction(self, xi: Any) -> Array:
        """``∂ξ̇/∂U``: the vector field is ``drift(ξ) + input_direction(ξ)·U``."""
        zero = jnp.zeros_like(xi[0])
        return jnp.stack([zero, zero, zero, self.G2(xi)])

    def param_values(self) -> dict[str, float]:
        """The ``plant`` block of the gains file: named parameters as floats."""
        return {k: float(getattr(self.params, k)) for k in self.param_names}

    @classmethod
    def from_param_values(cls, values: dict[str, float]) -> System:
        return cls(params=dataclasses.replace(cls().params, **values))

    def linearize(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` of the plant at ``x = 0``, ``u = 0`` (float64, by ``jax.jacfwd``)."""
        with jax.enable_x64(True):
            P = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), self)
            x0 = jnp.zeros(len(self.state_names), jnp.float64)
            u0 = jnp.zeros((), jnp.float64)
            A = jax.jacfwd(lambda x: P.dynamics(x, u0))(x0)
            B = jax.jacfwd(lambda u: P.dynamics(x0, u))(u0)
        return np.asarray(A), np.asarray(B).reshape(-1, 1)


class TanProduct:
    """The paper's product form ``f(ξ) = Γ1(z1, z2) tan z1`` (cart-pendulum, crane): the
    virtual control inverts it as ``z1* = atan(v / Γ1(z1, ẑ2))``. Mix in before
    :class:`System` and define ``Gamma1(z1, z2)``."""

    def y2_drift(self, xi: Any) -> Array:
        return self.Gamma1(xi[2], xi[3]) * fm.tan(xi[2])

    def virtual_control(self, xi: Any, v: Array, z2_hat: Array) -> Array:
        return fm.arctan(v / self.Gamma1(xi[2], z2_hat))


def all_finite(x: tuple) -> Array:
    """Boolean: are all of a state's components finite?"""
    ok = jnp.isfinite(x[0])
    for c in x[1:]:
        ok = ok & jnp.isfinite(c)
    return ok


def unstack(v: Any) -> tuple[Array, Array, Array, Array]:
    """A 4-vector as four scalars, so that XLA sees one value of each coordinate (and computes
    each ``sin``/``cos`` of it once) instead of slices of many different stacked arrays.

    ``lax.unstack`` rather than ``v[0], ..., v[3]``: its transpose is one ``stack`` of the four
    cotangents, where indexing transposes to four zero-padded 4-vectors summed, which XLA
    compiles to a chain of small kernels in every reverse-mode step. A tuple's components are
    returned as arrays.
    """
    if isinstance(v, tuple):
        return tuple(jnp.asarray(c) for c in v)
    return jax.lax.unstack(jnp.asarray(v))
