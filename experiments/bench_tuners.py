"""The gradient tuner against derivative-free baselines on the same objective and budget.

For each seed (training and validation batches drawn from the default ranges with that
seed), the tuning objective of ``tuning.tuner`` is minimised by

* the gradient tuner (Adam, cosine schedule, reverse mode, ``--steps`` steps),
* CMA-ES (``evosax``), population ``--popsize``, σ₀ = 0.5 in the reparameterised gains,
* random search, uniform in the reparameterised box (gains log-uniform within the bounds),
* ``scipy.optimize.minimize(method="Nelder-Mead")`` with bounds ``|z_i| ≤ 8``,

all starting from Table 1 (random search's first sample is Table 1), under two budgets:
the same number of simulated scenario-steps as the gradient run, and the same wall time
(compilation excluded for every method). A gradient step counts as two forward passes of
the batch (the forward scan, and its rematerialisation in the backward pass). Each method
keeps the gains with the lowest training cost it saw; their validation cost (other seed)
and hard metrics are reported. A plot of the best training cost against wall time goes to
``--plot``. A script, not a test.

Usage: ``python experiments/bench_tuners.py [--seeds 0 1 2] [--steps 40] [--plot FILE.png]``
"""

from __future__ import annotations

import argparse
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


class Budget(Exception):
    """Raised inside an objective call when a derivative-free method has spent its budget."""


class Tracker:
    """Wraps the batched objective: counts scenario-steps and wall time, keeps the best."""

    def __init__(self, f, steps_per_eval: int, max_steps: float, max_time: float):
        self.f, self.per_eval = f, steps_per_eval
        self.max_steps, self.max_time = max_steps, max_time
        self.t0 = time.perf_counter()
        self.used = 0
        self.best = (math.inf, None)
        self.trace: list[tuple[float, int, float]] = []

    def exhausted(self) -> bool:
        return self.used >= self.max_steps or time.perf_counter() - self.t0 >= self.max_time

    def __call__(self, z: np.ndarray) -> float:
        if self.exhausted() and self.used > 0:  # the start is always evaluated
            raise Budget
        J = float(self.f(jnp.asarray(z, jnp.float64)))
        self.used += self.per_eval
        J = J if math.isfinite(J) else 1e12
        if J < self.best[0]:
            self.best = (J, np.array(z))
        self.trace.append((time.perf_counter() - self.t0, self.used, self.best[0]))
        return J

    def many(self, Z: np.ndarray, fv) -> np.ndarray:
        """A population at once (vmapped), counted as len(Z) evaluations."""
        if self.exhausted():
            raise Budget
        J = np.asarray(fv(jnp.asarray(Z, jnp.float64)))
        J = np.where(np.isfinite(J), J, 1e12)
        self.used += self.per_eval * len(Z)
        k = int(np.argmin(J))
        if J[k] < self.best[0]:
            self.best = (float(J[k]), np.array(Z[k]))
        self.trace.append((time.perf_counter() - self.t0, self.used, self.best[0]))
        return J


