"""Two source trees, one batch-throughput configuration, measured back to back (a script, not
a test).

Runs ``experiments/bench_batch.py --_one`` of each tree in its own fresh process, alternating
A, B, A, B, ... so that load on a shared machine hits both alike, and prints every run, the
medians and their ratio. Use it to check that a change does not slow the closed loop:

    git worktree add /tmp/before HEAD~3
    python experiments/bench_ab.py --a /tmp/before --b . --B 1000 --T 4 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path


def run_in_tree(tree: Path, argv: list[str], env: dict | None = None) -> dict:
    """Run ``python argv...`` in a fresh process with ``tree`` first on the import path and as
    the working folder; returns the JSON object its last line of output holds."""
    env = dict(os.environ if env is None else env, PYTHONPATH=str(tree.resolve()))
    res = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=env, cwd=tree)
    if res.returncode != 0:
        raise SystemExit(f"{tree}: {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def one(tree: Path, cfg: dict) -> dict:
    script = str(tree / "experiments" / "bench_batch.py")
    return run_in_tree(tree, [script, "--_one", json.dumps(cfg)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", required=True, type=Path, help="first source tree (e.g. before)")
    ap.add_argument("--b", required=True, type=Path, help="second source tree (e.g. after)")
    ap.add_argument("--B", type=int, default=1000)
    ap.add_argument("--T", type=float, default=4.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--mode", default="sampled")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per process")
    args = ap.parse_args()
    cfg = dict(kind="config", B=args.B, T=args.T, dt=args.dt, mode=args.mode,
               dtype=args.dtype, repeats=args.repeats)  # fmt: skip
    rates: dict[str, list[float]] = {"a": [], "b": []}
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs; {cfg}")
    for r in range(args.rounds):
        for key, tree in (("a", args.a), ("b", args.b)):
            out = one(tree, cfg)
            rates[key].append(out["scenario_steps_per_s"])
            print(
                f"round {r + 1} {key}: {out['scenario_steps_per_s']:.4g} scenario-steps/s "
                f"(compile {out['compile_s']:.2f} s, run {out['run_s']:.3f} s)",
                flush=True,
            )
    ma, mb = statistics.median(rates["a"]), statistics.median(rates["b"])
    print(f"median a {ma:.4g}, b {mb:.4g} scenario-steps/s; b/a = {mb / ma:.3f}")


if __name__ == "__main__":
    main()
