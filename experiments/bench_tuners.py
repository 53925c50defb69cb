"""Tuning methods at equal wall time, interleaved in one process (a script, not a test).

For each seed and each number of knots ``K`` (``K = 1``: constant gains; ``K > 1``: gains
scheduled on the system's unactuated coordinate), the methods of ``bsmc tune`` —

* ``gradient`` (Adam, cosine learning-rate schedule over the budget, reverse mode),
* ``cmaes`` (CMA-ES from the ``cmaes`` package, population ``4 + ⌊3 ln d⌋``, σ₀ = 0.5 in z),
* ``hybrid`` (CMA-ES on constant gains for a third of the budget, then gradient on the
  schedule),
* ``hybrid-coarse`` (the same with CMA-ES on a ``--coarse-knots`` schedule, refined to the
  ``K`` knots for the gradient; not run at ``K = 1``),

and random search (uniform in the reparameterised box, the same population per unit as
CMA-ES) run on the same objective, training batch and validation batch, starting from the
system's default gains. Compilation happens first, for every method; then the methods take
turns, **one unit of work at a time** (a gradient step or a generation, with its validation
every ``--val-every`` units), each with its own clock, until each has spent ``--budget``
seconds. A shared, noisy machine thus slows all of them alike. Each method keeps the gains
that scored best on the validation batch; those are scored on a fresh ``--test`` batch
(another seed) with the tuning objective and the hard metrics.

Prints one table per system and writes ``--json`` and ``--plot`` (test cost per method and
``K``, and the tuned schedules of the best scheduled result).

Usage: ``python experiments/bench_tuners.py [--system cart-pole] [--seeds 0 1 2]
[--knots 1 4 16] [--budget 30] [--resample] [--restarts N] [--json FILE] [--plot FILE.png]``;
``--resample`` gives every gradient step and CMA-ES generation (the hybrid's included) a
fresh training batch, ``--restarts N`` runs N perturbed gradient starts vmapped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tuning.defaults import TUNE  # noqa: E402

METHODS = ("gradient", "cmaes", "hybrid", "hybrid-coarse", "random")


class RandomSearch:
    """Uniform samples in ``|z| ≤ 4`` (gains spread over their bounds), the best on the
    training batch kept; a baseline for the other methods."""

    def __init__(self, tuner, popsize: int, seed: int):
        from tuning.tuner import from_gains

        self.rng = np.random.default_rng(seed)
        self.shape = tuner.cfg.init_theta.shape
        self.pop = popsize
        self.best = (math.inf, from_gains(tuner.cfg.init_theta, tuner.cfg.bounds))

    def prepare(self, tuner) -> None:
        pop = jnp.zeros((self.pop, *self.shape), tuner.dtype)
        tuner.compile("evaluate", tuner.place(pop), tuner.train)

    def advance(self, tuner, progress):
        z = self.rng.uniform(-4.0, 4.0, (self.pop, *self.shape))
        J = np.asarray(tuner.evaluate(z, tuner.train)[0])
        k = int(np.nanargmin(np.where(np.isfinite(J), J, np.inf)))
        if J[k] < self.best[0]:
            self.best = (float(J[k]), z[k])
        return float(J[k]), True

    def candidates(self):
        return self.best[1][None]


class Averaged:
    """A gradient method whose candidates also include the exponential moving average of its
    iterates, ``z̄ ← β z̄ + (1 − β) z`` after every step (Polyak averaging)."""

    def __init__(self, method, beta: float):
        self.method, self.beta, self.avg = method, beta, None

    def prepare(self, tuner) -> None:
        self.method.prepare(tuner)

    def advance(self, tuner, progress: float):
        out = self.method.advance(tuner, progress)
        z = np.asarray(self.method.state.z)
        self.avg = z if self.avg is None else self.beta * self.avg + (1.0 - self.beta) * z
        return out

    def candidates(self) -> np.ndarray:
        z = np.asarray(self.method.candidates())
        return z if self.avg is None else np.concatenate([z, self.avg])


def run_case(system: str, seed: int, knots: int, args) -> dict:
    """All methods for one seed and one ``K``, interleaved; returns their scores."""
    from tuning.tuner import (
        CMAESMethod,
        GradientMethod,
        HybridMethod,
        TuneConfig,
        Tuner,
        cmaes_population,
        to_gains,
    )

    base = TuneConfig.for_system(
        system,
        seed=seed,
        knots=knots,
        n_train=args.train,
        n_val=args.val,
        T=args.T,
        dt=args.dt,
        lr=args.lr if knots == 1 else args.lr_scheduled,
        budget=args.budget,
        steps=10**9,
        smooth=args.smooth if knots > 1 else 0.0,
        schedule_variable=args.schedule_variable,
        schedule_span=args.schedule_span,
        hybrid_split=args.hybrid_split,
        hybrid_knots=min(args.hybrid_knots, knots),
    )
    if args.aggregate != "mean":
        alpha = float(args.aggregate.split(":")[1])
        base = dataclasses.replace(
            base, objective=dataclasses.replace(base.objective, aggregate="cvar", alpha=alpha)
        )
    tuner = Tuner(base)
    # With --resample every gradient step and CMA-ES generation (the hybrid's too) draws a
    # fresh training batch, as `bsmc tune --resample` does; validation and random search
    # see the same batches as without it. (Before CMA-ES resampled, runs documented in
    # docs/tuning.md had CMA-ES on the fixed batch.)
    gtuner = Tuner(dataclasses.replace(base, resample=True)) if args.resample else tuner
    # With --restarts N the gradient method runs N perturbed starts vmapped together (its
    # validation keeps the best of them); the hybrid keeps one.
    rtuner = (
        Tuner(dataclasses.replace(base, resample=args.resample, restarts=args.restarts))
        if args.restarts > 1
        else gtuner
    )
    # The test batch is always scored with the mean objective, whatever was tuned for.
    test_cfg = dataclasses.replace(
        base,
        n_val=args.test,
        seed=1000 + seed,
        objective=dataclasses.replace(base.objective, aggregate="mean"),
    )
    tester = Tuner(test_cfg)  # its validation batch is the test batch
    pop = cmaes_population(8 * knots)
    methods = {
        "gradient": (
            Averaged(GradientMethod(rtuner), args.ema) if args.ema else GradientMethod(rtuner)
        ),
        "cmaes": CMAESMethod(gtuner),
        "hybrid": HybridMethod(gtuner),
        "hybrid-coarse": HybridMethod(gtuner, cmaes_knots=min(args.coarse_knots, knots)),
        "random": RandomSearch(tuner, pop, seed),
    }
    methods = {
        k: v
        for k, v in methods.items()
        if k in args.methods and not (k == "hybrid-coarse" and knots == 1)
    }
    t0 = time.perf_counter()
    own = {"gradient": rtuner, "hybrid": gtuner, "hybrid-coarse": gtuner}
    own = {k: own.get(k, tuner) for k in methods}
    for k, m in methods.items():
        m.prepare(own[k])
        tuner.compile("evaluate", tuner.place(jnp.zeros((1, knots, 8))), tuner.val)
    if args.ema and "gradient" in methods:  # the iterate(s) and their average, validated together
        n_cand = 2 * args.restarts
        tuner.compile("evaluate", tuner.place(jnp.zeros((n_cand, knots, 8))), tuner.val)
    compile_s = time.perf_counter() - t0
    clock = dict.fromkeys(methods, 0.0)
    units = dict.fromkeys(methods, 0)
    best = {k: (math.inf, None) for k in methods}
    trace = {k: [] for k in methods}

    stale = dict.fromkeys(methods, 0)  # validations since the last new best

    def validate(name, m):
        z = np.asarray(m.candidates())  # CMA-ES's candidates() is a copy already
        J = np.asarray(tuner.evaluate(z, tuner.val)[0])
        k = int(np.nanargmin(np.where(np.isfinite(J), J, np.inf)))
        if J[k] < best[name][0]:
            best[name] = (float(J[k]), z[k])
            stale[name] = 0
        else:
            stale[name] += 1
        if args.revert and name != "cmaes" and name != "random" and stale[name] >= args.revert:
            m.restart_from(own[name], best[name][1])  # back to the best, half the rate
            stale[name] = 0

    for name, m in methods.items():  # the start, outside the clocks
        validate(name, m)
    while any(c < args.budget for c in clock.values()):
        for name, m in methods.items():
            if clock[name] >= args.budget:
                continue
            t = time.perf_counter()
            m.advance(own[name], clock[name] / args.budget)
            units[name] += 1
            if units[name] % args.val_every == 0:
                validate(name, m)
            clock[name] += time.perf_counter() - t
            trace[name].append((clock[name], best[name][0]))
    out = {
        "system": system,
        "seed": seed,
        "knots": knots,
        "compile_s": compile_s,
        "aggregate": args.aggregate,
    }
    for name in methods:
        validate(name, methods[name])  # the last iterate too (not timed)
        z = best[name][1]
        J, parts = tester.evaluate(z[None], tester.val)
        settle = [np.asarray(ts[0]) for ts in parts.settling]
        out[name] = {
            "units": units[name],
            "seconds": clock[name],
            "val_cost": best[name][0],
            "test_cost": float(np.asarray(J)[0]),
            "test_diverged": float(np.mean(np.asarray(parts.diverged[0]))),
            "test_settling_p95": [
                float(np.nanpercentile(s, 95)) if np.any(np.isfinite(s)) else None for s in settle
            ],
            "gains": np.asarray(to_gains(jnp.asarray(z), base.bounds)).tolist(),
            "trace": trace[name],
        }
    start = base.init_theta
    from tuning.tuner import from_gains

    J0, _ = tester.evaluate(from_gains(start, base.bounds)[None], tester.val)
    out["start_test_cost"] = float(np.asarray(J0)[0])
    out["population"] = pop
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="cart-pole")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--knots", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--budget", type=float, default=30.0, help="seconds per method")
    ap.add_argument("--train", type=int, default=32)
    ap.add_argument("--val", type=int, default=128)
    ap.add_argument("--test", type=int, default=256)
    ap.add_argument("--T", type=float, default=12.0)
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--lr", type=float, default=0.03, help="Adam rate, constant gains")
    ap.add_argument("--lr-scheduled", type=float, default=0.1, help="Adam rate, K > 1")
    ap.add_argument("--val-every", type=int, default=5)
    ap.add_argument("--smooth", type=float, default=0.0, help="roughness weight, K > 1")
    ap.add_argument(
        "--aggregate",
        default="mean",
        help="objective aggregation while tuning (mean or cvar:ALPHA); the test cost is the mean",
    )
    ap.add_argument(
        "--resample",
        action="store_true",
        help="gradient steps and CMA-ES generations draw a fresh training batch each unit "
        "(bsmc tune --resample)",
    )
    ap.add_argument(
        "--restarts",
        type=int,
        default=1,
        help="perturbed starts the gradient method runs vmapped together (bsmc tune --restarts)",
    )
    ap.add_argument(
        "--ema",
        type=float,
        default=0.0,
        help="also validate the gradient iterates' moving average with this β (0: off)",
    )
    ap.add_argument(
        "--revert",
        type=int,
        default=0,
        help="after this many validations without a new best, the gradient method (and the "
        "hybrid in its gradient phase) goes back "
        "to its best gains with a fresh Adam state and half the learning rate (0: off)",
    )
    ap.add_argument(
        "--schedule-variable",
        help="state the scheduled gains follow (default: the system's)",
    )
    ap.add_argument(
        "--schedule-span",
        type=float,
        help="largest |variable| the knots reach (default: the system's)",
    )
    ap.add_argument(
        "--hybrid-split",
        type=float,
        default=TUNE.hybrid_split,
        help="fraction of the hybrid's budget spent in its CMA-ES phase (bsmc tune's default)",
    )
    ap.add_argument(
        "--hybrid-knots",
        type=int,
        default=1,
        help="knots of the hybrid's CMA-ES phase (1: constant gains; at most each K)",
    )
    ap.add_argument(
        "--coarse-knots",
        type=int,
        default=4,
        help="knots of hybrid-coarse's CMA-ES phase (at most each K)",
    )
    ap.add_argument("--json")
    ap.add_argument("--plot")
    args = ap.parse_args()
    if args.revert and args.ema:
        ap.error("--revert and --ema cannot be combined")
    from bsmc_jax.cli.common import (
        configure_cpu_loops,
        configure_host_devices,
        configure_host_memory,
    )

    configure_host_devices()  # as bsmc tune does
    configure_cpu_loops()
    configure_host_memory()
    print(
        f"machine: {platform.node()} ({platform.machine()}, {os.cpu_count()} cores), JAX "
        f"{jax.__version__}, {len(jax.devices())} {jax.devices()[0].platform} devices; "
        f"{args.system}, budget {args.budget:g} s per method, train {args.train}, val "
        f"{args.val}, test {args.test}, T = {args.T:g} s, dt = {args.dt:g} s",
        flush=True,
    )
    results = []
    for seed in args.seeds:
        for k in args.knots:
            r = run_case(args.system, seed, k, args)
            results.append(r)
            row = ", ".join(
                f"{m} {r[m]['test_cost']:.4f} ({r[m]['units']} u, p95 "
                + "/".join(f"{v:.2f}" for v in r[m]["test_settling_p95"] if v is not None)
                + " s)"
                for m in args.methods
                if m in r
            )
            print(
                f"seed {seed} K {k:>2}: start {r['start_test_cost']:.4f}; {row}; "
                f"compile {r['compile_s']:.0f} s",
                flush=True,
            )
            if args.json:
                with open(args.json, "w") as f:
                    json.dump({"args": vars(args), "results": results}, f)
    summarize(results, args)
    if args.plot:
        plot(results, args)


def summarize(results, args) -> None:
    print("\ntest cost (fresh batch), median over seeds:")
    print(f"{'K':>3} " + "".join(f"{m:>14}" for m in args.methods))
    for k in args.knots:
        rs = [r for r in results if r["knots"] == k]
        print(
            f"{k:>3} "
            + "".join(
                (
                    f"{statistics.median(r[m]['test_cost'] for r in rs):>14.4f}"
                    if all(m in r for r in rs)
                    else f"{'–':>14}"
                )
                for m in args.methods
            )
        )
    for seed in args.seeds:
        rs = {r["knots"]: r for r in results if r["seed"] == seed}
        kmax = max(args.knots)
        parts = []
        if kmax > 1 and kmax in rs and {"gradient", "cmaes"} <= set(args.methods):
            g, c = rs[kmax]["gradient"]["test_cost"], rs[kmax]["cmaes"]["test_cost"]
            parts.append(f"K = {kmax} gradient vs CMA-ES {100 * (g - c) / c:+.1f} %")
        if 1 in rs and any(k > 1 for k in rs):
            best_const = min(rs[1][m]["test_cost"] for m in args.methods if m in rs[1])
            best_sched = min(
                rs[k][m]["test_cost"] for k in rs if k > 1 for m in args.methods if m in rs[k]
            )
            change = 100 * (best_sched - best_const) / best_const
            parts.append(f"best scheduled vs best constant {change:+.1f} %")
        if parts:
            print(f"seed {seed}: " + "; ".join(parts))


def plot(results, args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / len(args.methods)
    for j, m in enumerate(args.methods):
        for i, k in enumerate(args.knots):
            ys = [r[m]["test_cost"] for r in results if r["knots"] == k and m in r]
            ax.scatter([i + (j - len(args.methods) / 2 + 0.5) * width] * len(ys), ys, s=14,
                       color=f"C{j}", label=m if i == 0 else None)  # fmt: skip
    ax.set_xticks(range(len(args.knots)), [f"K = {k}" for k in args.knots])
    ax.set_ylabel("test objective J [–] (lower is better)")
    ax.set_title(f"{args.system}: tuners at {args.budget:g} s each, one dot per seed")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(args.plot, dpi=110)
    print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
