"""Cost of one value-and-gradient of the tuning objective against one forward evaluation.

For ``B`` scenarios (default 256), ``T = 40 s``, ``dt = 1 ms`` (sampled mode, float64), times
one objective evaluation and one value-and-gradient with respect to the gains in each
gradient mode — reverse (the tuner's default: each step re-run with its shared values
computed once, ``bsmc_jax.sim.reverse``) and forward (``jax.jacfwd``, one tangent per
parameter) — and reports compile times, the median run times over ``--repeats``, their
ratio and the peak resident memory. Each mode runs in a fresh process (so the peak memory is
that mode's) that times the forward evaluation too, right before, so the ratio compares
two timings from one process. XLA gets one CPU device per core, as ``bsmc tune`` asks for
(``$BSMC_HOST_DEVICES`` overrides), each loop compiled as one function, and the C allocator
keeps freed memory for the next call as the CLI sets it (``$BSMC_KEEP_MEMORY=0`` leaves it
alone; the page faults per timed call are reported: docs/performance.md, lever 20). ``--knots K``
tunes a schedule of ``K`` knots (``bsmc tune``'s default is 16) instead of the eight constant
gains; forward mode is then left out (``8 K`` tangents). A script, not a test.

Usage: ``python experiments/bench_grad.py [--B 256] [--T 40] [--dt 0.001] [--repeats 3]
[--knots 1]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time


def one(kind: str, B: int, T: float, dt: float, repeats: int, knots: int) -> dict:
    from bsmc_jax.cli.common import (
        configure_cpu_loops,
        configure_host_devices,
        configure_host_memory,
    )

    configure_cpu_loops()  # as the CLI does, before JAX starts its backend
    configure_host_devices()
    configure_host_memory()
    import jax

    jax.config.update("jax_enable_x64", True)

    from tuning.tuner import TuneConfig, Tuner, make_loss, value_and_grad

    cfg = TuneConfig(
        n_train=B, n_val=1, T=T, dt=dt, grad="fwd" if kind == "fwd" else "rev", knots=knots
    )
    tuner = Tuner(cfg)
    train = tuner.train
    z = tuner.init_state().z[0]  # the starting gains, as the tuner holds them
    value = jax.jit(lambda z, s: make_loss(cfg)(z, s)[0])
    grad = jax.jit(lambda z, s: value_and_grad(cfg)(z, s)[1])

    def timed(f) -> tuple[float, float, float]:
        t0 = time.perf_counter()
        compiled = f.lower(z, train).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(z, train))
        times = []
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(z, train))
            times.append(time.perf_counter() - t0)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        return compile_s, statistics.median(times), faults / repeats

    # The forward evaluation is timed in the same process, right before, so the ratio does
    # not mix two processes on a shared machine; peak memory is the process's, i.e. that
    # of the gradient (the forward pass needs far less).
    v_compile, v_run, _ = timed(value)
    g_compile, g_run, g_faults = timed(grad)
    return {
        "kind": kind,
        "value_compile_s": v_compile,
        "value_run_s": v_run,
        "compile_s": g_compile,
        "run_s": g_run,
        "ratio": g_run / v_run,
        # the kernel's page faults per timed value and gradient: 0 once the C allocator
        # keeps freed memory (as the CLI sets it), ~3.8e5 when it does not (B = 256, T = 40 s)
        "page_faults_per_call": g_faults,
        "devices": jax.device_count(),
        "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", type=int, default=256)
    ap.add_argument("--T", type=float, default=40.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--knots", type=int, default=1, help="knots of the schedule (1: constant)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("--_one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.knots < 1:
        ap.error(f"--knots must be >= 1, got {args.knots}")
    if args._one:
        print(json.dumps(one(args._one, args.B, args.T, args.dt, args.repeats, args.knots)))
        return
    print(
        f"machine: {platform.node()}, {os.cpu_count()} CPUs; B = {args.B}, T = {args.T:g} s, "
        f"dt = {args.dt:g} s, {args.knots} knot(s), sampled, float64, median of {args.repeats}"
    )
    rows = {}
    for kind in ("rev", "fwd") if args.knots == 1 else ("rev",):
        cmd = [
            sys.executable,
            __file__,
            "--_one",
            kind,
            "--B",
            str(args.B),
            "--T",
            str(args.T),
            "--dt",
            str(args.dt),
            "--repeats",
            str(args.repeats),
            "--knots",
            str(args.knots),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(f"{kind} failed:\n{res.stderr[-3000:]}")
        r = json.loads(res.stdout.strip().splitlines()[-1])
        rows[kind] = r
        label = {"rev": "reverse (computed once)", "fwd": "forward (jacfwd, 8 tangents)"}
        print(
            f"  {label[kind]:<30} objective: compile {r['value_compile_s']:5.1f} s, run "
            f"{r['value_run_s']:6.2f} s | value+grad: compile {r['compile_s']:5.1f} s, run "
            f"{r['run_s']:7.2f} s | x{r['ratio']:5.2f} | peak RSS {r['peak_rss_MiB']:6.0f} MiB, "
            f"{r['page_faults_per_call']:.0f} page faults per call | {r['devices']} device(s)",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
