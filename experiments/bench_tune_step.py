"""One tuning step of ``bsmc tune``'s defaults, timed in several source trees back to back (a
script, not a test).

A step is what every gradient iteration of ``bsmc tune`` runs: the value and reverse-mode
gradient of the tuning objective on the training batch (32 scenarios, T = 12 s, dt = 2 ms)
and one Adam update, compiled ahead and timed after a warm-up step. Each tree runs in a fresh
process of its own, the trees alternating round by round so that load on a shared machine
hits them alike; the script prints every run, the medians over rounds and their ratios to the
first tree. XLA is given one CPU device per core in every process (what ``bsmc tune`` does
today; a tree whose tuner does not shard its batch runs on one of them) and, as every
command does, each loop compiled as one function (``BSMC_CPU_LOOPS=0`` for XLA's default).

Compare with the tuner of an earlier commit:

    git worktree add /tmp/before <commit>
    python experiments/bench_tune_step.py /tmp/before . --knots 1 --rounds 3
    python experiments/bench_tune_step.py /tmp/before . --knots 1 16   # 16 knots in "." only

``--knots K`` sets the schedule's knot count for the trees that have schedules (K = 1 runs the
constant gains of every tree; an older tuner without schedules always runs K = 1).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
from pathlib import Path

from bench_ab import run_in_tree

from bsmc_jax.cli.common import configure_cpu_loops

# Runs inside each tree's own process; uses only the tuner API every version has had.
_ONE = r"""
import json, os, statistics, sys, time
try:  # the allocator as this tree's bsmc tune sets it, where it does
    from bsmc_jax.cli.common import configure_host_memory
except ImportError:
    pass
else:
    configure_host_memory()
import jax
jax.config.update("jax_enable_x64", True)
from tuning.tuner import TuneConfig, Tuner
knots, steps = int(sys.argv[1]), int(sys.argv[2])
fields = getattr(TuneConfig, "__dataclass_fields__", {})
if knots > 1 and "knots" not in fields:
    print(json.dumps({"skipped": "this tree's tuner has no schedules"}))
    raise SystemExit
cfg = TuneConfig(knots=knots) if "knots" in fields else TuneConfig()
tuner = Tuner(cfg)
state = tuner.init_state()
state, J, _ = tuner.step(state, tuner.train)  # compiles
jax.block_until_ready(J)
times = []
for _ in range(steps):
    t0 = time.perf_counter()
    state, J, _ = tuner.step(state, tuner.train)
    jax.block_until_ready(J)
    times.append(time.perf_counter() - t0)
print(json.dumps({"median_s": statistics.median(times), "min_s": min(times),
                  "devices": jax.device_count(), "B": cfg.n_train, "T": cfg.T, "dt": cfg.dt}))
"""


def one(tree: Path, knots: int, steps: int) -> dict:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        flags = f"{flags} --xla_force_host_platform_device_count={os.cpu_count()}".strip()
    env = dict(os.environ, XLA_FLAGS=flags)
    return run_in_tree(tree, ["-c", _ONE, str(knots), str(steps)], env)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs="+", type=Path, help="source trees; ratios are to the first")
    ap.add_argument("--knots", type=int, nargs="+", default=[1], help="knot counts to time")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=12, help="timed steps per process")
    args = ap.parse_args()
    configure_cpu_loops()  # as bsmc tune does (BSMC_CPU_LOOPS=0: XLA's default loops)
    runs = [(tree, k) for k in args.knots for tree in args.trees]
    med: dict[tuple, list[float]] = {r: [] for r in runs}
    print(
        f"machine: {platform.node()} ({platform.machine()}, {os.cpu_count()} cores); "
        f"median of {args.steps} steps per process, {args.rounds} rounds"
    )
    for r in range(args.rounds):
        for tree, k in runs:
            out = one(tree, k, args.steps)
            if "skipped" in out:
                print(f"round {r + 1} {tree} K={k}: skipped ({out['skipped']})")
                continue
            med[tree, k].append(out["median_s"])
            print(
                f"round {r + 1} {tree} K={k}: step {1e3 * out['median_s']:.0f} ms "
                f"(min {1e3 * out['min_s']:.0f} ms; {out['devices']} devices, B = {out['B']}, "
                f"T = {out['T']} s, dt = {out['dt']} s)",
                flush=True,
            )
    base = statistics.median(med[args.trees[0], args.knots[0]])
    print(f"\nmedians over rounds (ratio: the first tree at K = {args.knots[0]} / this one):")
    for tree, k in runs:
        if med[tree, k]:
            m = statistics.median(med[tree, k])
            print(f"  {str(tree):<30} K={k:<3} {1e3 * m:7.0f} ms   {base / m:5.2f}x")


if __name__ == "__main__":
    main()
