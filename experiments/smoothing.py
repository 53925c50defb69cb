"""Smoothing study: chattering of u against settling time for hard, sat and tanh switching.

The paper claims the BSMC input shows only "low-frequency vibration". On the paper's test
(``θ0 = 0.5 rad``, ``0.3 cos t`` N on ``[20, 30] s``, ``T = 40 s``, ``dt = 1 ms``, sampled,
Table 1 gains) this measures, for ``hard`` switching and for ``sat`` and ``tanh`` at several
boundary-layer widths ``ε``: the total variation of ``u`` (the chattering measure of
docs/model_and_law.md §5),
the mean power of ``u`` above 10 Hz (Parseval, ``|U(f)|²`` summed over ``|f| > 10 Hz``,
divided by ``N²``) and its share of the power of ``u − mean(u)``, and the settling times of
``θ`` and ``p``. Prints a Markdown table, writes a CSV and a figure. A script, not a test.

Usage: ``python experiments/smoothing.py [--outdir DIR] [--T 40] [--dt 0.001]``
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bsmc_jax import BSMC, paper_scenario, simulate, trajectory_metrics  # noqa: E402

EPSILONS = (0.001, 0.003, 0.01, 0.03, 0.1)


def high_frequency_power(u: np.ndarray, dt: float, f_cut: float = 10.0) -> tuple[float, float]:
    """Mean power of ``u`` above ``f_cut`` [N²] and its share of the power of ``u − mean``."""
    u = np.asarray(u, np.float64)
    U = np.fft.fft(u - u.mean())
    f = np.fft.fftfreq(u.size, dt)
    p = np.abs(U) ** 2 / u.size**2
    total = p.sum()
    high = p[np.abs(f) > f_cut].sum()
    return float(high), float(high / total) if total > 0 else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--outdir", default="experiments/out")
    ap.add_argument("--T", type=float, default=40.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    args = ap.parse_args()
    os.makedirs(args.outdir, exist_ok=True)
    scen = paper_scenario(0.5)
    t0 = time.perf_counter()
    rows = []
    cases = [("hard", None)] + [(k, e) for k in ("sat", "tanh") for e in EPSILONS]
    for kind, eps in cases:
        ctrl = BSMC(switching=kind, epsilon=jnp.asarray(0.01 if eps is None else eps))
        traj = simulate(ctrl, scen, T=args.T, dt=args.dt)
        m = trajectory_metrics(traj, scen)
        u = np.asarray(traj.u[:-1])
        hf, share = high_frequency_power(u, args.dt)
        rows.append(
            {
                "switching": kind,
                "epsilon": "" if eps is None else eps,
                "diverged": bool(traj.diverged),
                "total_variation_N": float(m.input.total_variation),
                "power_above_10Hz_N2": hf,
                "share_above_10Hz": share,
                "settling_theta_s": float(m["pendulum"].settling_time),
                "settling_p_s": float(m["cart"].settling_time),
                "recovery_p_s": float(m.recovery_time_of("cart")),
                "energy_N2s": float(m.input.energy),
                "max_abs_u_N": float(m.input.max_abs_u),
            }
        )
    elapsed = time.perf_counter() - t0
    print(
        f"machine: {platform.node()}, {os.cpu_count()} CPUs; paper's test, T = {args.T:g} s, "
        f"dt = {args.dt:g} s, sampled, Table 1 gains; {elapsed:.0f} s"
    )
    head = (
        "| switching | ε | TV of u [N] | power > 10 Hz [N²] | share > 10 Hz | Ts θ [s] | "
        "Ts p [s] | recovery p [s] | energy [N²·s] |"
    )
    print(head)
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['switching']} | {r['epsilon']} | {r['total_variation_N']:.4g} | "
            f"{r['power_above_10Hz_N2']:.3g} | {r['share_above_10Hz']:.3g} | "
            f"{r['settling_theta_s']:.4g} | {r['settling_p_s']:.4g} | {r['recovery_p_s']:.4g} | "
            f"{r['energy_N2s']:.4g} |"
        )
    with open(os.path.join(args.outdir, "smoothing.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for kind, marker in (("sat", "s-"), ("tanh", "o-")):
        sel = [r for r in rows if r["switching"] == kind]
        eps = [r["epsilon"] for r in sel]
        a1.loglog(eps, [r["total_variation_N"] for r in sel], marker, label=kind)
        a2.semilogx(eps, [r["settling_theta_s"] for r in sel], marker, label=f"{kind}: θ")
        a2.semilogx(eps, [r["settling_p_s"] for r in sel], marker, mfc="none", label=f"{kind}: p")
    hard = rows[0]
    a1.axhline(hard["total_variation_N"], color="k", ls="--", label="hard sign")
    a2.axhline(hard["settling_theta_s"], color="k", ls="--", label="hard: θ")
    a2.axhline(hard["settling_p_s"], color="0.5", ls=":", label="hard: p")
    a1.set_xlabel("boundary layer ε (in the unit of each sᵢ)")
    a1.set_ylabel("total variation of u [N]")
    a1.set_title("chattering")
    a2.set_xlabel("boundary layer ε (in the unit of each sᵢ)")
    a2.set_ylabel("settling time [s]")
    a2.set_title("settling (transient window)")
    for a in (a1, a2):
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(args.outdir, "smoothing.png")
    fig.savefig(path, dpi=110)
    print(f"wrote {path} and {os.path.join(args.outdir, 'smoothing.csv')}")


if __name__ == "__main__":
    main()
