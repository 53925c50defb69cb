"""``bsmc tune``: tune the η/γ gains by gradient descent and write a gains file.

A plug-in of the ``bsmc`` command (entry point ``tune`` in the ``bsmc.commands`` group, see
``pyproject.toml``): :data:`COMMAND` adds its parser and runs it. It uses only ``bsmc_jax``'s
public API, ``bsmc_jax.cli.common`` included. Errors in the user's input raise ``BadInput``
(one line, exit status 2) before anything is written.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from bsmc_jax.cli import common as cli
from bsmc_jax.cli.common import BadInput

DEFAULT_OUT = "gains.json"
_OTHER_OBJECTIVE_KEYS = {
    "energy": "w_energy",
    "tv": "w_tv",
    "overshoot": "w_overshoot",
    "div": "w_div",
    "tau_t": "tau_t",
    "tau_e": "tau_e",
}


def _output_states(S) -> list[str]:
    return [S.state_names[o.state] for o in S.outputs]


def add_parser(sub, S) -> None:
    """Add the ``tune`` sub-command for system class ``S`` to ``bsmc``'s sub-parsers."""
    from .tuner import OPTIMIZERS, SCHEDULES, TuneConfig

    d = TuneConfig.for_system(S.name)
    tun = sub.add_parser(
        "tune",
        help="tune the eta/gamma gains by gradient descent and write a gains file",
        description=f"Tune the eight BSMC gains of the {S.title} by gradient descent through "
        "the batched simulation and write them as a gains file (docs/gains_file.md). With no "
        "options: start from the system's default gains (Table 1 for the cart-pendulum), tune "
        "on its default scenario ranges, write gains.json.",
    )
    cli.add_system_option(tun, S)
    c = tun.add_argument_group("controller")
    c.add_argument(
        "--init", default="default", metavar="default|paper|FILE",
        help="start gains: the system's defaults (paper = Table 1, the cart-pendulum's), or a file",
    )  # fmt: skip
    c.add_argument("--variant", choices=("paper", "exact"), help=f"law variant ({d.variant})")
    c.add_argument("--switching", choices=("tanh", "sat", "hard"), help="switching (tanh)")
    c.add_argument("--epsilon", type=cli.finite("--epsilon"), help="boundary layer ε (0.01)")
    c.add_argument(
        "--u-max",
        type=cli.finite("--u-max"),
        help=f"actuator limit [{S.input_unit}] ({d.u_max:g})",
    )
    c.add_argument(
        "--eta-bounds",
        nargs=2,
        type=cli.finite("--eta-bounds"),
        metavar=("LO", "HI"),
        help=f"bounds of every η ({d.bounds.low[0]:g} {d.bounds.high[0]:g})",
    )
    c.add_argument(
        "--gamma-bounds",
        nargs=2,
        type=cli.finite("--gamma-bounds"),
        metavar=("LO", "HI"),
        help=f"bounds of every γ ({d.bounds.low[4]:g} {d.bounds.high[4]:g})",
    )
    s = tun.add_argument_group("scenarios")
    s.add_argument(
        "--train",
        type=cli.positive_int("--train"),
        default=d.n_train,
        help=f"training scenarios ({d.n_train})",
    )
    s.add_argument(
        "--val",
        type=cli.positive_int("--val"),
        default=d.n_val,
        help=f"validation scenarios, another seed ({d.n_val})",
    )
    s.add_argument(
        "--resample",
        action="store_true",
        help="draw a new training minibatch every step (default: a fixed batch)",
    )
    s.add_argument("--seed", type=int, default=d.seed, help="seed (0): train seed, +1 validation")
    s.add_argument("--ranges", metavar="FILE", help="sampling ranges (JSON); default ranges else")
    n = tun.add_argument_group("numerics")
    n.add_argument("--T", type=cli.finite("--T"), default=d.T, help=f"horizon [s] ({d.T:g})")
    n.add_argument("--dt", type=cli.finite("--dt"), default=d.dt, help=f"step [s] ({d.dt:g})")
    n.add_argument(
        "--mode", choices=("sampled", "continuous"), default=d.mode, help="law timing (sampled)"
    )
    n.add_argument(
        "--dtype", choices=("float64", "float32"), default="float64", help="precision (float64)"
    )
    cli.add_bound_options(n, S)
    o = tun.add_argument_group("optimisation")
    o.add_argument("--steps", type=int, default=d.steps, help=f"gradient steps ({d.steps})")
    o.add_argument(
        "--lr",
        type=cli.finite("--lr"),
        default=d.lr,
        help=f"learning rate, in the reparameterised gains ({d.lr:g})",
    )
    o.add_argument(
        "--optimizer",
        default=d.optimizer,
        help=f"optax optimizer by name ({d.optimizer}; one of {', '.join(OPTIMIZERS)})",
    )
    o.add_argument(
        "--schedule",
        choices=SCHEDULES,
        default=d.schedule,
        help="learning-rate schedule (constant)",
    )
    o.add_argument(
        "--clip",
        type=cli.finite("--clip"),
        default=d.clip,
        help=f"gradient clipping by global norm, 0 for none ({d.clip:g})",
    )
    o.add_argument(
        "--objective",
        default="",
        metavar="K=V,...",
        help="objective weights and settings: "
        + ", ".join(f"{n} [1/s]" for n in _output_states(S))
        + f", energy [1/({cli.energy_unit(S.input_unit)})], tv, overshoot, div, "
        + ", ".join(f"band_{n}" for n in _output_states(S))
        + ", tau_t [s], tau_e (defaults "
        + ",".join(f"{n}=1" for n in _output_states(S))
        + ",energy=0.01,tv=0,overshoot=0,div=20,tau_t=0.5,tau_e=0.05,"
        + ",".join(
            f"band_{n}={o.band:g}" for n, o in zip(_output_states(S), S.outputs, strict=True)
        )
        + ")",
    )
    o.add_argument(
        "--aggregate",
        default="mean",
        metavar="mean|cvar:ALPHA",
        help="aggregation over scenarios (mean)",
    )
    o.add_argument(
        "--grad",
        choices=("rev", "fwd"),
        default=d.grad,
        help="reverse mode (checkpointed scan) or forward-mode sensitivities (rev)",
    )
    o.add_argument(
        "--restarts",
        type=cli.positive_int("--restarts"),
        default=d.restarts,
        help="perturbed starts run together; best on validation kept (1)",
    )
    o.add_argument(
        "--val-every",
        type=cli.positive_int("--val-every"),
        default=d.val_every,
        help=f"validate every K steps ({d.val_every})",
    )
    o.add_argument(
        "--patience",
        type=int,
        default=d.patience,
        help="stop after P validations without improvement, 0 never (0)",
    )
    r = tun.add_argument_group("output")
    r.add_argument(
        "--out",
        default=DEFAULT_OUT,
        metavar="FILE.json",
        help=f"gains file to write ({DEFAULT_OUT})",
    )
    r.add_argument("--checkpoint", metavar="DIR", help="save the tuner state here")
    r.add_argument(
        "--checkpoint-every",
        type=cli.positive_int("--checkpoint-every"),
        default=5,
        help="steps between checkpoints (5)",
    )
    r.add_argument("--resume", action="store_true", help="continue from --checkpoint DIR")
    r.add_argument("--plot", metavar="FILE.png", help="cost and settling time against step")


