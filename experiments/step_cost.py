"""What one law evaluation and one simulation step cost, and how long they take to compile.

Prints XLA's own count (``jit(f).lower(...).compile().cost_analysis()``: flops and
transcendentals) for one BSMC evaluation, one sampled-mode step and one continuous-mode step,
and the trace/compile/run times of a short simulation forward and with a reverse-mode
gradient with respect to the eight gains. A measurement script, not a test.

Usage: ``python experiments/step_cost.py [--dtype float64|float32] [--repeats 5]``
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import jax
import jax.numpy as jnp


def _cost(compiled) -> dict:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list | tuple) else ca
    return {k: ca.get(k, float("nan")) for k in ("flops", "transcendentals")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)

    from bsmc_jax import (
        BSMC,
        CartPole,
        Gains,
        paper_scenario,
        rk4_step,
        simulate,
    )

    dtype = jnp.dtype(args.dtype)
    x = jnp.array([0.1, -0.2, 0.3, 0.1], dtype)
    t = jnp.asarray(0.5, dtype)
    ctrl = jax.tree.map(lambda v: jnp.asarray(v, dtype), BSMC())
    plant = CartPole()

    def law(c, x, t):
        return c(x, t).u

    def sampled_step(c, x, t):
        u = c(x, t).u
        return rk4_step(lambda tt, xx, c: plant.dynamics(xx, u), t, x, 1e-3)

    def continuous_step(c, x, t):
        return rk4_step(lambda tt, xx, _: plant.dynamics(xx, c(xx, tt).u), t, x, 1e-3)

    print(
        f"machine: {platform.node()} ({platform.machine()}), JAX {jax.__version__}, "
        f"backend {jax.default_backend()}, {args.dtype}"
    )
    print(f"{'function':<28}{'flops':>10}{'transcendentals':>18}")
    for name, f in (
        ("BSMC law (one evaluation)", law),
        ("sampled step (RK4, ZOH)", sampled_step),
        ("continuous step (RK4)", continuous_step),
    ):
        c = _cost(jax.jit(f).lower(ctrl, x, t).compile())
        print(f"{name:<28}{c['flops']:>10.0f}{c['transcendentals']:>18.0f}")

    scen = jax.tree.map(lambda v: jnp.asarray(v, dtype), paper_scenario(0.5))
    T, dt = 2.0, 1e-2

    def cost(theta):
        c = BSMC(gains=Gains(eta=theta[:4], gamma=theta[4:]))
        tr = simulate(c, scen, T=T, dt=dt)
        return jnp.sum(tr.t * (tr.x[:, 0] ** 2 + tr.x[:, 2] ** 2)) * dt

    theta = jnp.concatenate([jnp.asarray(Gains().eta, dtype), jnp.asarray(Gains().gamma, dtype)])
    print(f"\nshort simulation, T = {T} s, dt = {dt} s ({int(T / dt)} steps), sampled mode")
    print(f"{'program':<28}{'trace [s]':>10}{'compile [s]':>13}{'run, median [ms]':>18}")
    for name, f in (
        ("forward cost", cost),
        ("value_and_grad (reverse)", jax.value_and_grad(cost)),
        ("jacfwd (forward mode)", jax.jacfwd(cost)),
    ):
        t0 = time.perf_counter()
        lowered = jax.jit(f).lower(theta)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        runs = []
        for _ in range(args.repeats):
            s = time.perf_counter()
            jax.block_until_ready(compiled(theta))
            runs.append(time.perf_counter() - s)
        print(f"{name:<28}{t1 - t0:>10.2f}{t2 - t1:>13.2f}{1e3 * statistics.median(runs):>18.2f}")


if __name__ == "__main__":
    main()
