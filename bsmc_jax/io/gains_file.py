"""The JSON gains file: validated loading and atomic writing.

Schema ``bsmc-gains/2`` names its ``"system"`` and carries that system's ``plant`` block; its
``gains`` are constant (``eta``, ``gamma``: 4 numbers each) or scheduled (``variable``,
``knots`` and one list of 4 numbers per knot in ``eta`` and ``gamma``). ``bsmc-gains/1``
files (constant gains, neither ``system`` nor ``plant`` names) load as the cart-pendulum.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import numpy as np

from ..control.bsmc import SWITCHING_KINDS, VARIANTS
from ..control.gains import Gains, ScheduledGains, validate_gains, validate_schedule
from ..systems import SYSTEMS, CartPole, System, system_class
from .files import atomic_write_bytes, read_json

SCHEMA = "bsmc-gains/2"
SCHEMA_V1 = "bsmc-gains/1"
_TOP_KEYS = {
    "schema", "system", "gains", "controller", "plant", "objective", "metrics", "provenance",
}  # fmt: skip


class GainsFileError(ValueError):
    """A gains file that cannot be read or does not follow the schema; the message names the
    file and the field."""


@dataclasses.dataclass(frozen=True)
class GainsFile:
    """Contents of a gains file.

    Attributes:
        gains: the eight gains, constant (:class:`Gains`) or scheduled on a state
            (:class:`ScheduledGains`).
        variant: ``"paper"`` or ``"exact"``.
        switching: ``"tanh"``, ``"sat"`` or ``"hard"``.
        epsilon: switching boundary-layer width ``ε``.
        u_max: actuator limit [N] the gains were tuned with (``controller.u_max`` in the
            file, optional; absent or ``null`` means no limit).
        plant: the system (with its nominal parameters) the gains were designed for.
        objective: tuning objective settings (free-form; filled by the tuner).
        metrics: ``initial`` / ``train`` / ``validation`` metrics (free-form).
        provenance: how the file was made (free-form).
    """

    gains: Gains | ScheduledGains = dataclasses.field(default_factory=Gains)
    variant: str = "paper"
    switching: str = "tanh"
    epsilon: float = 0.01
    u_max: float = math.inf
    plant: System = dataclasses.field(default_factory=CartPole)
    objective: dict[str, Any] = dataclasses.field(default_factory=dict)
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict)

    @classmethod
    def for_system(cls, system: System, **kwargs) -> GainsFile:
        """A gains file with ``system``'s default gains and variant."""
        kwargs.setdefault("gains", Gains.for_system(system))
        kwargs.setdefault("variant", system.default_variant)
        return cls(plant=system, **kwargs)

    @property
    def system(self) -> str:
        return self.plant.name

    def to_json(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "system": self.plant.name,
            "gains": gains_to_json(self.gains),
            "controller": {
                "variant": self.variant,
                "switching": self.switching,
                "epsilon": float(self.epsilon),
                **({"u_max": float(self.u_max)} if math.isfinite(self.u_max) else {}),
            },
            "plant": self.plant.param_values(),
            "objective": _json_safe(self.objective),
            "metrics": _json_safe(self.metrics),
            "provenance": _json_safe(self.provenance),
        }


def gains_to_json(gains: Gains | ScheduledGains) -> dict[str, Any]:
    """The ``gains`` section of a gains file."""
    if isinstance(gains, ScheduledGains):
        return {
            "variable": gains.variable,
            "knots": np.asarray(gains.knots, np.float64).tolist(),
            "eta": np.asarray(gains.eta, np.float64).tolist(),
            "gamma": np.asarray(gains.gamma, np.float64).tolist(),
        }
    return {
        "eta": [float(v) for v in np.asarray(gains.eta)],
        "gamma": [float(v) for v in np.asarray(gains.gamma)],
    }