def _parse_objective(text: str, aggregate: str, S) -> Any:
    from .objective import Objective

    states = _output_states(S)
    weights = [1.0] * len(states)
    bands = [float(o.band) for o in S.outputs]
    keys = [*states, *(f"band_{n}" for n in states), *_OTHER_OBJECTIVE_KEYS]
    kw: dict[str, Any] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or key not in keys:
            raise BadInput(
                f"--objective: unknown entry {item!r}; expected K=V with K one of {', '.join(keys)}"
            )
        try:
            v = float(val)
        except ValueError:
            raise BadInput(f"--objective {key}: not a number: {val!r}") from None
        if key in states:
            weights[states.index(key)] = v
        elif key.startswith("band_"):
            bands[states.index(key[5:])] = v
        else:
            kw[_OTHER_OBJECTIVE_KEYS[key]] = v
    kw["w_outputs"], kw["bands"] = tuple(weights), tuple(bands)
    if aggregate == "mean":
        kw["aggregate"] = "mean"
    elif aggregate.startswith("cvar:"):
        try:
            kw["alpha"] = float(aggregate[5:])
        except ValueError:
            raise BadInput(f"--aggregate {aggregate}: alpha is not a number") from None
        kw["aggregate"] = "cvar"
    else:
        raise BadInput(f"--aggregate {aggregate!r}: expected mean or cvar:ALPHA (e.g. cvar:0.9)")
    try:
        return Objective(**kw)
    except ValueError as e:
        raise BadInput(f"--objective: {e}") from None


