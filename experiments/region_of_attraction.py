"""Region of attraction: grids of initial states, each cell simulated (batched).

Two grids of at least 200 × 200 initial states — ``(θ0, θ̇0)`` with ``p0 = ṗ0 = 0``, and
``(p0, θ0)`` with ``ṗ0 = θ̇0 = 0`` — on the nominal plant without disturbance, for BSMC with
Table 1 gains, BSMC with tuned gains (``--gains``) and LQR, side by side. Each cell is
coloured by ``max(settling time of θ, of p)``; black where the run diverged, grey where it
did not settle within ``T``. Writes ``region_of_attraction.png`` and a JSON of the settled
fractions into ``--outdir``. A script, not a test.

Usage: ``python experiments/region_of_attraction.py --gains gains.json [--N 200] [--T 10]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from bsmc_jax import CartPole, Scenario, load_gains_file, simulate_batch  # noqa: E402
from bsmc_jax.cli.reproduce import LABELS, controllers  # noqa: E402


def grid_scenarios(X0: np.ndarray) -> Scenario:
    """Undisturbed nominal scenarios, one per initial state (rows of ``X0``)."""
    return Scenario.default_for(CartPole, "none").with_initial_states(X0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", required=True, help="tuned gains file (bsmc tune)")
    ap.add_argument("--N", type=int, default=200, help="cells per axis")
    ap.add_argument("--T", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--theta-max", type=float, default=1.3, help="grid half-width in θ0 [rad]")
    ap.add_argument("--theta-dot-max", type=float, default=4.0, help="half-width in θ̇0 [rad/s]")
    ap.add_argument("--p-max", type=float, default=5.0, help="grid half-width in p0 [m]")
    ap.add_argument("--chunk", type=int, default=10_000)
    ap.add_argument("--outdir", default="experiments/out")
    args = ap.parse_args()
    os.makedirs(args.outdir, exist_ok=True)
    spec = load_gains_file(args.gains)
    th = np.linspace(-args.theta_max, args.theta_max, args.N)
    thd = np.linspace(-args.theta_dot_max, args.theta_dot_max, args.N)
    p = np.linspace(-args.p_max, args.p_max, args.N)
    A, Bm = np.meshgrid(th, thd, indexing="xy")  # rows: θ̇0, columns: θ0
    X1 = np.stack([0 * A.ravel(), 0 * A.ravel(), A.ravel(), Bm.ravel()], axis=1)
    C, D = np.meshgrid(p, th, indexing="xy")  # rows: θ0, columns: p0
    X2 = np.stack([C.ravel(), 0 * C.ravel(), D.ravel(), 0 * C.ravel()], axis=1)
    grids = (
        ("(θ0, θ̇0)", X1, (th, thd), ("θ0 [rad]", "θ̇0 [rad/s]")),
        ("(p0, θ0)", X2, (p, th), ("p0 [m]", "θ0 [rad]")),
    )
    names = ("bsmc_table1", "bsmc_tuned", "lqr")
    maps, fractions = {}, {}
    t0 = time.perf_counter()
    for gname, X, _, _ in grids:
        scen = grid_scenarios(X)
        for name, (ctrl, u_max) in controllers(names, spec).items():
            res = simulate_batch(ctrl, scen, T=args.T, dt=args.dt, u_max=u_max, chunk=args.chunk)
            ts = np.fmax(res.metrics["pendulum"].settling_time, res.metrics["cart"].settling_time)
            code = np.where(res.diverged, -2.0, np.where(np.isfinite(ts), ts, -1.0))
            maps[(gname, name)] = code.reshape(args.N, args.N)
            fractions[f"{gname} {name}"] = {
                "settled": float(np.mean(code >= 0)),
                "diverged": float(np.mean(code == -2)),
            }
            print(
                f"{gname} {name}: settled {100 * np.mean(code >= 0):.1f} %, diverged "
                f"{100 * np.mean(code == -2):.1f} % ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    fig, axes = plt.subplots(
        2, len(names), figsize=(4.6 * len(names), 8.4), squeeze=False, constrained_layout=True
    )
    cmap = plt.get_cmap("viridis").copy()
    for i, (gname, _, (xs, ys), (xl, yl)) in enumerate(grids):
        for j, name in enumerate(names):
            ax = axes[i][j]
            code = maps[(gname, name)]
            ext = (xs[0], xs[-1], ys[0], ys[-1])
            ax.imshow(
                np.where(code == -2, 1, np.nan),
                origin="lower",
                extent=ext,
                aspect="auto",
                cmap=ListedColormap(["black"]),
                vmin=0,
                vmax=1,
            )
            ax.imshow(
                np.where(code == -1, 1, np.nan),
                origin="lower",
                extent=ext,
                aspect="auto",
                cmap=ListedColormap(["0.6"]),
                vmin=0,
                vmax=1,
            )
            im = ax.imshow(
                np.where(code >= 0, code, np.nan),
                origin="lower",
                extent=ext,
                aspect="auto",
                cmap=cmap,
                vmin=0,
                vmax=args.T,
            )
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            f = fractions[f"{gname} {name}"]
            ax.set_title(
                f"{LABELS[name]}\nsettled {100 * f['settled']:.0f} %, "
                f"diverged {100 * f['diverged']:.0f} %",
                fontsize=9,
            )
    fig.colorbar(im, ax=axes, shrink=0.8, label="settling time max(Ts θ, Ts p) [s]")
    fig.suptitle(f"Region of attraction, T = {args.T:g} s (black: diverged, grey: not settled)")
    path = os.path.join(args.outdir, "region_of_attraction.png")
    fig.savefig(path, dpi=100)
    with open(os.path.join(args.outdir, "region_of_attraction.json"), "w") as fjs:
        json.dump(
            {
                "settings": vars(args),
                "fractions": fractions,
                "machine": platform.node(),
                "wall_s": time.perf_counter() - t0,
            },
            fjs,
            indent=1,
        )
    print(f"wrote {path} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