def _json_safe(value: Any) -> Any:
    """Free-form sections as plain JSON: NaN/inf become null, arrays become lists."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray | np.generic) or hasattr(value, "__jax_array__"):
        return _json_safe(np.asarray(value).tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _section(
    doc: dict, key: str, keys: tuple[str, ...] | set[str], err, optional: tuple[str, ...] = ()
) -> dict:
    if key not in doc:
        raise err(f"missing field '{key}'")
    sec = doc[key]
    if not isinstance(sec, dict):
        raise err(f"field '{key}' must be an object")
    unknown = sorted(set(sec) - set(keys) - set(optional))
    if unknown:
        raise err(f"unknown field '{key}.{unknown[0]}'")
    for k in keys:
        if k not in sec:
            raise err(f"missing field '{key}.{k}'")
    return sec


def _number(value: Any, field: str, err, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise err(f"field '{field}' must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise err(f"field '{field}' is not finite: {value!r}")
    if positive and v <= 0:
        raise err(f"field '{field}' must be > 0, got {v}")
    return v


def _numbers(value: Any, depth: int) -> bool:
    """``value`` is a list of numbers (``depth`` 1) or a list of such lists (2)."""
    if not isinstance(value, list):
        return False
    if depth == 1:
        return all(not isinstance(v, bool) and isinstance(v, int | float) for v in value)
    return all(_numbers(v, 1) for v in value)


def parse_gains_json(doc: Any, source: str = "gains file") -> GainsFile:
    """Validate a decoded gains document and return its contents.

    Raises:
        GainsFileError: with a one-line message naming ``source`` and the field.
    """

    def err(msg: str) -> GainsFileError:
        return GainsFileError(f"{source}: {msg}")

    if not isinstance(doc, dict):
        raise err("top level must be a JSON object")
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise err(f"unknown field '{unknown[0]}'")
    if "schema" not in doc:
        raise err("missing field 'schema'")
    if doc["schema"] not in (SCHEMA, SCHEMA_V1):
        raise err(f"unknown schema {doc['schema']!r}; expected {SCHEMA!r} (or {SCHEMA_V1!r})")
    if doc["schema"] == SCHEMA_V1:
        if "system" in doc:
            raise err(f"unknown field 'system' (schema {SCHEMA_V1!r} is the cart-pendulum's)")
        cls = CartPole
    else:
        if "system" not in doc:
            raise err("missing field 'system'")
        if doc["system"] not in SYSTEMS:
            raise err(f"field 'system' must be one of {', '.join(SYSTEMS)}, got {doc['system']!r}")
        cls = system_class(doc["system"])

    g = _section(doc, "gains", ("eta", "gamma"), err, ("variable", "knots"))
    if "knots" in g or "variable" in g:
        if doc["schema"] == SCHEMA_V1:
            raise err(f"scheduled gains need schema {SCHEMA!r}")
        for k in ("variable", "knots"):
            if k not in g:
                raise err(f"missing field 'gains.{k}' (scheduled gains need variable and knots)")
        if not isinstance(g["variable"], str):
            raise err(f"field 'gains.variable' must be a state name, got {g['variable']!r}")
        for name in ("knots", "eta", "gamma"):
            if not _numbers(g[name], depth=1 if name == "knots" else 2):
                what = "a list of numbers" if name == "knots" else "one list of 4 numbers per knot"
                raise err(f"field 'gains.{name}' must be {what}")
        try:
            gains = validate_schedule(
                g["variable"], g["knots"], g["eta"], g["gamma"], cls.state_names, where="gains"
            )
        except ValueError as e:
            raise err(f"field {e}") from None
    else:
        for name in ("eta", "gamma"):
            if not _numbers(g[name], depth=1):
                raise err(f"field 'gains.{name}' must be a list of 4 numbers")
        try:
            gains = validate_gains(g["eta"], g["gamma"], where="gains")
        except ValueError as e:
            raise err(f"field {e}") from None

    c = _section(doc, "controller", ("variant", "switching", "epsilon"), err, ("u_max",))
    if c["variant"] not in VARIANTS:
        raise err(f"field 'controller.variant' must be one of {VARIANTS}, got {c['variant']!r}")
    if c["switching"] not in SWITCHING_KINDS:
        raise err(
            f"field 'controller.switching' must be one of {SWITCHING_KINDS}, got {c['switching']!r}"
        )
    epsilon = _number(c["epsilon"], "controller.epsilon", err)
    u_max = c.get("u_max")
    u_max = math.inf if u_max is None else _number(u_max, "controller.u_max", err)

    p = _section(doc, "plant", cls.param_names, err)
    plant = cls.from_param_values({k: _number(p[k], f"plant.{k}", err) for k in cls.param_names})

    extras = {}
    for key in ("objective", "metrics", "provenance"):
        v = doc.get(key, {})
        if not isinstance(v, dict):
            raise err(f"field '{key}' must be an object")
        extras[key] = v
    return GainsFile(
        gains=gains,
        variant=c["variant"],
        switching=c["switching"],
        epsilon=epsilon,
        u_max=u_max,
        plant=plant,
        **extras,
    )


def load_gains_file(path: str | os.PathLike) -> GainsFile:
    """Read and validate a gains file.

    Raises:
        GainsFileError: unreadable file, invalid JSON, or a schema violation; the message is
            one line naming the file and the field.
    """
    source = f"gains file {os.fspath(path)}"
    return parse_gains_json(read_json(path, source, GainsFileError), source)


def save_gains_file(path: str | os.PathLike, contents: GainsFile) -> None:
    """Validate ``contents`` and write it atomically as a ``bsmc-gains/2`` file."""
    doc = contents.to_json()
    parse_gains_json(doc, f"gains to write to {os.fspath(path)}")
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    atomic_write_bytes(path, text.encode("utf-8"))