def _hard_metrics(ctrl, scenarios, cfg, J: float) -> dict:
    """The metrics of a batch as ``bsmc batch`` computes them, plus the objective."""
    from bsmc_jax import simulate_batch, summarize

    res = simulate_batch(
        ctrl,
        scenarios,
        T=cfg.T,
        dt=cfg.dt,
        mode=cfg.mode,
        plant=ctrl.system,
        limits=cfg.limits,
        bands=cfg.objective.bands,
    )
    s = summarize(res, scenarios, system=ctrl.system)
    m = s["metrics"]
    out = {
        "objective": J,
        "n": s["n"],
        "success_rate": s["success_rate"],
        "n_diverged": s["n_diverged"],
    }
    S = ctrl.system
    for o, n in zip(S.outputs, _output_states(S), strict=True):
        out[f"settling_time_{n}_mean"] = m[f"{o.name}.settling_time"]["mean"]
        out[f"settling_time_{n}_p95"] = m[f"{o.name}.settling_time"]["p95"]
    out |= {
        "energy_mean": m["input.energy"]["mean"],
        "max_abs_u_max": m["input.max_abs_u"]["max"],
        "total_variation_mean": m["input.total_variation"]["mean"],
    }
    return out


def _table(before: dict, after: dict, S) -> str:
    rows = [
        ("objective J", "objective"),
        ("success rate", "success_rate"),
        ("diverged", "n_diverged"),
    ]
    for n, o in zip(_output_states(S), S.outputs, strict=True):
        sym = cli.symbol(o.label)
        rows += [
            (f"settling {sym} mean [s]", f"settling_time_{n}_mean"),
            (f"settling {sym} p95 [s]", f"settling_time_{n}_p95"),
        ]
    u = S.input_unit
    rows += [
        (f"energy mean [{cli.energy_unit(u)}]", "energy_mean"),
        (f"max |u| [{u}]", "max_abs_u_max"),
        (f"total variation u mean [{u}]", "total_variation_mean"),
    ]

    def f(v):
        return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4g}"

    lines = [f"{'validation batch':<28}{'initial':>12}{'tuned':>12}{'change':>10}"]
    for label, k in rows:
        a, b = before.get(k), after.get(k)
        ch = ""
        if isinstance(a, int | float) and isinstance(b, int | float) and a and math.isfinite(a):
            ch = f"{100 * (b - a) / abs(a):+.1f} %"
        lines.append(f"{label:<28}{f(a):>12}{f(b):>12}{ch:>10}")
    return "\n".join(lines)


def _plot_bytes(hist, fmt: str, S) -> bytes:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    a1.plot(hist.step, hist.train_cost, label="training batch", lw=1)
    a1.plot(hist.val_step, hist.val_cost, "o-", label="validation batch", ms=3)
    a1.set_ylabel("objective J [–]")
    a1.set_yscale("log")
    a1.legend()
    a1.grid(alpha=0.3)
    for k, (o, marker) in enumerate(zip(S.outputs, "os^v", strict=False)):
        ys = [v[k] for v in hist.val_settling]
        a2.plot(hist.val_step, ys, f"{marker}-", ms=3, label=cli.symbol(o.label))
    a2.set_ylabel("hard settling time [s]\n(validation mean, settled runs)")
    a2.set_xlabel("gradient step")
    a2.legend()
    a2.grid(alpha=0.3)
    fig.suptitle("bsmc tune: cost and settling time against step")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=110)
    plt.close(fig)
    return buf.getvalue()


