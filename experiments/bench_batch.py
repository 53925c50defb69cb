"""Batch-simulation throughput benchmark (a script, not a test).

For each batch size B, mode (sampled, continuous) and precision (float32, float64) it prints
the compile time, the run time (median of --repeats), scenario-steps/s and the peak resident
memory of a fresh process doing what ``simulate_batch`` does (streaming metrics, O(batch)
memory): chunks of 1 024 scenarios per device, each sharded over one CPU device per core,
with the CLI's XLA settings (host devices, 512-bit vectors on AVX-512). The comparisons
below run ours and theirs alike on one device (one core), with XLA's default flags.
In the same run it times the same closed loop (same law function, same RK4, same scenarios)
as (a) a Python loop over scenarios calling the jitted single-scenario simulator, (b) SciPy
``solve_ivp`` per scenario (RK45 and LSODA, rtol = 1e-6) with the law as a jitted
single-state function, on a subset and scaled, and (c) diffrax ``diffeqsolve`` with a
hand-written classical RK4 tableau at the same fixed step, vmapped (continuous mode, as
diffrax evaluates the vector field at every stage) against our closed loop's scan alone with
the final state as its only output, the two taking turns three times (medians), and prints
each ratio.

Usage:
    python experiments/bench_batch.py                      # B ∈ {1000, 10000}, T = 40 s
    python experiments/bench_batch.py --B 200 --T 10       # a quicker, smaller run

Each configuration runs in its own subprocess, so peak memory and the x64 switch are per
configuration. Needs the ``experiments`` extra (SciPy, diffrax).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time


def _timed(f, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_config(B: int, T: float, dt: float, mode: str, dtype: str, repeats: int) -> dict:
    from bsmc_jax.cli.common import (
        configure_cpu_loops,
        configure_cpu_vector_width,
        configure_host_devices,
        configure_host_memory,
    )

    configure_host_devices()  # before JAX starts its backend, as the CLI does
    configure_cpu_loops()
    configure_cpu_vector_width()
    configure_host_memory()
    import jax
    import numpy as np

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from bsmc_jax import BSMC, CartPole, Limits, num_steps, sample_scenarios, scenario_features
    from bsmc_jax.sim.batch import _put, _run_chunk, _take, _to_host, chunk_size

    n = num_steps(T, dt)
    scen = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(0), B, dtype=dtype))
    ctrl = jax.tree.map(lambda v: jnp.asarray(v, dtype), BSMC())
    plant = jax.tree.map(lambda v: jnp.asarray(v, dtype), CartPole())
    limits = Limits()
    bands = None
    kw = dict(n=n, dt=dt, mode=mode, features=scenario_features(scen))
    # What simulate_batch does: balanced chunks of at most CHUNK_PER_DEVICE scenarios per
    # device, each sharded over every host device (one per core), the last one padded;
    # results fetched per chunk.
    devices = jax.devices()
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    chunk = chunk_size(B, len(devices))
    chunks = [np.minimum(np.arange(s, s + chunk), B - 1) for s in range(0, B, chunk)]
    t0 = time.perf_counter()
    first = _put(_take(scen, chunks[0]), sharding)
    compiled = _run_chunk.lower(ctrl, first, plant, limits, bands, **kw).compile()
    compile_s = time.perf_counter() - t0

    def run():
        for idx in chunks:
            _to_host(compiled(ctrl, _put(_take(scen, idx), sharding), plant, limits, bands))

    run_s = _timed(run, repeats)
    return {
        "B": B,
        "T": T,
        "dt": dt,
        "mode": mode,
        "dtype": dtype,
        "compile_s": compile_s,
        "run_s": run_s,
        "scenario_steps_per_s": B * n / run_s,
        "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "devices": len(devices),
        "chunk": chunk,
    }


def run_baselines(B: int, T: float, dt: float, subset: int, ivp_subset: int) -> dict:
    """float64; (a) and (b) sampled and continuous as stated, (c) continuous."""
    import diffrax
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from scipy.integrate import solve_ivp

    from bsmc_jax import BSMC, CartPole, Features, Limits, num_steps, sample_scenarios
    from bsmc_jax.sim.batch import _run_chunk
    from bsmc_jax.sim.loop import _simulate, closed_loop

    n = num_steps(T, dt)
    scen = sample_scenarios(jax.random.key(0), B)
    ctrl, plant = BSMC(), CartPole()
    limits = Limits()
    bands = (0.01, 0.01)
    # The sampled scenarios use δ2/δ4; the diffrax and SciPy vector fields below do not, so
    # all comparisons use the same scenarios without them (force, bias, plant errors kept).
    no_delta = dataclasses.replace(
        scen, delta2_amp=jnp.zeros_like(scen.delta2_amp), delta4_amp=jnp.zeros_like(scen.delta4_amp)
    )
    feats = Features(deltas=False, noise=False)
    out = {"B": B, "T": T, "dt": dt, "subset": subset, "ivp_subset": ivp_subset}

    for mode in ("sampled", "continuous"):
        batched = _run_chunk.lower(
            ctrl, no_delta, plant, limits, bands, n=n, dt=dt, mode=mode, features=feats
        ).compile()
        t_batch = _timed(
            lambda b=batched: jax.block_until_ready(b(ctrl, no_delta, plant, limits, bands)), 1
        )
        out[f"{mode}_batch_s"] = t_batch

        single = jax.jit(
            lambda s, mode=mode: _simulate(
                ctrl, s, plant, limits, n=n, dt=dt, mode=mode, k=n, features=feats
            ).x[-1]
        )
        one = jax.tree.map(lambda a: a[0], no_delta)
        single(one).block_until_ready()  # compile outside the timing
        t0 = time.perf_counter()
        for i in range(subset):
            single(jax.tree.map(lambda a, i=i: a[i], no_delta)).block_until_ready()
        out[f"{mode}_python_loop_s_scaled"] = (time.perf_counter() - t0) / subset * B
        out[f"{mode}_ratio_python_loop"] = out[f"{mode}_python_loop_s_scaled"] / t_batch

    # (c) diffrax, continuous mode, final state only; compared with our final-state-only run
    # and with our streaming-metrics run.
    rk4 = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )

    class RK4(diffrax.AbstractERK):
        tableau = rk4
        interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    def field(t, x, sc):
        u = jnp.clip(ctrl(x, t).u, -limits.u_max, limits.u_max)
        return sc.plant(plant).dynamics(x, u + sc.force(t))

    def dfx_one(sc):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field),
            RK4(),
            0.0,
            T,
            dt,
            jnp.asarray(sc.x0),
            args=sc,
            stepsize_controller=diffrax.ConstantStepSize(),
            saveat=diffrax.SaveAt(t1=True),
            max_steps=n + 1,
        )
        return sol.ys[-1]

    dfx = jax.jit(jax.vmap(dfx_one)).lower(no_delta).compile()

    def ours_final_one(s):
        # The closed loop's scan and nothing else (no recorder, no metrics): what diffrax
        # computes, plus our divergence checks.
        init, step, _ = closed_loop(
            ctrl, s, plant, limits, dt=dt, mode="continuous", features=feats
        )
        carry, _ = jax.lax.scan(lambda c, i: (step(c, i)[0], None), init, jnp.arange(n))
        return jnp.stack(carry.x), carry.diverged

    ours_final = jax.jit(jax.vmap(ours_final_one))
    ours_final = ours_final.lower(no_delta).compile()
    # diffrax and ours take turns (three runs each, medians), so load on the machine slows
    # both alike.
    runs = {"diffrax": [], "ours": []}
    for _ in range(3):
        for name, prog in (("diffrax", dfx), ("ours", ours_final)):
            t0 = time.perf_counter()
            jax.block_until_ready(prog(no_delta))
            runs[name].append(time.perf_counter() - t0)
    t_dfx, t_final = (statistics.median(runs[k]) for k in ("diffrax", "ours"))
    out["diffrax_vs_ours_runs_s"] = runs
    out["diffrax_continuous_s"] = t_dfx
    out["ours_continuous_final_state_s"] = t_final
    out["ratio_diffrax_vs_ours_final_state"] = t_dfx / t_final
    out["ratio_diffrax_vs_ours_streaming"] = t_dfx / out["continuous_batch_s"]
    # Compare final states where our run did not diverge (ours freezes a diverged state;
    # diffrax integrates on).
    xs_dfx = np.asarray(dfx(no_delta))
    xs_ours, diverged = (np.asarray(a) for a in ours_final(no_delta))
    live = ~diverged
    out["n_diverged"] = int(diverged.sum())
    diff = np.max(np.abs(xs_dfx[live] - xs_ours[live]), axis=1)
    out["max_state_difference_diffrax_vs_ours"] = float(diff.max()) if live.any() else np.nan
    out["median_state_difference_diffrax_vs_ours"] = (
        float(np.median(diff)) if live.any() else np.nan
    )
    out["n_state_difference_above_1e-6"] = int((diff > 1e-6).sum())

    # (b) solve_ivp per scenario, continuous law, best of RK45 and LSODA at rtol = 1e-6.
    law = jax.jit(lambda x, t: ctrl(x, t).u)
    rhs_plant = jax.jit(lambda x, u, p, f: p.dynamics(x, u + f))
    ivp = {}
    for method in ("RK45", "LSODA"):
        t0 = time.perf_counter()
        for i in range(ivp_subset):
            sc = jax.tree.map(lambda a, i=i: np.asarray(a[i]), no_delta)
            p_true = sc.plant(plant)

            def rhs(t, x, sc=sc, p_true=p_true):
                u = float(law(x, t))
                return np.asarray(rhs_plant(x, u, p_true, float(sc.force(t))))

            solve_ivp(rhs, (0.0, T), np.asarray(sc.x0), method=method, rtol=1e-6, atol=1e-9)
        ivp[method] = (time.perf_counter() - t0) / ivp_subset
    best = min(ivp, key=ivp.get)
    out["solve_ivp_s_per_scenario"] = ivp
    out["solve_ivp_best"] = best
    out["ours_sampled_s_per_scenario"] = out["sampled_batch_s"] / B
    out["ratio_solve_ivp_vs_ours_sampled"] = ivp[best] / out["ours_sampled_s_per_scenario"]
    out["ours_continuous_s_per_scenario"] = out["continuous_batch_s"] / B
    out["ratio_solve_ivp_vs_ours_continuous"] = ivp[best] / out["ours_continuous_s_per_scenario"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--T", type=float, default=40.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--subset", type=int, default=20, help="scenarios in the Python loop")
    ap.add_argument("--ivp-subset", type=int, default=3, help="scenarios for solve_ivp")
    ap.add_argument("--baseline-B", type=int, default=1000, help="batch for the comparisons")
    ap.add_argument("--json", help="also write all figures to this JSON file")
    ap.add_argument("--only-baselines", action="store_true", help="skip the B × mode × dtype table")
    ap.add_argument("--no-baselines", action="store_true", help="skip the comparisons")
    ap.add_argument("--modes", nargs="+", default=["sampled", "continuous"])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    ap.add_argument("--baseline-T", type=float, help="horizon of the comparisons (default --T)")
    ap.add_argument("--_one", help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args._one:
        cfg = json.loads(args._one)
        fn = run_baselines if cfg.pop("kind") == "baselines" else run_config
        print(json.dumps(fn(**cfg)))
        return

    def sub(cfg: dict) -> dict:
        res = subprocess.run(
            [sys.executable, __file__, "--_one", json.dumps(cfg)],
            capture_output=True,
            text=True,
            env=dict(os.environ),
        )
        if res.returncode != 0:
            raise SystemExit(f"configuration {cfg} failed:\n{res.stderr[-3000:]}")
        return json.loads(res.stdout.strip().splitlines()[-1])

    import jax

    print(
        f"machine: {platform.node()}, {os.cpu_count()} CPUs, {platform.processor() or '?'}; "
        f"JAX {jax.__version__}, backend {jax.default_backend()}"
    )
    rows = []
    print(
        f"{'B':>6} {'mode':<11}{'dtype':<8}{'compile s':>10}{'run s':>9}"
        f"{'scen-steps/s':>14}{'peak MiB':>10}"
    )
    for B in [] if args.only_baselines else args.B:
        for mode in args.modes:
            for dtype in args.dtypes:
                r = sub(
                    dict(
                        kind="config",
                        B=B,
                        T=args.T,
                        dt=args.dt,
                        mode=mode,
                        dtype=dtype,
                        repeats=args.repeats,
                    )
                )
                rows.append(r)
                print(
                    f"{B:>6} {mode:<11}{dtype:<8}{r['compile_s']:>10.1f}{r['run_s']:>9.2f}"
                    f"{r['scenario_steps_per_s']:>14.3g}{r['peak_rss_MiB']:>10.0f}",
                    flush=True,
                )
    if args.no_baselines:
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"configs": rows}, f, indent=2)
        return
    base = sub(
        dict(
            kind="baselines",
            B=args.baseline_B,
            T=args.baseline_T or args.T,
            dt=args.dt,
            subset=args.subset,
            ivp_subset=args.ivp_subset,
        )
    )
    print(f"\ncomparisons, float64, B = {base['B']}, T = {base['T']} s, dt = {base['dt']} s:")
    for mode in ("sampled", "continuous"):
        print(
            f"  {mode}: batch {base[f'{mode}_batch_s']:.2f} s; Python loop over the jitted "
            f"single-scenario simulator {base[f'{mode}_python_loop_s_scaled']:.2f} s "
            f"(scaled from {base['subset']}) -> {base[f'{mode}_ratio_python_loop']:.1f}x"
        )
    print(
        f"  diffrax (RK4 tableau, vmapped, final state): {base['diffrax_continuous_s']:.2f} s; "
        f"ours, final state only {base['ours_continuous_final_state_s']:.2f} s -> "
        f"{base['ratio_diffrax_vs_ours_final_state']:.2f}x; ours with streaming metrics "
        f"{base['continuous_batch_s']:.2f} s -> {base['ratio_diffrax_vs_ours_streaming']:.2f}x"
        f" (final-state difference over the {base['B'] - base['n_diverged']} non-diverged"
        f" scenarios: median {base['median_state_difference_diffrax_vs_ours']:.2g}, max"
        f" {base['max_state_difference_diffrax_vs_ours']:.2g},"
        f" {base['n_state_difference_above_1e-6']} above 1e-6)"
    )
    ivp = base["solve_ivp_s_per_scenario"]
    print(
        f"  solve_ivp per scenario: RK45 {ivp['RK45']:.3f} s, LSODA {ivp['LSODA']:.3f} s "
        f"(best {base['solve_ivp_best']}, {base['ivp_subset']} scenarios); ours "
        f"{base['ours_sampled_s_per_scenario'] * 1e3:.2f} ms sampled -> "
        f"{base['ratio_solve_ivp_vs_ours_sampled']:.0f}x, "
        f"{base['ours_continuous_s_per_scenario'] * 1e3:.2f} ms continuous -> "
        f"{base['ratio_solve_ivp_vs_ours_continuous']:.0f}x"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"configs": rows, "baselines": base}, f, indent=2)


if __name__ == "__main__":
    main()
