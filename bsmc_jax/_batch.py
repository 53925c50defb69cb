"""Batches of scenarios: vmapped, chunked, sharded over devices, with streaming metrics."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._metrics import DEFAULT_BAND, TrajectoryMetrics
from ._plant import CartPoleParams
from ._scenario import Scenario
from ._simulate import (
    MODES,
    Controller,
    Trajectory,
    _check_concrete_limits,
    _simulate,
    num_steps,
    scenario_features,
)
from ._streaming import stream_metrics


class BatchResult(NamedTuple):
    """Per-scenario results of :func:`simulate_batch`, as NumPy arrays with a leading axis.

    Attributes:
        metrics: :class:`TrajectoryMetrics` of every scenario.
        diverged, t_diverged, singular, min_abs_coeff, max_abs_u_demand: as in
            :class:`Trajectory`.
        recovery_window: whether the run has samples at or after ``t_off``.
        trajectories: decimated trajectories of the scenarios in ``trajectory_ids`` (or
            ``None``).
        trajectory_ids: indices of those scenarios.
    """

    metrics: TrajectoryMetrics
    diverged: np.ndarray
    t_diverged: np.ndarray
    singular: np.ndarray
    min_abs_coeff: np.ndarray
    max_abs_u_demand: np.ndarray
    recovery_window: np.ndarray
    trajectories: Trajectory | None = None
    trajectory_ids: np.ndarray | None = None

    @property
    def success(self) -> np.ndarray:
        """Settled and not diverged: finite transient settling times of ``θ`` and ``p``, and
        finite recovery times wherever the run has a recovery window ``[t_off, T]``."""
        m = self.metrics
        ok = ~self.diverged & np.isfinite(m.pendulum.settling_time)
        ok &= np.isfinite(m.cart.settling_time)
        recovered = np.isfinite(m.pendulum_recovery_time) & np.isfinite(m.cart_recovery_time)
        return ok & (recovered | ~self.recovery_window)


@functools.partial(jax.jit, static_argnames=("n", "dt", "mode", "features"))
def _run_chunk(controller, scenarios, plant, limits, bands, *, n, dt, mode, features):
    def one(sc: Scenario):
        return stream_metrics(
            controller, sc, plant, limits, n=n, dt=dt, mode=mode, features=features, bands=bands
        )

    return jax.vmap(one)(scenarios)


def batch_size(scenarios: Scenario) -> int:
    shape = np.shape(scenarios.x0)
    if len(shape) != 2 or shape[1] != 4:
        raise ValueError(f"a batch of scenarios needs x0 of shape (B, 4), got {shape}")
    return shape[0]


def _take(tree: Any, idx: np.ndarray) -> Any:
    return jax.tree.map(lambda a: np.asarray(a)[idx], tree)


def _to_host(tree: Any) -> Any:
    def get(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        return np.asarray(a)

    return jax.tree.map(get, tree)


def simulate_batch(
    controller: Controller,
    scenarios: Scenario,
    *,
    T: float = 40.0,
    dt: float = 1e-3,
    mode: str = "sampled",
    plant: CartPoleParams | None = None,
    u_max: float = math.inf,
    theta_max: float = 1.4,
    p_max: float = 50.0,
    coeff_min: float = 1e-3,
    bands: tuple[float, float] = (DEFAULT_BAND, DEFAULT_BAND),
    chunk: int | None = None,
    devices: Sequence[jax.Device] | None = None,
    record: Sequence[int] | None = None,
    decimate: int = 10,
    progress: Callable[[int, int], None] | None = None,
    sink: list | None = None,
) -> BatchResult:
    """Simulate a batch of scenarios and return every scenario's SPEC §6 metrics.

    The metrics are computed inside the scan (``jax.vmap`` of :func:`stream_metrics`), so
    memory is O(batch): no array of size batch × steps is made unless ``record`` asks for the
    trajectories of a few scenarios. The batch runs in chunks of ``chunk`` scenarios (default:
    all at once), each sharded over ``devices`` along a 1-D mesh axis ``"batch"``
    (default: every local device), so the same call uses every GPU or TPU of a host. For a
    multi-host run, call ``jax.distributed.initialize()`` in every process, draw the same
    scenarios in each (same seed), and pass ``devices=jax.devices()``: the mesh then spans all
    hosts and the results are gathered on every process.

    Args:
        controller: the controller, e.g. :class:`BSMC`.
        scenarios: a :class:`Scenario` with a leading batch axis (see :func:`sample_scenarios`).
        T, dt, mode, plant, u_max, theta_max, p_max, coeff_min: as in :func:`simulate`.
        bands: absolute settling bands ``(θ [rad], p [m])``.
        chunk: scenarios per compiled call; the last chunk is padded, so every chunk has the
            same shape and compiles once.
        devices: devices to shard each chunk over.
        record: indices of scenarios whose (decimated) trajectories are also returned.
        decimate: keep every ``decimate``-th sample of recorded trajectories.
        progress: called as ``progress(done, total)`` after each chunk.
        sink: a list that receives each finished chunk's results as they come, so a caller
            interrupted mid-batch keeps what was done (see :func:`batch_result_from_chunks`).

    Returns:
        :class:`BatchResult` with NumPy arrays.
    """
    n = num_steps(T, dt)
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
    B = batch_size(scenarios)
    if B < 1:
        raise ValueError("the batch is empty")
    chunk = B if chunk is None else chunk
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    ids = None
    if record is not None and len(record) > 0:
        ids = np.asarray(record, dtype=int)
        if np.any(ids < 0) or np.any(ids >= B):
            raise ValueError(f"record indices must be in [0, {B}), got {ids.tolist()}")
    if not isinstance(decimate, int) or decimate < 1:
        raise ValueError(f"decimate must be a positive integer, got {decimate!r}")
    plant = CartPoleParams() if plant is None else plant
    _check_concrete_limits(scenarios, theta_max)
    scenarios = jax.tree.map(np.asarray, scenarios)
    features = scenario_features(scenarios)
    limits = (u_max, theta_max, p_max, coeff_min)
    devices = list(jax.local_devices() if devices is None else devices)
    n_dev = len(devices)
    chunk = min(chunk, B)
    chunk = n_dev * math.ceil(chunk / n_dev)
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))

    parts = [] if sink is None else sink
    for start in range(0, B, chunk):
        idx = np.minimum(np.arange(start, start + chunk), B - 1)
        sc = jax.device_put(_take(scenarios, idx), sharding)
        out = _run_chunk(
            controller, sc, plant, limits, bands, n=n, dt=float(dt), mode=mode, features=features
        )
        out = _to_host(out)
        keep = min(chunk, B - start)
        parts.append(jax.tree.map(lambda a, keep=keep: a[:keep], out))
        if progress is not None:
            progress(start + keep, B)
    result = batch_result_from_chunks(parts)

    trajectories = None
    if record is not None and len(record) > 0:
        subset = _take(scenarios, ids)
        sim = jax.vmap(
            lambda s: _simulate(
                controller,
                s,
                plant,
                limits,
                n=n,
                dt=float(dt),
                mode=mode,
                k=decimate,
                features=features,
            )
        )
        trajectories = _to_host(sim(subset))
    return result._replace(trajectories=trajectories, trajectory_ids=ids)


def batch_result_from_chunks(parts: list) -> BatchResult:
    """Join the per-chunk results collected in ``simulate_batch``'s ``sink`` (the first
    ``sum(len)`` scenarios, in order)."""
    res = jax.tree.map(lambda *a: np.concatenate(a), *parts)
    return BatchResult(**res._asdict())


def metric_columns(metrics: TrajectoryMetrics) -> dict[str, np.ndarray]:
    """Flatten batched metrics into ``{"pendulum.settling_time": array, ...}``."""
    cols = {}
    for name, value in metrics._asdict().items():
        if hasattr(value, "_asdict"):
            for sub, v in value._asdict().items():
                cols[f"{name}.{sub}"] = np.asarray(v)
        else:
            cols[name] = np.asarray(value)
    return cols


_X0_NAMES = ("p0", "p_dot0", "theta0", "theta_dot0")


def scenario_columns(scenarios: Scenario) -> dict[str, np.ndarray]:
    """Flatten a batch of scenarios into named columns (vector fields get ``[i]`` suffixes)."""
    cols = {}
    for f in dataclasses.fields(scenarios):
        a = np.asarray(getattr(scenarios, f.name))
        if a.ndim == 1:
            cols[f.name] = a
        else:
            names = _X0_NAMES if f.name == "x0" else None
            for i in range(a.shape[1]):
                cols[names[i] if names else f"{f.name}[{i}]"] = a[:, i]
    return cols


def scenario_from_columns(row: dict[str, float]) -> Scenario:
    """Inverse of :func:`scenario_columns` for one row (e.g. read back from ``bsmc batch``'s
    CSV), so that any scenario of a batch can be replayed on its own.

    Raises:
        ValueError: naming the first missing column.
    """
    values = {}
    for f in dataclasses.fields(Scenario):
        template = np.asarray(getattr(Scenario(), f.name))
        if template.ndim == 0:
            names = [f.name]
        else:
            names = (
                list(_X0_NAMES)
                if f.name == "x0"
                else [f"{f.name}[{i}]" for i in range(template.shape[0])]
            )
        missing = [k for k in names if k not in row]
        if missing:
            raise ValueError(f"missing scenario column '{missing[0]}'")
        v = np.array([row[k] for k in names], dtype=np.float64)
        if f.name == "key":
            values[f.name] = v.astype(np.uint32)
        else:
            values[f.name] = v[0] if template.ndim == 0 else v
    return Scenario(**values)


def _stats(v: np.ndarray) -> dict[str, float | int | None]:
    finite = v[np.isfinite(v)]
    if finite.size == 0:
        return {"count": 0, "mean": None, "median": None, "p95": None, "max": None}
    return {
        "count": int(finite.size),
        "mean": float(np.mean(finite)),
        "median": float(np.median(finite)),
        "p95": float(np.percentile(finite, 95)),
        "max": float(np.max(finite)),
    }


def summarize(result: BatchResult, scenarios: Scenario, worst: int = 5) -> dict[str, Any]:
    """Summary statistics of a batch (JSON-ready): success rate, diverged count, statistics
    of each metric over the finite cases, and the worst scenarios with their parameters.

    Worst first: diverged runs (earliest divergence first), then runs that did not settle,
    then the longest ``max(settling time of θ, settling time of p)``.
    """
    m = metric_columns(result.metrics)
    success = result.success
    B = success.shape[0]
    ts = np.fmax(m["pendulum.settling_time"], m["cart.settling_time"])
    unsettled = ~np.isfinite(ts)
    score = np.where(
        result.diverged,
        2e12 - np.where(np.isfinite(result.t_diverged), result.t_diverged, 0.0),
        np.where(unsettled, 1e12, np.nan_to_num(ts)),
    )
    order = np.argsort(-score, kind="stable")[: min(worst, B)]
    scen_cols = scenario_columns(scenarios)

    def clean(v: float) -> float | None:
        return float(v) if np.isfinite(v) else None

    scen_cols = {k: v for k, v in scen_cols.items() if not k.startswith("key")}
    worst_cases = [
        {
            "id": int(i),
            "diverged": bool(result.diverged[i]),
            "t_diverged": clean(result.t_diverged[i]),
            "settling_time": clean(ts[i]),
            "scenario": {k: float(v[i]) for k, v in scen_cols.items()},
        }
        for i in order
    ]
    return {
        "n": int(B),
        "success_rate": float(np.mean(success)),
        "n_success": int(np.sum(success)),
        "n_diverged": int(np.sum(result.diverged)),
        "n_singular": int(np.sum(result.singular)),
        "metrics": {k: _stats(v) for k, v in m.items()},
        "worst": worst_cases,
    }
