"""Where a gradient's time goes: forward and value-and-gradient cost per scenario-step, part by
part (a script).

The tuning objective's gradient runs the closed loop forward, keeping the per-step carry, and
then a reverse scan that re-runs each step (``jax.checkpoint``) and applies its transpose.
Each row differentiates a vmapped ``lax.scan`` over the same sampled scenarios with respect to
the eight gains, on one device, adding one part to the row before:

1. ``plant + law``: RK4 of the scenario's true plant under the BSMC law (sampled mode), with a
   running quadratic cost ``Σ |x|² dt`` so the gains have a gradient;
2. ``+ loop``: the closed loop as it runs (forcing, δ terms, noise, actuator limit, divergence
   checks, trackers), the same running cost;
3. ``+ objective``: the tuner's per-scenario cost (:func:`tuning.objective.scenario_cost`:
   soft settling times, energy, overshoot), i.e. what ``bsmc tune`` differentiates, its
   reverse step with shared values computed once (:func:`bsmc_jax.sim.reverse.once_step`);
4. ``(checkpoint)``: the same objective, its reverse step ``jax.checkpoint``'s (rows 1-2 use
   that too).

For each row: the forward evaluation and one value-and-gradient, nanoseconds per
scenario-step (medians of ``--repeats``, the rows and the two kinds interleaved), their ratio,
and the number of fused kernels (and copies) XLA runs per step in the forward scan, and in the
forward and reverse scans of the gradient. Each row is a program of its own (XLA fuses each
differently), so the rows are compared by kernels and ratios, not by differences. A script,
not a test.

Usage: ``python experiments/grad_profile.py [--B 32] [--T 12] [--dt 0.002] [--repeats 5]``
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import time


def while_fusions(hlo: str) -> list[int]:
    """Fused kernels (plus copies) in each while loop's body of a compiled module: the loops
    that store per-step values (a forward scan) first, then the others (a reverse scan)."""
    counts = []
    for m in re.finditer(r"while\(.*?body=%?([\w.\-]+)", hlo):
        body = re.search(r"\n%?" + re.escape(m.group(1)) + r" .*?\{\n(.*?)\n\}", hlo, re.S)
        if body:
            text = body.group(1)
            kernels = len(re.findall(r" fusion\(", text)) + len(re.findall(r" copy\(", text))
            counts.append(("dynamic-update-slice" not in _called_text(hlo, text), kernels))
    return [k for _, k in sorted(counts)]


def _called_text(hlo: str, text: str) -> str:
    """``text`` and the fused computations it calls."""
    parts = [text]
    for name in re.findall(r"calls=%?([\w.\-]+)", text):
        m = re.search(r"\n%?" + re.escape(name) + r" .*?\{\n(.*?)\n\}", hlo, re.S)
        if m:
            parts.append(m.group(1))
    return "\n".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", type=int, default=32)
    ap.add_argument("--T", type=float, default=12.0)
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    os.environ.setdefault("BSMC_HOST_DEVICES", "1")
    from bsmc_jax.cli.common import configure_cpu_loops, configure_host_memory

    configure_cpu_loops()  # as the CLI does
    configure_host_memory()

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from bsmc_jax import Features, num_steps
    from bsmc_jax.sim.loop import closed_loop, rk4_step
    from tuning.objective import scenario_cost
    from tuning.tuner import TuneConfig, Tuner, _has_noise, controller

    cfg = TuneConfig(n_train=args.B, n_val=1, T=args.T, dt=args.dt)
    scen = Tuner(cfg).train
    theta = jnp.asarray(cfg.init, jnp.float64)
    n = num_steps(args.T, args.dt)
    dt = args.dt
    features = Features(deltas=True, noise=_has_noise(cfg.ranges))  # as the tuner runs

    def plant_law(th, sc):
        ctrl = controller(th, cfg)
        true = sc.plant(ctrl.system)

        def body(state, i):
            x, c = state
            u = ctrl(x, i * dt).u
            x = rk4_step(lambda t, xx, _: true.dynamics(xx, u), 0.0, x, dt)
            return (x, c + dt * jnp.sum(x * x)), None

        state = (jnp.asarray(sc.x0), jnp.zeros((), jnp.float64))
        return jax.lax.scan(jax.checkpoint(body), state, jnp.arange(n))[0][1]

    def loop(th, sc):
        ctrl = controller(th, cfg)
        init, step, _ = closed_loop(
            ctrl, sc, ctrl.system, cfg.limits, dt=dt, mode=cfg.mode, features=features
        )

        def body(state, i):
            carry, c = state
            carry, smp = step(carry, i)
            return (carry, c + dt * jnp.sum(smp.x * smp.x)), None

        state = (init, jnp.zeros((), jnp.float64))
        return jax.lax.scan(jax.checkpoint(body), state, jnp.arange(n))[0][1]

    def objective(th, sc, reverse="once"):
        ctrl = controller(th, cfg)
        return scenario_cost(
            ctrl,
            sc,
            ctrl.system,
            cfg.limits,
            cfg.objective,
            n=n,
            dt=dt,
            mode=cfg.mode,
            features=features,
            reverse=reverse,
        ).cost

    rows = {
        "plant + law": plant_law,
        "+ loop": loop,
        "+ objective": objective,
        "(checkpoint)": lambda th, sc: objective(th, sc, "checkpoint"),
    }
    compiled = {}
    fusions = {}
    for name, f in rows.items():

        def mean(th, sc, f=f):
            return jnp.mean(jax.vmap(f, in_axes=(None, 0))(th, sc))

        for kind, g in (("forward", mean), ("value+grad", jax.value_and_grad(mean))):
            t0 = time.perf_counter()
            c = jax.jit(g).lower(theta, scen).compile()
            print(f"compiled {name:<14} {kind:<11} {time.perf_counter() - t0:6.2f} s", flush=True)
            compiled[name, kind] = c
            fusions[name, kind] = while_fusions(c.as_text())
            jax.block_until_ready(c(theta, scen))
    times = {k: [] for k in compiled}
    for _ in range(args.repeats):
        for key, c in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(c(theta, scen))
            times[key].append(time.perf_counter() - t0)

    print(
        f"\nmachine: {platform.node()} ({platform.machine()}, {os.cpu_count()} cores), "
        f"JAX {jax.__version__}, {jax.devices()[0].platform}, one device, float64, "
        f"{cfg.system}, B = {args.B}, T = {args.T} s, dt = {dt} s, sampled, "
        f"medians of {args.repeats}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    print(
        f"{'part':<14}{'forward':>10}{'value+grad':>12}{'ratio':>7}"
        "   kernels per step: forward | gradient's forward, reverse"
    )
    for name in rows:
        f_ns = 1e9 * statistics.median(times[name, "forward"]) / (args.B * n)
        g_ns = 1e9 * statistics.median(times[name, "value+grad"]) / (args.B * n)
        kf = ", ".join(map(str, fusions[name, "forward"]))
        kg = ", ".join(map(str, fusions[name, "value+grad"]))
        print(f"{name:<14}{f_ns:>10.1f}{g_ns:>12.1f}{g_ns / f_ns:>7.2f}   {kf} | {kg}")
    print(
        "(ns per scenario-step. Each row is its own program, fused by XLA its own way, and rows "
        "1-2 differentiate a running |x|^2 instead of the objective: compare kernels and "
        "ratios, not differences between rows.)"
    )


if __name__ == "__main__":
    main()
