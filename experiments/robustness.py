"""Robustness study: 10 000 scenarios from the default ranges, four controllers.

BSMC with Table 1 gains, BSMC with tuned gains (``--gains``, a file from ``bsmc tune``),
LQR and conventional SMC, each simulated with ``simulate_batch`` on the same scenarios
(default ranges, ``--seed``): success rate, diverged count, the distributions of the
settling times of ``θ`` and ``p`` and of the energy (ECDFs on one figure), and the worst
cases with their parameters (replay one with ``bsmc simulate --replay``). Prints a Markdown
table and writes ``robustness.png`` and ``robustness.json`` into ``--outdir``.

Usage: ``python experiments/robustness.py --gains gains.json [--n 10000] [--T 40]``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from bsmc_jax import (  # noqa: E402
    load_gains_file,
    metric_columns,  # noqa: E402
    sample_scenarios,
    simulate_batch,
    summarize,
)
from bsmc_jax.cli.reproduce import LABELS, controllers  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", required=True, help="tuned gains file (bsmc tune)")
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--T", type=float, default=40.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--chunk", type=int, default=2500)
    ap.add_argument("--outdir", default="experiments/out")
    args = ap.parse_args()
    os.makedirs(args.outdir, exist_ok=True)
    spec = load_gains_file(args.gains)
    scen = sample_scenarios(jax.random.key(args.seed), args.n)
    names = ("bsmc_table1", "bsmc_tuned", "lqr", "smc")
    results, summaries, times = {}, {}, {}
    for name, (ctrl, u_max) in controllers(names, spec).items():
        t0 = time.perf_counter()
        res = simulate_batch(ctrl, scen, T=args.T, dt=args.dt, u_max=u_max, chunk=args.chunk)
        times[name] = time.perf_counter() - t0
        results[name] = res
        summaries[name] = summarize(res, scen, worst=5)
        print(f"{name}: {times[name]:.0f} s", flush=True)
    print(
        f"\nmachine: {platform.node()}, {os.cpu_count()} CPUs; {args.n} scenarios (seed "
        f"{args.seed}, default ranges), T = {args.T:g} s, dt = {args.dt:g} s, sampled, float64"
    )
    print(
        "| controller | success | diverged | Ts θ median / p95 [s] | Ts p median / p95 [s] "
        "| energy median / p95 [N²·s] | max |u| p95 [N] |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, s in summaries.items():
        m = s["metrics"]

        def mp(key, m=m):
            st = m[key]
            f = [("–" if st[k] is None else f"{st[k]:.3g}") for k in ("median", "p95")]
            return " / ".join(f)

        print(
            f"| {LABELS[name]} | {100 * s['success_rate']:.1f} % | {s['n_diverged']} | "
            f"{mp('pendulum.settling_time')} | {mp('cart.settling_time')} | "
            f"{mp('input.energy')} | {m['input.max_abs_u']['p95']:.3g} |"
        )
    for name, s in summaries.items():
        print(f"worst for {LABELS[name]}:")
        for w in s["worst"][:3]:
            sc = w["scenario"]
            what = (
                f"diverged at {w['t_diverged']:.3g} s"
                if w["diverged"]
                else "not settled"
                if w["settling_time"] is None
                else f"settles in {w['settling_time']:.3g} s"
            )
            print(
                f"  id {w['id']}: {what}; θ0 {sc['theta0']:.3f}, θ̇0 {sc['theta_dot0']:.3f}, "
                f"p0 {sc['p0']:.3f}, A {sc['amplitude']:.3g} N, M×{sc['M_scale']:.3f}, "
                f"l×{sc['l_scale']:.3f}"
            )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for name, res in results.items():
        cols = metric_columns(res.metrics)
        for ax, key, label in zip(
            axes,
            ("pendulum.settling_time", "cart.settling_time", "input.energy"),
            ("settling time θ [s]", "settling time p [s]", "energy Σu²dt [N²·s]"),
            strict=True,
        ):
            v = np.where(res.diverged, np.inf, cols[key])
            v = np.where(np.isnan(v), np.inf, v)  # not settled counts as never
            xs = np.sort(v)
            ax.step(xs, np.arange(1, xs.size + 1) / xs.size, where="post", label=LABELS[name])
            ax.set_xlabel(label)
    for ax in axes:
        ax.set_ylabel("fraction of scenarios ≤ x")
        ax.grid(alpha=0.3)
    axes[2].set_xscale("log")
    axes[0].legend(fontsize=8, loc="lower right")
    fig.suptitle(
        f"Robustness: {args.n} scenarios from the default ranges (ECDF; "
        "diverged or unsettled runs never reach the curve)"
    )
    fig.tight_layout()
    path = os.path.join(args.outdir, "robustness.png")
    fig.savefig(path, dpi=110)
    out = {
        "settings": vars(args),
        "wall_s": times,
        "summaries": {k: {kk: vv for kk, vv in s.items()} for k, s in summaries.items()},
    }
    with open(os.path.join(args.outdir, "robustness.json"), "w") as f:
        json.dump(
            out,
            f,
            indent=1,
            default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else str(o),
        )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
