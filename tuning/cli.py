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
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

from bsmc_jax.cli import common as cli
from bsmc_jax.cli.common import BadInput
from bsmc_jax.io.gains_doc import RawGains
from bsmc_jax.systems.catalog import TABLE1_ETA, TABLE1_GAMMA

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
    import types

    from .defaults import (
        BOUNDS_HIGH,
        BOUNDS_LOW,
        CLI_FALLBACK_METHOD,
        CLI_KNOTS,
        CLI_METHOD,
        METHODS,
        OPTIMIZERS,
        SCHEDULED_LR,
        SCHEDULED_SMOOTH,
        SCHEDULES,
        TUNE,
    )

    own = S.tune_defaults  # this system's own defaults, by TuneConfig field
    d = types.SimpleNamespace(
        **{**vars(TUNE), **own},
        variant=S.default_variant,
        u_max=S.tune_u_max,
        bounds=types.SimpleNamespace(low=BOUNDS_LOW, high=BOUNDS_HIGH),
    )
    tun = sub.add_parser(
        "tune",
        formatter_class=cli.HelpFormatter,
        epilog=cli.examples(
            "bsmc tune                                   # the defaults, writes gains.json",
            "bsmc tune --knots 16 --plot curve.png       # gains scheduled on |theta|",
            "bsmc tune --method cmaes --budget 60        # CMA-ES for 60 s (cmaes extra)",
            "bsmc tune --system crane --out crane.json",
            "bsmc tune --checkpoint ck/ --resume         # continue an interrupted run",
        ),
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
        action=argparse.BooleanOptionalAction,
        default=d.resample,
        help="draw a new training minibatch every step or CMA-ES generation (default: "
        + ("yes" if d.resample else "a fixed batch")
        + ")",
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
    o.add_argument(
        "--method",
        choices=METHODS,
        default=None,
        help="gradient (an optax optimizer, --optimizer), lbfgs, cmaes (CMA-ES) or hybrid "
        "(CMA-ES on constant gains for --hybrid-split of the run, then gradient on the "
        "schedule); "
        f"cmaes and hybrid need the cmaes package (default {CLI_METHOD}; "
        f"{CLI_FALLBACK_METHOD} with --checkpoint, --restarts or without the cmaes package)",
    )
    o.add_argument(
        "--hybrid-split",
        type=cli.finite("--hybrid-split"),
        default=d.hybrid_split,
        metavar="F",
        help=f"share of a hybrid run spent on CMA-ES (see --hybrid-knots), in (0, 1) "
        f"({d.hybrid_split:.3g})",
    )
    o.add_argument(
        "--hybrid-knots",
        type=cli.positive_int("--hybrid-knots"),
        default=d.hybrid_knots,
        metavar="K0",
        help="knots of the hybrid's CMA-ES phase, at most --knots (1: constant gains); its "
        f"schedule is refined to --knots for the gradient phase ({d.hybrid_knots})",
    )
    o.add_argument(
        "--knots",
        type=cli.positive_int("--knots"),
        default=CLI_KNOTS,
        help=f"gains scheduled on |{S.schedule_variable}| with K knots evenly spaced on "
        f"[0, {S.schedule_span:g}] {S.state_units[S.state_names.index(S.schedule_variable)]}; "
        f"1 = constant gains ({CLI_KNOTS})",
    )
    o.add_argument(
        "--smooth",
        type=cli.finite("--smooth"),
        default=own.get("smooth"),
        help="weight of the schedule's knot-to-knot roughness in the gradient methods' cost "
        + (
            f"({own['smooth']:g})"
            if "smooth" in own
            else f"({SCHEDULED_SMOOTH:g} with knots, 0 for constant gains)"
        ),
    )
    o.add_argument(
        "--budget",
        type=cli.finite("--budget"),
        metavar="SECONDS",
        default=d.budget,
        help="stop after this much tuning time (compilation excluded); learning-rate "
        "schedules run over it (default: "
        + (
            "count --steps"
            if d.budget is None
            else f"{d.budget:g}, unless --steps or --checkpoint is given"
        )
        + ")",
    )
    o.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"units of work: gradient steps, L-BFGS iterations or CMA-ES generations "
        f"({d.steps}; no limit with --budget)",
    )
    o.add_argument(
        "--popsize",
        type=cli.positive_int("--popsize"),
        default=own.get("popsize"),
        help="CMA-ES population "
        + (f"({own['popsize']})" if "popsize" in own else "(4 + 3 ln d for d parameters)"),
    )
    o.add_argument(
        "--sigma0",
        type=cli.finite("--sigma0"),
        default=d.sigma0,
        help=f"CMA-ES initial step, in the reparameterised gains ({d.sigma0:g})",
    )
    o.add_argument(
        "--hard-keep",
        type=int,
        default=d.hard_keep,
        metavar="N",
        help="CMA-ES with --resample: carry the N scenarios of each generation on which the "
        f"population's costs spread most into the next one's batch ({d.hard_keep})",
    )
    o.add_argument(
        "--warm-start",
        type=cli.finite("--warm-start"),
        default=d.warm_T,
        metavar="T_SHORT",
        help="tune on the horizon T_SHORT [s] for the first half of the run, then on --T; "
        f"0: the full horizon throughout ({'none' if d.warm_T is None else f'{d.warm_T:g}'})",
    )
    o.add_argument(
        "--lr",
        type=cli.finite("--lr"),
        default=own.get("lr"),
        help="learning rate, in the reparameterised gains "
        + (
            f"({own['lr']:g})"
            if "lr" in own
            else f"({SCHEDULED_LR:g} with knots, {d.lr:g} for constant gains)"
        ),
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
        help=f"learning-rate schedule ({d.schedule})",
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
    o.add_argument(
        "--revert",
        type=cli.int_at_least("--revert", 0),
        default=d.revert,
        metavar="N",
        help="gradient, lbfgs, hybrid (its gradient phase): after N validations without a new "
        "best, go back to the best gains with a fresh optimizer state and half the learning "
        f"rate; 0 never ({d.revert})",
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
    from .config import Objective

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


class _Start(NamedTuple):
    """Where ``--init default`` and ``--init paper`` start (what a gains file would hold)."""

    gains: RawGains
    variant: str
    switching: str = "tanh"
    epsilon: float = 0.01
    u_max: float = math.inf


def _init_rows(gains, knots: int, S) -> tuple:
    """The start gains for ``knots`` knots: 8 numbers (constant gains), or one row per knot
    read off a scheduled file's schedule at the tuner's knots (``gains``: anything with
    ``eta`` and ``gamma``, and ``variable`` and ``knots`` when scheduled)."""
    if getattr(gains, "knots", None) is None:
        return tuple(np.concatenate([gains.eta, gains.gamma]).tolist())
    from .config import TuneConfig

    at = TuneConfig.for_system(S.name, knots=knots, schedule_variable=gains.variable).knot_values
    cols = np.concatenate([np.asarray(gains.eta), np.asarray(gains.gamma)], axis=1)
    rows = np.stack([np.interp(at, np.asarray(gains.knots), c) for c in cols.T], axis=1)
    return tuple(map(tuple, rows.tolist())) if knots > 1 else tuple(rows[0].tolist())


def _rows(gains):
    """Gains as the tuner's ``(K, 8)`` rows (``(8,)`` for constant gains)."""
    import numpy as np

    eta, gamma = np.asarray(gains.eta), np.asarray(gains.gamma)
    return np.concatenate([eta, gamma], axis=-1)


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


def _plot_bytes(hist, fmt: str, S, gains=None, variable: str | None = None) -> bytes:
    """The cost and settling time against step, and, for scheduled gains, the tuned
    schedules."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from bsmc_jax import ScheduledGains

    scheduled = isinstance(gains, ScheduledGains)
    rows = 4 if scheduled else 2
    fig, axes = plt.subplots(rows, 1, figsize=(7, 3 * rows))
    a1, a2 = axes[0], axes[1]
    a1.plot(hist.step, hist.train_cost, label="training batch", lw=1)
    a1.plot(hist.val_step, hist.val_cost, "o-", label="validation batch", ms=3)
    a1.set_ylabel("objective J [–]")
    a1.set_yscale("log")
    # Plain numbers on the log axis (not 10¹, 9×10⁰, ...).
    from matplotlib.ticker import FuncFormatter, LogLocator

    a1.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 3.0, 5.0)))
    a1.yaxis.set_minor_locator(LogLocator(subs="all"))
    a1.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    a1.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    finite = [(s, c) for s, c in zip(hist.val_step, hist.val_cost, strict=True) if c == c]
    if finite:
        bs, bc = min(finite, key=lambda sc: sc[1])
        a1.plot(
            [bs], [bc], "*", color="C3", ms=12, zorder=5, label=f"best: step {bs}, J = {bc:.4g}"
        )
        a2.axvline(bs, color="C3", lw=0.8, ls="--")
    a1.legend()
    a1.grid(alpha=0.3)
    for k, (o, marker) in enumerate(zip(S.outputs, "os^v", strict=False)):
        ys = [v[k] for v in hist.val_settling]
        a2.plot(hist.val_step, ys, f"{marker}-", ms=3, label=cli.symbol(o.label))
    a2.set_ylabel("hard settling time [s]\n(validation mean, settled runs)")
    a2.set_xlabel("step (gradient step, L-BFGS iteration or CMA-ES generation)")
    a2.legend()
    a2.grid(alpha=0.3)
    if scheduled:
        unit = S.state_units[S.state_names.index(variable)]
        knots = np.asarray(gains.knots)
        for ax, vals, name in ((axes[2], gains.eta, "η"), (axes[3], gains.gamma, "γ")):
            for j in range(4):
                ax.plot(knots, np.asarray(vals)[:, j], "o-", ms=3, label=f"{name}{j + 1}")
            ax.set_ylabel(f"tuned {name}")
            ax.set_xlabel(f"|{variable}| [{unit}] (knots marked; held constant beyond)")
            ax.legend(ncol=4, fontsize=8)
            ax.grid(alpha=0.3)
    fig.suptitle("bsmc tune: cost and settling time against step")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=110)
    plt.close(fig)
    return buf.getvalue()


class _Prepared(NamedTuple):
    cfg: Any  # tuning.config.TuneConfig
    out: Path
    plot: Path | None
    fallback: str | None  # why the default method fell back to gradient, if it did


def check(args: argparse.Namespace, S) -> _Prepared:
    """Every check of the options and input files and the whole tuning configuration, without
    JAX (``S`` may be the system's metadata class). ``args`` is not changed."""
    out = cli.check_output(args.out, "--out", (".json",))
    plot = cli.check_output(args.plot, "--plot", cli.PLOT_FORMATS)
    if args.steps is not None and args.steps <= 0:
        raise BadInput(f"--steps must be > 0, got {args.steps}")
    budget = args.budget
    if not cli.given(args, "--budget") and (args.steps is not None or args.checkpoint):
        budget = None  # a system's default budget gives way to a count of steps
    if budget is not None and budget <= 0:
        raise BadInput(f"--budget must be > 0 seconds, got {budget:g}")
    if not (math.isfinite(args.sigma0) and args.sigma0 > 0):
        raise BadInput(f"--sigma0 must be > 0, got {args.sigma0:g}")
    hard_keep = args.hard_keep
    if not cli.given(args, "--hard-keep"):
        # A system's default: none for a fixed batch, at most a quarter of a smaller one.
        hard_keep = min(hard_keep, args.train // 4) if args.resample else 0
    if hard_keep and not 0 < hard_keep < args.train:
        raise BadInput(f"--hard-keep must be in [0, --train = {args.train}), got {hard_keep}")
    if hard_keep and not args.resample:
        raise BadInput("--hard-keep needs --resample (a fixed batch keeps every scenario)")
    warm_T = args.warm_start if args.warm_start != 0 else None
    if warm_T is not None and not cli.given(args, "--warm-start"):
        from .config import warm_start_problem

        if warm_start_problem(warm_T, args.T, args.dt):
            warm_T = None  # a system's default gives way to a horizon or step it does not fit
    hybrid_knots = args.hybrid_knots
    if not cli.given(args, "--hybrid-knots"):
        hybrid_knots = min(hybrid_knots, args.knots)  # a default coarser than --knots
    import importlib.util

    from .defaults import CLI_FALLBACK_METHOD, CLI_METHOD

    fallback, method = None, args.method
    if method is None:
        method = CLI_METHOD
        if args.checkpoint or args.restarts > 1:
            # Checkpoints and restarts are the gradient methods'.
            method = CLI_FALLBACK_METHOD
            fallback = "with --checkpoint" if args.checkpoint else "with --restarts"
        elif CLI_METHOD in ("cmaes", "hybrid") and importlib.util.find_spec("cmaes") is None:
            method, fallback = CLI_FALLBACK_METHOD, "without the cmaes package"
    elif method in ("cmaes", "hybrid"):
        if importlib.util.find_spec("cmaes") is None:
            raise BadInput(
                f"--method {method} needs the 'cmaes' package: pip install 'bsmc_jax[cmaes]'"
            )
    if cli.given(args, "--hard-keep") and hard_keep and method not in ("cmaes", "hybrid"):
        raise BadInput(f"--hard-keep acts on CMA-ES's generations, not --method {method}")
    if method not in ("cmaes", "hybrid"):
        hard_keep = 0  # a system's default, for the CMA-ES it does not run
    if args.checkpoint and (budget is not None or method in ("cmaes", "hybrid")):
        raise BadInput(
            "--checkpoint works with --method gradient or lbfgs counted in --steps, "
            "not with --budget or CMA-ES"
        )
    steps = args.steps if args.steps is not None else (10**9 if budget else 60)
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

    if args.init == "default":
        spec = _Start(RawGains(np.array(S.default_eta), np.array(S.default_gamma)),
                      S.default_variant)  # fmt: skip
    elif args.init == "paper":
        if S.name != "cart-pole":
            raise BadInput(f"--init paper: Table 1 is the cart-pendulum's, not the {S.name}'s")
        spec = _Start(RawGains(np.array(TABLE1_ETA), np.array(TABLE1_GAMMA)), "paper")
    else:
        spec = cli.check_gains(args, S, "--init")
    ranges = cli.load_ranges(args, S)
    objective = _parse_objective(args.objective, args.aggregate, S)

    from .config import Bounds, TuneConfig, TuneError
    from .defaults import SCHEDULED_LR, SCHEDULED_SMOOTH, TUNE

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
            init=_init_rows(spec.gains, args.knots, S),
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
            steps=steps,
            knots=args.knots,
            method=method,
            budget=budget,
            popsize=args.popsize,
            sigma0=args.sigma0,
            hard_keep=hard_keep,
            warm_T=warm_T,
            smooth=(
                args.smooth
                if args.smooth is not None
                else (0.0 if args.knots == 1 else SCHEDULED_SMOOTH)
            ),
            schedule_variable=getattr(spec.gains, "variable", None),
            lr=args.lr if args.lr is not None else (TUNE.lr if args.knots == 1 else SCHEDULED_LR),
            optimizer=args.optimizer,
            schedule=args.schedule,
            clip=args.clip,
            grad=args.grad,
            restarts=args.restarts,
            val_every=args.val_every,
            patience=args.patience,
            revert=args.revert,
            hybrid_split=args.hybrid_split,
            hybrid_knots=hybrid_knots,
            u_max=u_max,
            bounds_state=tuple(cli.bounds_of(args, S).items()),
        )
    except TuneError as e:
        raise BadInput(str(e)) from None
    return _Prepared(cfg, out, plot, fallback)


def horizon_text(cfg: Any) -> str:
    """The run's horizon as its first line names it (``cfg`` a ``TuneConfig``), with the warm
    start's where there is one."""
    text = f"T = {cfg.T:g} s"
    if cfg.warm_T is not None:
        text += f" ({cfg.warm_T:g} s for the first {cfg.warm_fraction:.0%} of the run)"
    return text


def run(args: argparse.Namespace, S) -> int:
    """Execute ``bsmc tune`` for system class ``S``."""
    argv = list(sys.argv)
    cfg, out, plot, fallback = cli.checked(args, check, S)
    if args.resume:
        from .tuner import TuneError, check_checkpoint

        try:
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
    from bsmc_jax import GainsFile, save_gains_file

    from .defaults import CLI_METHOD
    from .tuner import Tuner, from_gains, gains_to_numpy, tune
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

    theta0 = cfg.init_theta
    unit = S.state_units[S.state_names.index(cfg.variable)]
    gains_kind = (
        "constant gains"
        if cfg.knots == 1
        else f"gains scheduled on |{cfg.variable}|, {cfg.knots} knots on "
        f"[0, {cfg.knot_values[-1]:g}] {unit}"
    )
    es = f"sigma0 {cfg.sigma0:g}" + (f", population {cfg.popsize}" if cfg.popsize else "")
    es += f", keeping {cfg.hard_keep} scenarios per generation" if cfg.hard_keep else ""
    how = {
        "gradient": f"gradient ({cfg.optimizer}, lr {cfg.lr:g} {cfg.schedule}, --grad {cfg.grad})",
        "lbfgs": "L-BFGS (optax, zoom line search)",
        "cmaes": f"CMA-ES (cmaes, {es})",
        "hybrid": "hybrid: CMA-ES on "
        + ("constant gains" if cfg.hybrid_knots == 1 else f"a {cfg.hybrid_knots}-knot schedule")
        + f" ({es}) for {cfg.hybrid_split:.0%} of the run, then "
        f"{cfg.optimizer} (lr {cfg.lr:g}) on the schedule",
    }[cfg.method]
    if fallback:
        hint = ": pip install 'bsmc_jax[cmaes]'" if "cmaes" in fallback else ""
        how += (
            f" — the default {fallback} ({CLI_METHOD} did better in "
            f"experiments/bench_tuners.py{hint})"
        )
    elif not cli.given(args, "--method"):
        how += " — the default, best at the default settings in experiments/bench_tuners.py"
        if S.tune_defaults:
            how += f"; with the {S.name}'s own settings (docs/tuning.md)"
    limit = f"{cfg.budget:g} s budget" if cfg.budget is not None else f"{cfg.steps} steps"
    horizon = horizon_text(cfg)
    print(
        f"bsmc tune: {cfg.n_train} training{' (fresh each unit)' if cfg.resample else ''} + "
        f"{cfg.n_val} validation scenarios, {horizon}, "
        f"dt = {cfg.dt:g} s, {cfg.mode}, u_max = {cfg.u_max:g} {S.input_unit}, {gains_kind}, "
        f"{limit}, {args.dtype}\nmethod: {how}",
        flush=True,
    )
    J0_train, J0_val = costs(theta0)
    initial = {
        "train": _hard_metrics(controller(theta0), tuner.train, cfg, J0_train),
        "validation": _hard_metrics(controller(theta0), tuner.val, cfg, J0_val),
    }
    print(f"initial gains: objective {J0_train:.4g} (train), {J0_val:.4g} (validation)", flush=True)

    progress = cli.ProgressLine()
    show = progress.enabled
    last_val: dict = {}

    def on_step(step: int, J: float, v: dict | None) -> None:
        cli.check_interrupt()  # after each finished step
        if v is not None:
            last_val.update(v)
        if not show:
            return
        el = time.perf_counter() - t_start
        frac = tuner.clock / cfg.budget if cfg.budget else step / cfg.steps
        bar = "#" * int(24 * min(frac, 1.0))
        val = (
            f" | val {last_val['cost']:.4g}, "
            + ", ".join(
                f"Ts {cli.symbol(o.label)} {ts:.3g} s"
                for o, ts in zip(S.outputs, last_val["settling_mean"], strict=True)
            )
            if last_val
            else ""
        )
        of = f"{tuner.clock:.0f}/{cfg.budget:g} s" if cfg.budget else f"{step}/{cfg.steps}"
        progress.show(
            f"[{bar:<24}] step {step} ({of}) {el:.0f} s | train {J:.4g}{val}",
            final=step == cfg.steps,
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
    if show and progress.tty:
        print(file=sys.stderr)
    if interrupted:
        where = f"; resume with --resume --checkpoint {args.checkpoint}" if args.checkpoint else ""
        print(f"bsmc: interrupted{where}; {args.out} not written", file=sys.stderr)
        return 130
    elapsed = time.perf_counter() - t_start

    theta = _rows(result.gains)
    J_train, J_val = costs(theta)
    # Never hand back gains that score worse on validation than the ones the run started from
    # (a short run, or a first CMA-ES generation, can end above its start).
    kept_initial = math.isfinite(J0_val) and not J_val <= J0_val
    if kept_initial:
        theta, J_train, J_val = theta0, J0_train, J0_val
        result = result._replace(gains=gains_to_numpy(theta0, cfg))
    if kept_initial:
        final = initial
    else:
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
            "kept_initial_gains": kept_initial,
            "steps_to_within_5_percent": within,
            "stopped": result.stopped,
            "wall_time_s": elapsed,
            "compile_s": result.compile_s,
            "tuning_s": result.tuning_s,
            "method": cfg.method,
            "knots": cfg.knots,
            "initial_gains": {
                "eta": theta0[:, :4].tolist() if cfg.knots > 1 else theta0[0, :4].tolist(),
                "gamma": theta0[:, 4:].tolist() if cfg.knots > 1 else theta0[0, 4:].tolist(),
            },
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

        fmt = plot.suffix[1:].lower()
        atomic_write_bytes(plot, _plot_bytes(hist, fmt, S, result.gains, cfg.variable))

    print(_table(initial["validation"], final["validation"], S))
    g = result.gains
    if cfg.knots == 1:
        print(f"tuned η = {np.round(g.eta, 4).tolist()}, γ = {np.round(g.gamma, 5).tolist()}")
    else:
        print(f"tuned schedule (|{cfg.variable}| [{unit}]: η1..η4, γ1..γ4):")
        for k, e, gm in zip(g.knots, g.eta, g.gamma, strict=True):
            print(f"  {k:7.4g}: {np.round(e, 3).tolist()}, {np.round(gm, 4).tolist()}")
    drop = 100 * (J0_val - J_val) / J0_val if J0_val else math.nan
    if kept_initial:
        print(
            f"the tuned gains scored {result.best_val_cost:.4g} on validation, not below the "
            f"initial {J0_val:.4g}: wrote the initial gains"
        )
    print(
        f"validation objective {J0_val:.4g} -> {J_val:.4g} ({drop:.1f} % lower); best at step "
        f"{result.best_step} of {result.steps_done}; within 5 % of it from step "
        f"{within if within is not None else '—'}; {result.stopped}; {elapsed:.0f} s "
        f"({result.compile_s:.0f} s compiling, {result.tuning_s:.0f} s tuning)"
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
COMMAND = SimpleNamespace(name="tune", add_parser=add_parser, check=check, run=run)