def run(args: argparse.Namespace, S) -> int:
    """Execute ``bsmc tune`` for system class ``S``."""
    argv = list(sys.argv)
    out = cli.check_output(args.out, "--out", (".json",))
    plot = cli.check_output(args.plot, "--plot", cli.PLOT_FORMATS)
    if args.steps <= 0:
        raise BadInput(f"--steps must be > 0, got {args.steps}")
    if args.resume and not args.checkpoint:
        raise BadInput("--resume needs --checkpoint DIR")
    if args.checkpoint:
        ck = Path(args.checkpoint)
        if ck.exists() and not ck.is_dir():
            raise BadInput(f"--checkpoint {ck}: not a folder")
        if args.resume and not (ck / "tuner_state.json").is_file():
            raise BadInput(f"--checkpoint {ck}: no tuner checkpoint to resume from")
        if not ck.exists() and not ck.parent.is_dir():
            raise BadInput(f"--checkpoint {ck}: folder {ck.parent} does not exist")
    cli.check_limits_args(args, S)

    from bsmc_jax import GainsFile, GainsFileError, load_gains_file

    if args.init == "default":
        spec = GainsFile.for_system(S())
    elif args.init == "paper":
        if S.name != "cart-pole":
            raise BadInput(f"--init paper: Table 1 is the cart-pendulum's, not the {S.name}'s")
        spec = GainsFile()
    else:
        try:
            spec = load_gains_file(args.init)
        except GainsFileError as e:
            raise BadInput(f"--init: {e}") from None
        if spec.system != S.name:
            raise BadInput(
                f"--init: gains file {args.init} is for the {spec.system} system, not "
                f"{S.name} (add --system {spec.system})"
            )
    ranges = cli.load_ranges(args, S)
    objective = _parse_objective(args.objective, args.aggregate, S)

    import numpy as np

    from .tuner import Bounds, TuneConfig, TuneError, check_checkpoint

    d = Bounds()
    lo, hi = list(d.low), list(d.high)
    if args.eta_bounds:
        lo[:4], hi[:4] = [args.eta_bounds[0]] * 4, [args.eta_bounds[1]] * 4
    if args.gamma_bounds:
        lo[4:], hi[4:] = [args.gamma_bounds[0]] * 4, [args.gamma_bounds[1]] * 4
    u_max = (
        args.u_max
        if args.u_max is not None
        else (
            spec.u_max
            if args.init not in ("paper", "default") and math.isfinite(spec.u_max)
            else S.tune_u_max
        )
    )
    if u_max <= 0:
        raise BadInput(f"--u-max must be > 0, got {u_max}")
    try:
        cfg = TuneConfig(
            system=S.name,
            objective=objective,
            ranges=ranges,
            bounds=Bounds(low=tuple(lo), high=tuple(hi)),
            init=tuple(np.concatenate([spec.gains.eta, spec.gains.gamma]).tolist()),
            variant=args.variant or spec.variant,
            switching=args.switching or spec.switching,
            epsilon=spec.epsilon if args.epsilon is None else args.epsilon,
            n_train=args.train,
            n_val=args.val,
            resample=args.resample,
            seed=args.seed,
            T=args.T,
            dt=args.dt,
            mode=args.mode,
            steps=args.steps,
            lr=args.lr,
            optimizer=args.optimizer,
            schedule=args.schedule,
            clip=args.clip,
            grad=args.grad,
            restarts=args.restarts,
            val_every=args.val_every,
            patience=args.patience,
            u_max=u_max,
            bounds_state=tuple(cli.bounds_of(args, S).items()),
        )
        if args.resume:
            check_checkpoint(args.checkpoint, cfg)
    except TuneError as e:
        raise BadInput(str(e)) from None

    # Everything the user gave is valid: from here on only the tuning itself can fail.
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    cli.enable_compilation_cache()
    import jax.numpy as jnp
    import optax

    import bsmc_jax
    from bsmc_jax import save_gains_file

    from .tuner import Tuner, from_gains, tune
    from .tuner import controller as make_controller

    dtype = jnp.dtype(args.dtype)
    t_start = time.perf_counter()
    tuner = Tuner(cfg, dtype)

    def controller(theta):
        return make_controller(jnp.asarray(theta, dtype), cfg)

    def costs(theta) -> tuple[float, float]:
        """The objective of gains ``theta`` on the training and the validation batch."""
        z = jnp.asarray(from_gains(np.asarray(theta), cfg.bounds), dtype)[None]
        return (
            float(tuner.evaluate(z, tuner.train)[0][0]),
            float(tuner.evaluate(z, tuner.val)[0][0]),
        )

    theta0 = np.asarray(cfg.init)
    print(
        f"bsmc tune: {cfg.n_train} training + {cfg.n_val} validation scenarios, T = {cfg.T:g} s, "
        f"dt = {cfg.dt:g} s, {cfg.mode}, u_max = {cfg.u_max:g} N, {cfg.optimizer} lr "
        f"{cfg.lr:g}, {cfg.steps} steps, --grad {cfg.grad}, {args.dtype}",
        flush=True,
    )
    J0_train, J0_val = costs(theta0)
    initial = {
        "train": _hard_metrics(controller(theta0), tuner.train, cfg, J0_train),
        "validation": _hard_metrics(controller(theta0), tuner.val, cfg, J0_val),
    }
    print(f"initial gains: objective {J0_train:.4g} (train), {J0_val:.4g} (validation)", flush=True)

    show = sys.stderr.isatty() or bool(os.environ.get("BSMC_PROGRESS"))
    last_val: dict = {}

    def on_step(step: int, J: float, v: dict | None) -> None:
        if v is not None:
            last_val.update(v)
        if not show:
            return
        el = time.perf_counter() - t_start
        bar = "#" * int(24 * step / cfg.steps)
        val = (
            f" | val {last_val['cost']:.4g}, "
            + ", ".join(
                f"Ts {cli.symbol(o.label)} {ts:.3g} s"
                for o, ts in zip(S.outputs, last_val["settling_mean"], strict=True)
            )
            if last_val
            else ""
        )
        end = "\n" if step == cfg.steps else "\r"
        print(
            f"\r[{bar:<24}] step {step}/{cfg.steps} {el:.0f} s | train {J:.4g}{val}",
            end=end,
            file=sys.stderr,
            flush=True,
        )

    interrupted = False
    try:
        result = tune(
            cfg,
            dtype=dtype,
            checkpoint=args.checkpoint,
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
            on_step=on_step,
            tuner=tuner,
        )
    except TuneError as e:
        raise BadInput(str(e)) from None
    except KeyboardInterrupt:
        interrupted = True
        result = None
    if show:
        print(file=sys.stderr)
    if interrupted:
        where = f"; resume with --resume --checkpoint {args.checkpoint}" if args.checkpoint else ""
        print(f"bsmc: interrupted{where}; {args.out} not written", file=sys.stderr)
        return 130
    elapsed = time.perf_counter() - t_start

    theta = np.concatenate([result.gains.eta, result.gains.gamma])
    J_train, J_val = costs(theta)
    tuned = controller(theta)
    final = {
        "train": _hard_metrics(tuned, tuner.train, cfg, J_train),
        "validation": _hard_metrics(tuned, tuner.val, cfg, J_val),
    }
    hist = result.history
    target = result.best_val_cost
    within = next(
        (
            s
            for s, c in zip(hist.val_step, hist.val_cost, strict=True)
            if math.isfinite(c) and abs(c - target) <= 0.05 * abs(target)
        ),
        None,
    )
    contents = GainsFile(
        gains=result.gains,
        variant=cfg.variant,
        switching=cfg.switching,
        epsilon=cfg.epsilon,
        u_max=cfg.u_max,
        plant=S(),
        objective=cfg.objective.to_json(S) | {"aggregate": cfg.objective.aggregate_label},
        metrics={
            "initial": initial,
            "train": final["train"],
            "validation": final["validation"],
        },
        provenance={
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "bsmc_jax": getattr(bsmc_jax, "__version__", "0.1.0"),
            "jax": jax.__version__,
            "optax": optax.__version__,
            "machine": f"{platform.node()} {platform.machine()}, {jax.default_backend()}",
            "devices": len(jax.local_devices()),
            "command": " ".join(["bsmc", *argv[1:]]) if argv else "bsmc tune",
            "seed": cfg.seed,
            "steps": result.steps_done,
            "best_step": result.best_step,
            "steps_to_within_5_percent": within,
            "stopped": result.stopped,
            "wall_time_s": elapsed,
            "initial_gains": {"eta": list(cfg.init[:4]), "gamma": list(cfg.init[4:])},
            "tuner": {k: v for k, v in cfg.to_json().items() if k not in ("objective", "ranges")},
            "scenarios": {
                "ranges": cfg.ranges.to_json(),
                "train": {"seed": cfg.seeds["train"], "n": cfg.n_train},
                "validation": {"seed": cfg.seeds["validation"], "n": cfg.n_val},
                "minibatch_seed": cfg.seeds["minibatch"] if cfg.resample else None,
                "T": cfg.T,
                "dt": cfg.dt,
                "mode": cfg.mode,
                "dtype": args.dtype,
                "u_max": cfg.u_max,
                "bounds": dict(cfg.bounds_state or ()),
            },
            "history": hist._asdict(),
        },
    )
    save_gains_file(out, contents)
    if plot is not None:
        from bsmc_jax import atomic_write_bytes

        atomic_write_bytes(plot, _plot_bytes(hist, plot.suffix[1:].lower(), S))

    print(_table(initial["validation"], final["validation"], S))
    g = result.gains
    print(f"tuned η = {np.round(g.eta, 4).tolist()}, γ = {np.round(g.gamma, 5).tolist()}")
    drop = 100 * (J0_val - J_val) / J0_val if J0_val else math.nan
    print(
        f"validation objective {J0_val:.4g} -> {J_val:.4g} ({drop:.1f} % lower); best at step "
        f"{result.best_step} of {result.steps_done}; within 5 % of it from step "
        f"{within if within is not None else '—'}; {result.stopped}; {elapsed:.0f} s"
    )
    print(f"wrote {out}")
    if plot is not None:
        print(f"wrote {plot}")
    if result.stopped == "non-finite objective":
        print(
            f"bsmc: the objective became non-finite at step {result.steps_done}; "
            f"kept the best gains so far (step {result.best_step}) in {out}",
            file=sys.stderr,
        )
        return 1
    return 0


#: The plug-in object that ``bsmc`` loads (entry point ``tune``).
COMMAND = SimpleNamespace(name="tune", add_parser=add_parser, run=run)
