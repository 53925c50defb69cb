"""Where a batch step's time goes: nanoseconds per scenario-step, part by part (a script).

Each row is a vmapped ``lax.scan`` over the same sampled scenarios, on one device, adding one
part to the row before it:

1. ``plant``: RK4 of the scenario's true plant with the input held at 0;
2. ``+ law``: the BSMC law once per step (sampled mode), no checks, no forcing;
3. ``+ loop``: the closed loop as it runs (forcing, δ terms, noise, actuator limit,
   divergence checks, singularity trackers), samples discarded;
4. ``+ metrics``: the streaming metrics as ``simulate_batch`` runs them (the whole step).

The rows run interleaved, ``--repeats`` times each, and the medians are printed with the
difference to the row before (the part's own cost). ``--law ad`` forces the generic
automatic-differentiation law instead of the system's generated one.

XLA's CPU runtime runs the independent kernels of one program concurrently, so on a machine
with an idle core this one-device program borrows it; ``bsmc batch`` runs one device per
core, with no core idle. For one core's cost, pin the script:
``taskset -c 1 python experiments/step_profile.py``.

Usage: ``python experiments/step_profile.py [--dtype float64] [--B 1000] [--T 2]``
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--B", type=int, default=1000)
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--system", default="cart-pole")
    ap.add_argument("--law", choices=("auto", "ad"), default="auto")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    os.environ.setdefault("BSMC_HOST_DEVICES", "1")
    from bsmc_jax.cli.common import (
        configure_cpu_loops,
        configure_cpu_vector_width,
        configure_host_memory,
    )

    configure_cpu_vector_width()  # as the CLI does
    configure_cpu_loops()
    configure_host_memory()

    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from bsmc_jax import BSMC, Limits, ScenarioRanges, get_system, num_steps, sample_scenarios
    from bsmc_jax.sim.batch import _run_chunk
    from bsmc_jax.sim.loop import closed_loop, rk4_step, scenario_features

    dtype = jnp.dtype(args.dtype)
    system = get_system(args.system)
    n = num_steps(args.T, args.dt)
    dt = args.dt
    scen = sample_scenarios(jax.random.key(0), args.B, ScenarioRanges(system), dtype=args.dtype)
    scen = jax.tree.map(jnp.asarray, scen)
    kw = {} if args.law == "auto" else {"law": "ad"}
    ctrl = jax.tree.map(lambda v: jnp.asarray(v, dtype), BSMC.for_system(system, **kw))
    plant = jax.tree.map(lambda v: jnp.asarray(v, dtype), system)
    limits = Limits(u_max=jnp.asarray(1e6, dtype))
    features = scenario_features(scen)

    def scan_of(step):
        def one(sc):
            x, _ = jax.lax.scan(step(sc), jnp.asarray(sc.x0), jnp.arange(n))
            return x

        return jax.jit(jax.vmap(one))

    def plant_only(sc):
        true = sc.plant(plant)

        def step(x, i):
            zero = jnp.zeros((), dtype)
            return rk4_step(lambda t, xx, c: true.dynamics(xx, zero), 0.0, x, dt), None

        return step

    def plant_law(sc):
        true = sc.plant(plant)

        def step(x, i):
            u = ctrl(x, i * dt).u
            return rk4_step(lambda t, xx, c: true.dynamics(xx, u), 0.0, x, dt), None

        return step

    def loop(sc):
        init, step, _ = closed_loop(
            ctrl, sc, plant, limits, dt=dt, mode="sampled", features=features
        )

        def body(carry, i):
            return step(carry, i)[0], None

        return body, init

    def loop_fn(sc):
        body, init = loop(sc)
        c, _ = jax.lax.scan(body, init, jnp.arange(n))
        return c.x

    rows = {
        "plant (RK4, u = 0)": scan_of(plant_only),
        "+ law (sampled)": scan_of(plant_law),
        "+ loop (forcing, checks)": jax.jit(jax.vmap(loop_fn)),
        "+ metrics (whole step)": jax.jit(
            lambda sc: _run_chunk(
                ctrl, sc, plant, limits, None, n=n, dt=dt, mode="sampled", features=features
            )
        ),
    }
    compiled = {}
    for name, f in rows.items():
        t0 = time.perf_counter()
        compiled[name] = f.lower(scen).compile()
        print(f"compiled {name:<28} {time.perf_counter() - t0:6.2f} s", flush=True)
    times = {k: [] for k in rows}
    for _ in range(args.repeats):
        for name, c in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(c(scen))
            times[name].append(time.perf_counter() - t0)
    print(
        f"\nmachine: {platform.node()} ({platform.machine()}, {os.cpu_count()} cores, "
        f"{len(os.sched_getaffinity(0))} of them for this process), "
        f"JAX {jax.__version__}, {jax.devices()[0].platform}, one device, {args.dtype}, "
        f"{system.name}, B = {args.B}, T = {args.T} s, dt = {dt} s, law {args.law}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    print(f"{'part':<30}{'ns/scenario-step':>18}{'part alone':>12}")
    prev = 0.0
    for name in compiled:
        ns = 1e9 * statistics.median(times[name]) / (args.B * n)
        print(f"{name:<30}{ns:>18.1f}{ns - prev:>12.1f}")
        prev = ns


if __name__ == "__main__":
    main()
