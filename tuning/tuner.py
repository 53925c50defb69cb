"""Gradient-descent tuning of the eight BSMC gains through the batched simulation, for any
system.

One jitted step: sample (or reuse) the training scenarios, evaluate the objective and its
gradient with respect to unconstrained parameters ``z`` (reverse mode with ``jax.checkpoint``
on the scan body, or forward-mode sensitivities), update ``z`` with optax. The gains are
``lo·(hi/lo)^σ(z)`` inside user bounds (``lo + (hi − lo)·σ(z)`` where ``lo = 0``), so every
iterate is feasible. Every ``val_every`` steps the held-out validation batch is evaluated;
the gains that scored best on it are kept, and training stops early after ``patience``
validations without improvement.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bsmc_jax import (
    BSMC,
    Features,
    Gains,
    Limits,
    ScenarioRanges,
    atomic_write_bytes,
    get_system,
    num_steps,
    sample_scenarios,
    system_class,
)

from .objective import Objective, ScenarioCost, aggregate, scenario_cost

GRAD_MODES = ("rev", "fwd")
SCHEDULES = ("constant", "cosine", "exponential")
#: optax optimizers accepted by name (each takes ``learning_rate``).
OPTIMIZERS = (
    "adam",
    "adamw",
    "nadam",
    "radam",
    "adabelief",
    "amsgrad",
    "lion",
    "lamb",
    "rmsprop",
    "sgd",
    "adagrad",
    "yogi",
)
GAIN_NAMES = tuple(f"eta{i}" for i in range(1, 5)) + tuple(f"gamma{i}" for i in range(1, 5))


class TuneError(ValueError):
    """An impossible tuning setting or an unusable checkpoint; the message names it."""


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Lower and upper bounds of ``(η1..η4, γ1..γ4)``; ``low`` may be 0 only for ``γ``."""

    low: tuple[float, ...] = (0.1,) * 4 + (1e-4,) * 4
    high: tuple[float, ...] = (25.0,) * 4 + (0.5,) * 4

    def __post_init__(self) -> None:
        for name in ("low", "high"):
            v = getattr(self, name)
            if len(v) != 8 or not all(isinstance(x, int | float) and math.isfinite(x) for x in v):
                raise TuneError(f"bounds {name} must be 8 finite numbers (η1..η4, γ1..γ4)")
        for i, (lo, hi) in enumerate(zip(self.low, self.high, strict=True)):
            g = GAIN_NAMES[i]
            if lo >= hi:
                raise TuneError(f"bounds for {g}: lower {lo} must be < upper {hi}")
            if lo < 0 or (i < 4 and lo <= 0):
                raise TuneError(f"bounds for {g}: lower {lo} must be {'> 0' if i < 4 else '>= 0'}")

    def check(self, theta: np.ndarray, what: str) -> None:
        for i, v in enumerate(theta):
            if not self.low[i] < v < self.high[i]:
                raise TuneError(
                    f"{what} {GAIN_NAMES[i]} = {v:g} is outside the bounds "
                    f"({self.low[i]:g}, {self.high[i]:g})"
                )

    def to_json(self) -> dict:
        return {"low": list(self.low), "high": list(self.high)}


def to_gains(z: jax.Array, bounds: Bounds) -> jax.Array:
    """Unconstrained ``z`` (8,) → gains ``(η, γ)`` (8,) strictly inside the bounds."""
    lo, hi = np.asarray(bounds.low), np.asarray(bounds.high)
    logbox = lo > 0
    s = jax.nn.sigmoid(z)
    log_lo = np.log(np.where(logbox, lo, 1.0))
    log_hi = np.log(np.where(logbox, hi, 1.0))
    return jnp.where(logbox, jnp.exp(log_lo + (log_hi - log_lo) * s), lo + (hi - lo) * s)


