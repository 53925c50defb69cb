"""The systems the pipeline knows, one module each, and their registry."""

from __future__ import annotations

import difflib

from .base import NO_DISTURBANCE as NO_DISTURBANCE
from .base import Disturbance as Disturbance
from .base import Output as Output
from .base import ParamError as ParamError
from .base import System as System
from .cart_pole import CartPole as CartPole
from .cart_pole import CartPoleParams as CartPoleParams
from .crane import Crane as Crane
from .crane import CraneParams as CraneParams
from .tora import Tora as Tora
from .tora import ToraParams as ToraParams

#: ``--system`` name → class.
SYSTEMS: dict[str, type[System]] = {cls.name: cls for cls in (CartPole, Crane, Tora)}
DEFAULT_SYSTEM = CartPole.name


def system_class(name: str) -> type[System]:
    """The system class registered under ``name``; ``ValueError`` names the known ones."""
    try:
        return SYSTEMS[name]
    except KeyError:
        close = difflib.get_close_matches(name, SYSTEMS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(
            f"unknown system {name!r}{hint}; expected one of {', '.join(SYSTEMS)}"
        ) from None


def get_system(name: str) -> System:
    """A system with its nominal parameters."""
    return system_class(name)()
