"""``bsmc tune``: tune the η/γ gains by gradient descent and write a SPEC §8 gains file.

The parser is added to ``bsmc``'s by :func:`add_parser`; :func:`run` executes the command.
Errors in the user's input raise the CLI's ``BadInput`` (one line, exit status 2) before
anything is written.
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
from typing import Any

DEFAULT_OUT = "gains.json"
_OBJECTIVE_KEYS = {
    "theta": "w_theta",
    "p": "w_p",
    "energy": "w_energy",
    "tv": "w_tv",
    "overshoot": "w_overshoot",
    "div": "w_div",
    "band_theta": "band_theta",
    "band_p": "band_p",
    "tau_t": "tau_t",
    "tau_e": "tau_e",
}


def add_parser(sub, cli) -> None:
    """Add the ``tune`` sub-command to ``bsmc``'s sub-parsers (``cli`` is ``bsmc_jax._cli``)."""
    from .tuner import OPTIMIZERS, SCHEDULES, TuneConfig

    d = TuneConfig()
    tun = sub.add_parser(
        "tune",
        help="tune the eta/gamma gains by gradient descent and write a gains file",
        description="Tune the eight BSMC gains by gradient descent through the batched "
        "simulation (SPEC §7) and write them as a gains file (SPEC §8). With no options: "
        "start from Table 1, tune on the default scenario ranges, write gains.json.",
    )
    c = tun.add_argument_group("controller")
    c.add_argument("--init", default="paper", metavar="paper|FILE", help="start gains (paper)")
    c.add_argument("--variant", choices=("paper", "exact"), help="law variant (paper)")
    c.add_argument("--switching", choices=("tanh", "sat", "hard"), help="switching (tanh)")
    c.add_argument("--epsilon", type=cli._finite("--epsilon"), help="boundary layer ε (0.01)")
    c.add_argument("--u-max", type=cli._finite("--u-max"), help=f"actuator limit [N] ({d.u_max:g})")
    c.add_argument(
        "--eta-bounds",
        nargs=2,
        type=cli._finite("--eta-bounds"),
        metavar=("LO", "HI"),
        help=f"bounds of every η ({d.bounds.low[0]:g} {d.bounds.high[0]:g})",
    )
    c.add_argument(
        "--gamma-bounds",
        nargs=2,
        type=cli._finite("--gamma-bounds"),
        metavar=("LO", "HI"),
        help=f"bounds of every γ ({d.bounds.low[4]:g} {d.bounds.high[4]:g})",
    )
    s = tun.add_argument_group("scenarios")
    s.add_argument(
        "--train",
        type=cli._positive_int("--train"),
        default=d.n_train,
        help=f"training scenarios ({d.n_train})",
    )
    s.add_argument(
        "--val",
        type=cli._positive_int("--val"),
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
    n.add_argument("--T", type=cli._finite("--T"), default=d.T, help=f"horizon [s] ({d.T:g})")
    n.add_argument("--dt", type=cli._finite("--dt"), default=d.dt, help=f"step [s] ({d.dt:g})")
    n.add_argument(
        "--mode", choices=("sampled", "continuous"), default=d.mode, help="law timing (sampled)"
    )
    n.add_argument(
        "--dtype", choices=("float64", "float32"), default="float64", help="precision (float64)"
    )
    n.add_argument(
        "--theta-max",
        type=cli._finite("--theta-max"),
        default=d.theta_max,
        help="divergence |θ| [rad] (1.4)",
    )
    o = tun.add_argument_group("optimisation")
    o.add_argument("--steps", type=int, default=d.steps, help=f"gradient steps ({d.steps})")
    o.add_argument(
        "--lr",
        type=cli._finite("--lr"),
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
        type=cli._finite("--clip"),
        default=d.clip,
        help=f"gradient clipping by global norm, 0 for none ({d.clip:g})",
    )
    o.add_argument(
        "--objective",
        default="",
        metavar="K=V,...",
        help="objective weights and settings: theta, p [1/s], energy [1/(N²s)], "
        "tv [1/N], overshoot, div, band_theta, band_p, tau_t [s], tau_e "
        "(defaults theta=1,p=1,energy=0.01,tv=0,overshoot=0,div=20,tau_t=0.5,"
        "tau_e=0.05,band_theta=0.01,band_p=0.01)",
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
        type=cli._positive_int("--restarts"),
        default=d.restarts,
        help="perturbed starts run together; best on validation kept (1)",
    )
    o.add_argument(
        "--val-every",
        type=cli._positive_int("--val-every"),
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
        type=cli._positive_int("--checkpoint-every"),
        default=5,
        help="steps between checkpoints (5)",
    )
    r.add_argument("--resume", action="store_true", help="continue from --checkpoint DIR")
    r.add_argument("--plot", metavar="FILE.png", help="cost and settling time against step")


def _parse_objective(text: str, aggregate: str, BadInput) -> Any:
    from .objective import Objective

    kw: dict[str, Any] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, sep, val = item.partition("=")
        if not sep or key.strip() not in _OBJECTIVE_KEYS:
            raise BadInput(
                f"--objective: unknown entry {item!r}; expected K=V with K one of "
                f"{', '.join(_OBJECTIVE_KEYS)}"
            )
        try:
            v = float(val)
        except ValueError:
            raise BadInput(f"--objective {key}: not a number: {val!r}") from None
        kw[_OBJECTIVE_KEYS[key.strip()]] = v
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


def _hard_metrics(ctrl, scenarios, plant, cfg, J: float) -> dict:
    """The SPEC §6 metrics of a batch as ``bsmc batch`` computes them, plus the objective."""
    from bsmc_jax._batch import simulate_batch, summarize

    res = simulate_batch(
        ctrl,
        scenarios,
        T=cfg.T,
        dt=cfg.dt,
        mode=cfg.mode,
        plant=plant,
        u_max=cfg.u_max,
        theta_max=cfg.theta_max,
        bands=(cfg.objective.band_theta, cfg.objective.band_p),
    )
    s = summarize(res, scenarios)
    m = s["metrics"]
    return {
        "objective": J,
        "n": s["n"],
        "success_rate": s["success_rate"],
        "n_diverged": s["n_diverged"],
        "settling_time_theta_mean": m["pendulum.settling_time"]["mean"],
        "settling_time_theta_p95": m["pendulum.settling_time"]["p95"],
        "settling_time_p_mean": m["cart.settling_time"]["mean"],
        "settling_time_p_p95": m["cart.settling_time"]["p95"],
        "energy_mean": m["input.energy"]["mean"],
        "max_abs_u_max": m["input.max_abs_u"]["max"],
        "total_variation_mean": m["input.total_variation"]["mean"],
    }


def _table(before: dict, after: dict) -> str:
    rows = [
        ("objective J", "objective"),
        ("success rate", "success_rate"),
        ("diverged", "n_diverged"),
        ("settling θ mean [s]", "settling_time_theta_mean"),
        ("settling θ p95 [s]", "settling_time_theta_p95"),
        ("settling p mean [s]", "settling_time_p_mean"),
        ("settling p p95 [s]", "settling_time_p_p95"),
        ("energy mean [N²·s]", "energy_mean"),
        ("max |u| [N]", "max_abs_u_max"),
        ("total variation u mean [N]", "total_variation_mean"),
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


def _plot_bytes(hist, fmt: str) -> bytes:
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
    a2.plot(hist.val_step, hist.val_settling_theta, "o-", ms=3, label="θ")
    a2.plot(hist.val_step, hist.val_settling_p, "s-", ms=3, label="p")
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


def run(args: argparse.Namespace, cli) -> int:
    """Execute ``bsmc tune``; ``cli`` is ``bsmc_jax._cli`` (for BadInput and helpers)."""
    BadInput = cli.BadInput
    argv = list(sys.argv)
    out = cli._check_output(args.out, "--out", (".json",))
    plot = cli._check_output(args.plot, "--plot", cli.PLOT_FORMATS)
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
    if not 0 < args.theta_max < math.pi / 2:
        raise BadInput(f"--theta-max must be in (0, π/2) rad, got {args.theta_max}")

    from bsmc_jax._gains_file import GainsFile, GainsFileError, load_gains_file

    if args.init == "paper":
        spec = GainsFile()
    else:
        try:
            spec = load_gains_file(args.init)
        except GainsFileError as e:
            raise BadInput(f"--init: {e}") from None
    ranges = cli._load_ranges(args)
    objective = _parse_objective(args.objective, args.aggregate, BadInput)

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
            spec.u_max if args.init != "paper" and math.isfinite(spec.u_max) else TuneConfig.u_max
        )
    )
    if u_max <= 0:
        raise BadInput(f"--u-max must be > 0, got {u_max}")
    try:
        cfg = TuneConfig(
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
            theta_max=args.theta_max,
        )
        if args.resume:
            check_checkpoint(args.checkpoint, cfg)
    except TuneError as e:
        raise BadInput(str(e)) from None

    # Everything the user gave is valid: from here on only the tuning itself can fail.
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    cli._enable_compilation_cache()
    import jax.numpy as jnp
    import optax

    import bsmc_jax
    from bsmc_jax import BSMC, CartPoleParams, Gains
    from bsmc_jax._gains_file import save_gains_file

    from .tuner import Tuner, from_gains, tune

    dtype = jnp.dtype(args.dtype)
    t_start = time.perf_counter()
    tuner = Tuner(cfg, dtype)
    plant = jax.tree.map(lambda v: jnp.asarray(v, dtype), CartPoleParams())

    def controller(theta):
        theta = jnp.asarray(theta, dtype)
        return BSMC(
            gains=Gains(eta=theta[:4], gamma=theta[4:]),
            epsilon=jnp.asarray(cfg.epsilon, dtype),
            variant=cfg.variant,
            switching=cfg.switching,
        )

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
        "train": _hard_metrics(controller(theta0), tuner.train, plant, cfg, J0_train),
        "validation": _hard_metrics(controller(theta0), tuner.val, plant, cfg, J0_val),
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
            f" | val {last_val['cost']:.4g}, Ts θ {last_val['settling_theta_mean']:.3g} s, "
            f"Ts p {last_val['settling_p_mean']:.3g} s"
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
        "train": _hard_metrics(tuned, tuner.train, plant, cfg, J_train),
        "validation": _hard_metrics(tuned, tuner.val, plant, cfg, J_val),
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
        plant=CartPoleParams(),
        objective=cfg.objective.to_json() | {"aggregate": cfg.objective.aggregate_label},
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
                "theta_max": cfg.theta_max,
            },
            "history": hist._asdict(),
        },
    )
    save_gains_file(out, contents)
    if plot is not None:
        from bsmc_jax._io import atomic_write_bytes

        atomic_write_bytes(plot, _plot_bytes(hist, plot.suffix[1:].lower()))

    print(_table(initial["validation"], final["validation"]))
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