def from_gains(theta: np.ndarray, bounds: Bounds) -> np.ndarray:
    """Inverse of :func:`to_gains` (NumPy, for the starting point)."""
    lo, hi = np.asarray(bounds.low), np.asarray(bounds.high)
    theta = np.asarray(theta, np.float64)
    with np.errstate(divide="ignore"):
        s = np.where(
            lo > 0,
            (np.log(theta) - np.log(np.where(lo > 0, lo, 1.0)))
            / (np.log(hi) - np.log(np.where(lo > 0, lo, 1.0))),
            (theta - lo) / (hi - lo),
        )
    return np.log(s) - np.log1p(-s)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Everything that defines a tuning run (and must match on ``--resume``).

    The defaults are those of ``bsmc tune`` for the cart-pendulum: about two minutes on a
    2-core CPU. ``system`` names the plant; ``objective`` and ``ranges`` must be that
    system's (:meth:`for_system` builds a configuration with its defaults).
    """

    system: str = "cart-pole"
    objective: Objective = dataclasses.field(default_factory=Objective)
    ranges: ScenarioRanges = dataclasses.field(default_factory=ScenarioRanges)
    bounds: Bounds = dataclasses.field(default_factory=Bounds)
    init: tuple[float, ...] = tuple(np.concatenate([Gains().eta, Gains().gamma]).tolist())
    variant: str = "paper"
    switching: str = "tanh"
    epsilon: float = 0.01
    n_train: int = 32
    n_val: int = 128
    resample: bool = False
    seed: int = 0
    T: float = 12.0
    dt: float = 2e-3
    mode: str = "sampled"
    steps: int = 60
    lr: float = 0.03
    optimizer: str = "adam"
    schedule: str = "cosine"
    clip: float = 1.0
    grad: str = "rev"
    restarts: int = 1
    restart_scale: float = 0.5
    val_every: int = 5
    patience: int = 0
    u_max: float = 30.0
    bounds_state: tuple[tuple[str, float], ...] | None = None

    @classmethod
    def for_system(cls, system: str, **kwargs) -> TuneConfig:
        """A configuration with ``system``'s default objective, ranges, gains and variant."""
        sc = system_class(system)
        kwargs.setdefault("objective", Objective.for_system(sc))
        kwargs.setdefault("ranges", ScenarioRanges(sc))
        kwargs.setdefault("init", tuple(sc.default_eta) + tuple(sc.default_gamma))
        kwargs.setdefault("variant", sc.default_variant)
        kwargs.setdefault("u_max", sc.tune_u_max)
        return cls(system=system, **kwargs)

    @property
    def limits(self) -> Limits:
        return Limits(
            u_max=self.u_max,
            bounds=None if self.bounds_state is None else dict(self.bounds_state),
        )

    def __post_init__(self) -> None:
        try:
            sc = system_class(self.system)
        except ValueError as e:
            raise TuneError(str(e)) from None
        if self.ranges.system is not sc:
            raise TuneError(f"the ranges are {self.ranges.system.name}'s, not {self.system}'s")
        if len(self.objective.w_outputs) != len(sc.outputs):
            raise TuneError(f"the objective needs one weight per output of {self.system}")

        def positive_int(name):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise TuneError(f"{name} must be a positive integer, got {v!r}")

        for name in ("n_train", "n_val", "steps", "restarts", "val_every"):
            positive_int(name)
        if not isinstance(self.patience, int) or self.patience < 0:
            raise TuneError(f"patience must be an integer >= 0, got {self.patience!r}")
        if self.grad not in GRAD_MODES:
            raise TuneError(f"unknown gradient mode {self.grad!r}; expected rev or fwd")
        if self.optimizer not in OPTIMIZERS:
            raise TuneError(
                f"unknown optimizer {self.optimizer!r}; expected one of {', '.join(OPTIMIZERS)}"
            )
        if self.schedule not in SCHEDULES:
            raise TuneError(f"unknown schedule {self.schedule!r}; expected {SCHEDULES}")
        for name in ("lr", "clip", "epsilon", "restart_scale"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0 or (v == 0 and name in ("lr", "epsilon")):
                raise TuneError(f"{name} must be a finite number > 0, got {v}")
        try:
            num_steps(self.T, self.dt)
        except ValueError as e:
            raise TuneError(str(e)) from None
        self.bounds.check(np.asarray(self.init), "initial gain")

    def fingerprint(self) -> str:
        """Hash of every setting (the step count included: the schedule depends on it)."""
        d = self.to_json()
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["ranges"] = self.ranges.to_json()
        d["bounds"] = self.bounds.to_json()
        d["init"] = list(self.init)
        d["u_max"] = None if math.isinf(self.u_max) else self.u_max
        d["objective"] = self.objective.to_json(system_class(self.system))
        d["bounds_state"] = None if self.bounds_state is None else dict(self.bounds_state)
        return d

    @property
    def seeds(self) -> dict[str, int]:
        """PRNG seeds of the training batch, the validation batch and resampled minibatches."""
        return {"train": self.seed, "validation": self.seed + 1, "minibatch": self.seed + 2}


class History(NamedTuple):
    """Per step: training cost; per validation: cost and the mean hard settling time of each
    output (settled runs; one list per validation)."""

    step: list
    train_cost: list
    val_step: list
    val_cost: list
    val_settling: list


class TuneResult(NamedTuple):
    gains: Gains
    best_step: int
    steps_done: int
    history: History
    stopped: str  # "finished", "early stop", "non-finite objective"
    best_val_cost: float


def controller(theta: jax.Array, cfg: TuneConfig) -> BSMC:
    """The controller of gains ``theta`` (8,) on ``cfg``'s system, in ``theta``'s dtype."""
    theta = jnp.asarray(theta)
    system = jax.tree.map(lambda v: jnp.asarray(v, theta.dtype), get_system(cfg.system))
    return BSMC(
        gains=Gains(eta=theta[:4], gamma=theta[4:]),
        epsilon=jnp.asarray(cfg.epsilon, theta.dtype),
        system=system,
        variant=cfg.variant,
        switching=cfg.switching,
    )


def batch_parts(theta: jax.Array, scenarios, cfg: TuneConfig) -> ScenarioCost:
    """Per-scenario objective parts for gains ``theta`` (8,), vmapped over ``scenarios``.

    With several local devices (and a batch that divides evenly) each device simulates its
    share (``shard_map``): the partitioner, left to itself, runs the reverse-mode scan of a
    sharded batch about 45 times slower than one device (measured on the 2-core CPU)."""
    sharding = batch_sharding(scenarios.x0.shape[0])
    if sharding is None:
        return _local_parts(theta, scenarios, cfg)
    from jax.sharding import PartitionSpec as P

    return jax.shard_map(
        lambda th, sc: _local_parts(th, sc, cfg),
        mesh=sharding.mesh,
        in_specs=(P(), P("batch")),
        out_specs=P("batch"),
        check_vma=False,  # the scan's initial carry is per-device but built from constants
    )(theta, scenarios)


def _local_parts(theta: jax.Array, scenarios, cfg: TuneConfig) -> ScenarioCost:
    ctrl = controller(theta, cfg)
    plant = ctrl.system
    limits = cfg.limits
    n = num_steps(cfg.T, cfg.dt)

    def one(s):
        return scenario_cost(
            ctrl,
            s,
            plant,
            limits,
            cfg.objective,
            n=n,
            dt=cfg.dt,
            mode=cfg.mode,
            features=Features(deltas=True, noise=_has_noise(cfg.ranges)),
        )

    return jax.vmap(one)(scenarios)


def _has_noise(r: ScenarioRanges) -> bool:
    return any(max(abs(a), abs(b)) > 0 for k, (a, b) in r.values.items() if k.startswith("noise_"))


def make_loss(cfg: TuneConfig) -> Callable:
    """``loss(z, scenarios) -> (J, parts)`` in the unconstrained parameters."""

    def loss(z, scenarios):
        parts = batch_parts(to_gains(z, cfg.bounds), scenarios, cfg)
        return aggregate(parts.cost, parts.diverged, cfg.objective), parts

    return loss


def value_and_grad(cfg: TuneConfig) -> Callable:
    """``f(z, scenarios) -> ((J, parts), dJ/dz)`` in the configured gradient mode."""
    loss = make_loss(cfg)
    if cfg.grad == "rev":
        return jax.value_and_grad(loss, has_aux=True)

    def fwd(z, scenarios):
        def with_value(z_):
            J, parts = loss(z_, scenarios)
            return J, (J, parts)

        g, (J, parts) = jax.jacfwd(with_value, has_aux=True)(z)
        return (J, parts), g

    return fwd


def make_optimizer(cfg: TuneConfig) -> optax.GradientTransformation:
    if cfg.schedule == "constant":
        lr = cfg.lr
    elif cfg.schedule == "cosine":
        lr = optax.cosine_decay_schedule(cfg.lr, cfg.steps, alpha=0.1)
    else:
        lr = optax.exponential_decay(cfg.lr, cfg.steps, 0.1)
    opt = getattr(optax, cfg.optimizer)(learning_rate=lr)
    if cfg.clip > 0:
        opt = optax.chain(optax.clip_by_global_norm(cfg.clip), opt)
    return opt


class TrainState(NamedTuple):
    z: jax.Array  # (K, 8) unconstrained parameters, one row per start
    opt_state: Any
    step: jax.Array


def scenario_batches(cfg: TuneConfig, dtype) -> tuple[Any, Any]:
    """The fixed training batch and the validation batch (as ``bsmc batch --seed`` draws)."""
    s = cfg.seeds
    train = sample_scenarios(jax.random.key(s["train"]), cfg.n_train, cfg.ranges, dtype=dtype)
    val = sample_scenarios(jax.random.key(s["validation"]), cfg.n_val, cfg.ranges, dtype=dtype)
    return train, val


def batch_sharding(n: int):
    """A sharding of a batch of ``n`` scenarios over the local devices along its leading
    axis, or ``None`` with one device or when ``n`` does not divide evenly."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.local_devices()
    if len(devices) < 2 or n % len(devices):
        return None
    return NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))


def _place(tree, sharding):
    return tree if sharding is None else jax.device_put(tree, sharding)


class Tuner:
    """The jitted pieces of one tuning configuration."""

    def __init__(self, cfg: TuneConfig, dtype=jnp.float64):
        self.cfg = cfg
        self.dtype = jnp.dtype(dtype)
        self.opt = make_optimizer(cfg)
        self.train, self.val = scenario_batches(cfg, self.dtype)
        # Spread the scenarios over the local devices (on a CPU: one per core, when the
        # process asked XLA for them), so that one step uses every core.
        self.sharding = batch_sharding(cfg.n_train)
        self.train = _place(self.train, self.sharding)
        self.val = _place(self.val, batch_sharding(cfg.n_val))
        self.traces = 0  # how often the step function was traced (compiled)
        vg = value_and_grad(cfg)
        loss = make_loss(cfg)
        minibatch_key = jax.random.key(cfg.seeds["minibatch"])

        def one_start(z, opt_state, scenarios):
            (J, parts), g = vg(z, scenarios)
            finite = jnp.isfinite(J) & jnp.all(jnp.isfinite(g))
            updates, new_opt = self.opt.update(g, opt_state, z)
            new_z = optax.apply_updates(z, updates)
            keep = lambda a, b: jnp.where(finite, a, b)  # noqa: E731
            return keep(new_z, z), jax.tree.map(keep, new_opt, opt_state), J, finite

        def step(state: TrainState, train):
            self.traces += 1
            if cfg.resample:
                key = jax.random.fold_in(minibatch_key, state.step)
                train = sample_scenarios(key, cfg.n_train, cfg.ranges, dtype=self.dtype)
                if self.sharding is not None:
                    train = jax.lax.with_sharding_constraint(train, self.sharding)
            z, opt_state, J, finite = jax.vmap(one_start, in_axes=(0, 0, None))(
                state.z, state.opt_state, train
            )
            return TrainState(z, opt_state, state.step + 1), J, finite

        def evaluate(z, scenarios):
            J, parts = jax.vmap(loss, in_axes=(0, None))(z, scenarios)
            return J, parts

        self.step = jax.jit(step)
        self._evaluate = jax.jit(evaluate)

    def place(self, tree):
        """``tree`` replicated on the devices the batch is sharded over (as the step returns
        its state), so that the compiled step and evaluation are reused, not recompiled for
        another input placement."""
        if self.sharding is None:
            return tree
        from jax.sharding import NamedSharding, PartitionSpec

        return jax.device_put(tree, NamedSharding(self.sharding.mesh, PartitionSpec()))

    def evaluate(self, z, scenarios):
        """Objective and parts of the starts ``z`` (K, 8) on ``scenarios``."""
        return self._evaluate(self.place(z), scenarios)

    def snapshot(self, state: TrainState, best: dict, hist: History) -> None:
        """Remember the last completely finished step (for an interrupt)."""
        self._snap = (state, dict(best), History(*[list(v) for v in hist]))

    def restore(self) -> tuple[TrainState, dict, History]:
        return self._snap

    def init_state(self) -> TrainState:
        cfg = self.cfg
        z0 = from_gains(np.asarray(cfg.init), cfg.bounds)
        rng = np.random.default_rng(cfg.seed)
        z = np.stack(
            [z0]
            + [z0 + cfg.restart_scale * rng.standard_normal(8) for _ in range(cfg.restarts - 1)]
        )
        z = jnp.asarray(z, self.dtype)
        opt_state = jax.vmap(self.opt.init)(z)
        return self.place(TrainState(z=z, opt_state=opt_state, step=jnp.asarray(0, jnp.int32)))


def tune(
    cfg: TuneConfig,
    *,
    dtype=jnp.float64,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 5,
    resume: bool = False,
    on_step: Callable[[int, float, dict | None], None] | None = None,
    tuner: Tuner | None = None,
) -> TuneResult:
    """Run the tuner; returns the gains that scored best on the validation batch.

    Args:
        cfg: the configuration.
        dtype: float64 (default) or float32.
        checkpoint: folder for the tuner state, written atomically every
            ``checkpoint_every`` steps and at the end.
        resume: continue from the state in ``checkpoint`` (same configuration required);
            the result equals that of an uninterrupted run.
        on_step: called after each step with ``(step, train cost, validation or None)``.
        tuner: a prepared :class:`Tuner` for ``cfg`` (to reuse its compiled functions).
    """
    tuner = tuner or Tuner(cfg, dtype)
    ck = Path(checkpoint) if checkpoint is not None else None
    state = tuner.init_state()
    best = {"cost": math.inf, "z": np.asarray(state.z[0]), "step": 0, "since": 0}
    hist = History([], [], [], [], [])
    if resume:
        if ck is None:
            raise TuneError("--resume needs --checkpoint DIR")
        state, best, hist = load_checkpoint(ck, cfg, state)
        state = tuner.place(state)

    def validate(state: TrainState, step: int) -> dict:
        J, parts = tuner.evaluate(state.z, tuner.val)
        J = np.asarray(J)
        k = int(np.nanargmin(np.where(np.isfinite(J), J, np.inf))) if np.any(np.isfinite(J)) else 0
        means = []
        for ts in parts.settling:
            ts = np.asarray(ts[k])
            means.append(float(np.nanmean(ts)) if np.any(np.isfinite(ts)) else math.nan)
        v = {"cost": float(J[k]), "start": k, "settling_mean": means}
        hist.val_step.append(step)
        hist.val_cost.append(v["cost"])
        hist.val_settling.append(means)
        if math.isfinite(v["cost"]) and v["cost"] < best["cost"]:
            best.update(cost=v["cost"], z=np.asarray(state.z[k]), step=step, since=0)
        else:
            best["since"] += 1
        return v

    if int(state.step) == 0 and not hist.val_step:
        validate(state, 0)
    tuner.snapshot(state, best, hist)
    try:
        state = _loop(tuner, state, best, hist, validate, on_step, ck, checkpoint_every)
    except KeyboardInterrupt:
        # Keep the last step that finished completely (update, validation, history): a
        # later resume then repeats exactly what an uninterrupted run does next.
        if ck is not None:
            save_checkpoint(ck, cfg, *tuner.restore())
        raise
    stopped = tuner.stopped
    if ck is not None:
        save_checkpoint(ck, cfg, state, best, hist)
    theta = np.asarray(to_gains(jnp.asarray(best["z"], tuner.dtype), cfg.bounds), np.float64)
    return TuneResult(
        gains=Gains(eta=theta[:4], gamma=theta[4:]),
        best_step=int(best["step"]),
        steps_done=int(state.step),
        history=hist,
        stopped=stopped,
        best_val_cost=float(best["cost"]),
    )


def _loop(tuner, state, best, hist, validate, on_step, ck, checkpoint_every):
    cfg = tuner.cfg
    tuner.stopped = "finished"
    while int(state.step) < cfg.steps:
        state, J, finite = tuner.step(state, tuner.train)
        step = int(state.step)
        J = np.asarray(J)
        if not np.all(np.asarray(finite)):
            hist.step.append(step)
            hist.train_cost.append(float(np.min(J)))
            tuner.stopped = "non-finite objective"
            if on_step:
                on_step(step, float(np.min(J)), None)
            break
        hist.step.append(step)
        hist.train_cost.append(float(np.min(J)))
        v = validate(state, step) if step % cfg.val_every == 0 or step == cfg.steps else None
        if on_step:
            on_step(step, float(np.min(J)), v)
        if ck is not None and (step % checkpoint_every == 0 or step == cfg.steps):
            save_checkpoint(ck, cfg, state, best, hist)
        tuner.snapshot(state, best, hist)
        if v is not None and cfg.patience and best["since"] >= cfg.patience:
            tuner.stopped = "early stop"
            break
    return state


# --- checkpoints ------------------------------------------------------------------------

_STATE_FILE = "tuner_state.npz"
_META_FILE = "tuner_state.json"


def save_checkpoint(folder: Path, cfg: TuneConfig, state: TrainState, best: dict, hist) -> None:
    """Write the tuner state atomically (arrays first, then the JSON that points at them)."""
    folder.mkdir(parents=True, exist_ok=True)
    leaves = jax.tree.leaves(state)
    import io

    buf = io.BytesIO()
    np.savez(buf, *[np.asarray(v) for v in leaves], best_z=np.asarray(best["z"]))
    step = int(state.step)
    name = f"{_STATE_FILE[:-4]}.{step}.npz"
    atomic_write_bytes(folder / name, buf.getvalue())
    meta = {
        "fingerprint": cfg.fingerprint(),
        "step": step,
        "arrays": name,
        "best": {k: v for k, v in best.items() if k != "z"},
        "history": hist._asdict(),
    }
    atomic_write_bytes(folder / _META_FILE, json.dumps(meta).encode())
    for old in folder.glob(f"{_STATE_FILE[:-4]}.*.npz"):
        if old.name != name:
            old.unlink(missing_ok=True)


def check_checkpoint(folder: str | os.PathLike, cfg: TuneConfig) -> dict:
    """Read a checkpoint's metadata; raises :class:`TuneError` unless it belongs to ``cfg``."""
    folder = Path(folder)
    meta_path = folder / _META_FILE
    if not meta_path.is_file():
        raise TuneError(f"no tuner checkpoint in {folder} (expected {_META_FILE})")
    try:
        meta = json.loads(meta_path.read_text())
        if not isinstance(meta, dict) or not (folder / meta["arrays"]).is_file():
            raise ValueError("its array file is missing")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise TuneError(f"unreadable tuner checkpoint in {folder}: {e}") from None
    if meta.get("fingerprint") != cfg.fingerprint():
        raise TuneError(
            f"the checkpoint in {folder} was made with other settings; "
            "rerun with the same options, or without --resume"
        )
    if meta.get("step", 0) > cfg.steps:
        raise TuneError(
            f"the checkpoint in {folder} is at step {meta['step']}, past --steps {cfg.steps}"
        )
    return meta


def load_checkpoint(folder: Path, cfg: TuneConfig, template: TrainState):
    meta = check_checkpoint(folder, cfg)
    try:
        arrays = np.load(folder / meta["arrays"])
    except (OSError, ValueError) as e:
        raise TuneError(f"unreadable tuner checkpoint in {folder}: {e}") from None
    treedef = jax.tree.structure(template)
    n = treedef.num_leaves
    leaves = [jnp.asarray(arrays[f"arr_{i}"]) for i in range(n)]
    for new, old in zip(leaves, jax.tree.leaves(template), strict=True):
        if new.shape != old.shape:
            raise TuneError(f"the checkpoint in {folder} does not match this configuration")
    leaves = [a.astype(b.dtype) for a, b in zip(leaves, jax.tree.leaves(template), strict=True)]
    state = jax.tree.unflatten(treedef, leaves)
    best = dict(meta["best"], z=np.asarray(arrays["best_z"]))
    hist = History(**meta["history"])
    return state, best, hist
