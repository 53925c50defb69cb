"""Why the paper's Table 2 BSMC column cannot be reproduced: checks anyone can rerun.

1. The linearised closed loop (cart-pendulum, Table 1 gains, tanh switching, ε = 0.01) at the
   origin: its poles, and the shortest 2 % settling time the slowest pole allows.
2. The cart's printed pair (peak ≈ 1 m at 0.457 s, settled at 0.564 s): the acceleration and
   force a move of about 1 m in 0.107 s needs, against the paper's Fig. 4 axis (−60 to 40 N).
3. The model with the paper's printed sign (−(4/3)U in p̈) under the same law: does any
   initial state converge?
4. A grid of interpretations (variant × switching × controller timing × settling band) from
   the paper's case and from nearby initial states (bands b_abs = 0.01 or 0.05 rad, m): the
   smallest settling times reached.

Usage: ``python experiments/paper_fidelity.py`` (about a minute on a 2-core CPU).
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from bsmc_jax import (  # noqa: E402
    BSMC,
    CartPole,
    Status,
    paper_scenario,
    simulate,
    trajectory_metrics,
)
from bsmc_jax.systems.cart_pole import cart_pole_dynamics  # noqa: E402


def poles() -> np.ndarray:
    ctrl = BSMC()
    system = CartPole()

    def closed(x):
        return system.dynamics(x, ctrl(x, 0.0).u)

    A = np.asarray(jax.jacfwd(closed)(jnp.zeros(4)))
    return np.linalg.eigvals(A)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PrintedSign(CartPole):
    """The cart-pendulum with the paper's printed ``−(4/3)U`` in ``p̈`` (a plant only)."""

    def dynamics(self, x, force, delta2=0.0, delta4=0.0):
        P = self.params
        good = cart_pole_dynamics(P, x, force, delta2, delta4)
        r = 4 / 3 * (P.M + P.m) - P.m * jnp.cos(x[2]) ** 2
        U = force + P.m * P.l * x[3] ** 2 * jnp.sin(x[2])
        return good.at[1].add(-2 * (4 / 3) * U / r)


def main() -> None:
    ev = poles()
    print("1. poles of the linearised closed loop (Table 1 gains):")
    for z in sorted(ev, key=lambda z: (z.real, z.imag)):
        print(f"   {z.real:+.3f} {z.imag:+.3f}j")
    slow = max(z.real for z in ev)
    print(f"   slowest real part {slow:.3f} 1/s: a 2 % settling needs exp({slow:.3f} t) <= 0.02, "
          f"t >= ln(50)/{-slow:.3f} = {math.log(50) / -slow:.2f} s")  # fmt: skip

    d, t = 1.0, 0.564 - 0.457
    a = 4 * d / t**2  # accelerate half the way, decelerate the other half, from rest to rest
    print(
        f"2. moving the cart {d:g} m in {t:.3f} s from rest to rest needs |p̈| >= 4d/t² = "
        f"{a:.0f} m/s², i.e. |u| >= (M + m)·{a:.0f} = {1.1 * a:.0f} N (Fig. 4 spans -60..40 N)"
    )

    print("3. the printed sign, same law, 14 initial states, T = 10 s:")
    x0s = [(0, 0, th, 0) for th in (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, -0.5)]
    x0s += [(p, 0, 0.1, 0) for p in (0.1, -0.1, 0.5)]
    x0s += [(0, v, 0.0, 0) for v in (0.1, -0.1)] + [(0, 0, 0.0, w) for w in (0.1, -0.1)]
    settled = 0
    for x0 in x0s:
        scen = paper_scenario(x0[2], x0[0], x0[1], x0[3], "none")
        traj = simulate(BSMC(), scen, T=10.0, dt=1e-3, plant=PrintedSign())
        st = Status(int(traj.status))
        ok = not st.diverged and float(np.max(np.abs(np.asarray(traj.x[-1])))) < 1e-2
        settled += ok
        print(
            f"   x0 = {x0}: {st.name.lower()}, t_diverged = {float(traj.t_diverged):.3g} s, "
            f"final |x| = {float(np.max(np.abs(np.asarray(traj.x[-1])))):.3g}"
        )
    print(f"   converged: {settled} of {len(x0s)}")

    print("4. interpretations × initial states: smallest settling times (θ, p) [s]")
    best = (math.inf, math.inf)
    n = 0
    for variant, sw, mode in itertools.product(("paper", "exact"), ("tanh", "sat", "hard"),
                                               ("sampled", "continuous")):  # fmt: skip
        ctrl = BSMC(variant=variant, switching=sw)
        for th0, p0 in itertools.product((0.5, 0.4, 0.3, 0.2), (0.0, -0.5, 0.5)):
            scen = paper_scenario(th0, p0, disturbance="none")
            traj = simulate(ctrl, scen, T=10.0, dt=1e-3, mode=mode)
            for band in (0.01, 0.05):
                m = trajectory_metrics(traj, scen, bands=(band, band))
                ts = (float(m["pendulum"].settling_time), float(m["cart"].settling_time))
                n += 1
                if all(np.isfinite(ts)) and max(ts) < max(best):
                    best = ts
                    where = (variant, sw, mode, th0, p0, band)
    print(
        f"   {n} runs; smallest max(Ts θ, Ts p) = {max(best):.3f} s "
        f"(θ {best[0]:.3f} s, p {best[1]:.3f} s) at {where}; the paper prints 0.865 s, 0.564 s"
    )


if __name__ == "__main__":
    main()