def run_seed(seed: int, args) -> dict:
    from scipy.optimize import minimize

    from bsmc_jax import num_steps
    from tuning.tuner import TuneConfig, Tuner, from_gains, make_loss

    cfg = TuneConfig(
        n_train=args.train,
        n_val=args.val,
        T=args.T,
        dt=args.dt,
        steps=args.steps,
        seed=seed,
        val_every=args.steps,
    )
    tu = Tuner(cfg)
    n = num_steps(cfg.T, cfg.dt)
    per_eval = cfg.n_train * n
    loss = make_loss(cfg)
    f_train = jax.jit(lambda z: loss(z, tu.train)[0])
    fv_train = jax.jit(jax.vmap(lambda z: loss(z, tu.train)[0]))
    f_val = jax.jit(lambda z: loss(z, tu.val))
    z0 = np.asarray(from_gains(np.asarray(cfg.init), cfg.bounds))
    # Compile everything before any clock starts.
    state = tu.init_state()
    jax.block_until_ready(tu.step(state, tu.train))
    f_train(jnp.asarray(z0)).block_until_ready()
    fv_train(jnp.asarray(np.stack([z0] * args.popsize))).block_until_ready()
    jax.block_until_ready(f_val(jnp.asarray(z0)))

    def validation(z) -> dict:
        J, parts = f_val(jnp.asarray(z))
        st, sp = (np.asarray(v) for v in parts.settling)  # the cart-pendulum's θ, then p
        ok = ~np.asarray(parts.diverged) & np.isfinite(st) & np.isfinite(sp)
        return {
            "val_cost": float(J),
            "val_success_rate": float(np.mean(ok)),
            "val_settling_theta_p95": float(np.nanpercentile(st, 95)) if np.any(ok) else None,
            "val_settling_p_p95": float(np.nanpercentile(sp, 95)) if np.any(ok) else None,
            "val_energy_mean": float(np.mean(np.asarray(parts.energy))),
        }

    out = {"seed": seed, "initial": validation(z0)}
    # Gradient tuner.
    state = tu.init_state()
    trace, best = [], (math.inf, z0)
    t0 = time.perf_counter()
    for k in range(cfg.steps):
        z_before = np.asarray(state.z[0])
        state, J, _ = tu.step(state, tu.train)
        J = float(np.asarray(J)[0])
        if math.isfinite(J) and J < best[0]:
            best = (J, z_before)
        trace.append((time.perf_counter() - t0, 2 * per_eval * (k + 1), best[0]))
    grad_time = time.perf_counter() - t0
    grad_steps = 2 * per_eval * cfg.steps
    out["gradient"] = {
        "train_cost": best[0],
        "wall_s": grad_time,
        "scenario_steps": grad_steps,
        "trace": trace,
        **validation(best[1]),
    }

    from evosax.algorithms import CMA_ES

    es = CMA_ES(population_size=args.popsize, solution=jnp.zeros(8))
    es_params = es.default_params.replace(std_init=0.5)
    es_init, es_ask, es_tell = jax.jit(es.init), jax.jit(es.ask), jax.jit(es.tell)
    # Compile CMA-ES's ask/tell before the clock starts, like everything else.
    _st = es_init(jax.random.key(0), jnp.asarray(z0), es_params)
    _, _ka, _kt = jax.random.split(jax.random.key(1), 3)
    _pop, _st2 = es_ask(_ka, _st, es_params)
    _pop = jnp.asarray(np.asarray(_pop))
    jax.block_until_ready(
        es_tell(jax.random.key(2), _pop, jnp.zeros(args.popsize), _st2, es_params)
    )

    def cma(tr: Tracker, rng_seed: int):
        key = jax.random.key(rng_seed)
        st = es_init(key, jnp.asarray(z0), es_params)
        tr(z0)
        while True:
            key, ka, kt = jax.random.split(key, 3)
            pop, st = es_ask(ka, st, es_params)
            fit = tr.many(np.asarray(pop), fv_train)
            st, _ = es_tell(kt, pop, jnp.asarray(fit), st, es_params)

    def random_search(tr: Tracker, rng_seed: int):
        rng = np.random.default_rng(rng_seed)
        tr(z0)
        while True:
            s = rng.uniform(0.0005, 0.9995, size=(args.popsize, 8))
            tr.many(np.log(s) - np.log1p(-s), fv_train)

    def nelder_mead(tr: Tracker, rng_seed: int):
        while True:  # restart from the best point whenever it converges inside the budget
            start = tr.best[1] if tr.best[1] is not None else z0
            minimize(
                tr,
                start,
                method="Nelder-Mead",
                bounds=[(-8.0, 8.0)] * 8,
                options={"maxfev": 10**9, "xatol": 1e-4, "fatol": 1e-6},
            )

    for name, method in (
        ("cma_es", cma),
        ("random_search", random_search),
        ("nelder_mead", nelder_mead),
    ):
        for budget in ("equal_steps", "equal_time"):
            tr = Tracker(
                f_train,
                per_eval,
                max_steps=grad_steps if budget == "equal_steps" else math.inf,
                max_time=grad_time if budget == "equal_time" else 3600.0,
            )
            try:
                method(tr, 1000 + seed)
            except Budget:
                pass
            out[f"{name}/{budget}"] = {
                "train_cost": tr.best[0],
                "wall_s": time.perf_counter() - tr.t0,
                "scenario_steps": tr.used,
                "trace": tr.trace,
                **validation(tr.best[1]),
            }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--train", type=int, default=16)
    ap.add_argument("--val", type=int, default=64)
    ap.add_argument("--T", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--popsize", type=int, default=8)
    ap.add_argument("--plot", help="best training cost against wall time (PNG)")
    ap.add_argument("--json", help="write every figure to this JSON file")
    args = ap.parse_args()
    print(
        f"machine: {platform.node()}, {os.cpu_count()} CPUs, JAX {jax.__version__} "
        f"({jax.default_backend()}); train {args.train}, val {args.val} scenarios, "
        f"T = {args.T:g} s, dt = {args.dt:g} s, gradient steps {args.steps}, "
        f"population {args.popsize}"
    )
    results = [run_seed(s, args) for s in args.seeds]
    methods = ["gradient"] + [
        f"{m}/{b}"
        for m in ("cma_es", "random_search", "nelder_mead")
        for b in ("equal_steps", "equal_time")
    ]
    print(
        f"\n{'method':<28}{'seed':>5}{'train J':>9}{'val J':>9}{'success':>8}"
        f"{'Ts θ p95':>9}{'Ts p p95':>9}{'energy':>8}{'wall s':>8}{'scen-steps':>12}"
    )
    for r in results:
        i = r["initial"]
        print(
            f"{'Table 1 (start)':<28}{r['seed']:>5}{'':>9}{i['val_cost']:>9.4g}"
            f"{i['val_success_rate']:>8.2f}{i['val_settling_theta_p95'] or math.nan:>9.3g}"
            f"{i['val_settling_p_p95'] or math.nan:>9.3g}{i['val_energy_mean']:>8.3g}"
        )
        for m in methods:
            x = r[m]
            print(
                f"{m:<28}{r['seed']:>5}{x['train_cost']:>9.4g}{x['val_cost']:>9.4g}"
                f"{x['val_success_rate']:>8.2f}{x['val_settling_theta_p95'] or math.nan:>9.3g}"
                f"{x['val_settling_p_p95'] or math.nan:>9.3g}{x['val_energy_mean']:>8.3g}"
                f"{x['wall_s']:>8.1f}{x['scenario_steps']:>12.3g}"
            )
    for budget in ("equal_steps", "equal_time"):
        for m in ("cma_es", "random_search", "nelder_mead"):
            wins = sum(r["gradient"]["val_cost"] < r[f"{m}/{budget}"]["val_cost"] for r in results)
            med = statistics.median(r[f"{m}/{budget}"]["val_cost"] for r in results)
            print(
                f"{budget}: gradient lower validation cost than {m} on {wins}/{len(results)} "
                f"seeds (median val J: gradient "
                f"{statistics.median(r['gradient']['val_cost'] for r in results):.4g}, "
                f"{m} {med:.4g})"
            )
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.6), squeeze=False)
        for ax, r in zip(axes[0], results, strict=True):
            for m, style in (
                ("gradient", "k-"),
                ("cma_es/equal_time", "C0-"),
                ("random_search/equal_time", "C1-"),
                ("nelder_mead/equal_time", "C2-"),
            ):
                tr = np.asarray(r[m]["trace"])
                if len(tr):
                    ax.step(tr[:, 0], tr[:, 2], style, where="post", label=m.split("/")[0])
            ax.set_yscale("log")
            ax.set_xlabel("wall time [s] (compile excluded)")
            ax.set_ylabel("best training objective J [–]")
            ax.set_title(f"seed {r['seed']}")
            ax.grid(alpha=0.3)
        axes[0][0].legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f)


if __name__ == "__main__":
    main()
