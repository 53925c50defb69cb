"""What a gain schedule adds to the tuner's value and gradient, part by part.

Compiles, in one process, the tuning objective's forward evaluation and its value and
gradient (reverse mode, as ``bsmc tune`` takes it) for constant gains and for a schedule of
``--knots`` knots, and two *bounds* of the schedule's gradient — programs that are not
gradients but leave out one part of its work:

* ``knots' cotangent on the first row``: the table's values, but every row's derivative is
  the first row's (``stop_gradient(θ) + (θ₁ − stop_gradient(θ₁))``; with no derivative at all
  XLA would drop the whole reverse pass): about what accumulating ``w ⊗ ∂J/∂g`` over the
  knots and the gains costs at each step;
* ``no slope in the state``: the gains get no derivative through the scheduled state
  (``stop_gradient`` on ``|x_variable|`` where the schedule reads it): what differentiating
  the interpolation in the state costs;
* ``neither``: both cut; what is left is the law's arithmetic with gains that differ from
  scenario to scenario and step to step.

Since the schedule's interpolation got its own derivative rule (docs/performance.md, lever
17) the bound programs, each compiled its own way, run as fast as the gradient or slower:
they show that no single part of the schedule's derivative dominates, not what it costs.

Then runs them in turn, ``--repeats`` rounds, and prints the medians in nanoseconds per
scenario-step and as multiples of the same gains' forward evaluation. One device (pin the
process to one core with ``taskset -c 1`` for the figures in docs/performance.md); each loop
compiled as one function, as the CLI does. A script, not a test. Its ratios compare the
programs with each other; as multiples of a forward they read low (docs/performance.md,
lever 18: the scenarios are closed over, and a forward run right after a gradient runs
slower) — ``bench_grad.py`` gives the ratio ``bsmc tune`` sees.

Usage: ``taskset -c 1 python experiments/grad_knots_profile.py [--B 32] [--T 12]
[--dt 0.002] [--knots 16] [--repeats 9]``
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--B", type=int, default=32)
    ap.add_argument("--T", type=float, default=12.0)
    ap.add_argument("--dt", type=float, default=0.002)
    ap.add_argument("--knots", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    if args.knots < 2 or args.B < 1 or args.T <= 0 or args.dt <= 0 or args.repeats < 1:
        ap.error("need --knots ≥ 2, --B ≥ 1, --T > 0, --dt > 0, --repeats ≥ 1")

    from bsmc_jax.cli.common import configure_cpu_loops, configure_host_memory

    os.environ["BSMC_HOST_DEVICES"] = "1"
    configure_cpu_loops()  # as the CLI does, before JAX starts its backend
    configure_host_memory()
    import jax

    jax.config.update("jax_enable_x64", True)

    from bsmc_jax.control import gains as gains_module
    from tuning.tuner import TuneConfig, Tuner, make_loss

    at = gains_module.ScheduledGains.at

    def compiled(knots: int, cut: str = ""):
        cfg = TuneConfig(n_train=args.B, n_val=1, T=args.T, dt=args.dt, knots=knots)
        tuner = Tuner(cfg)
        z, train = tuner.init_state().z[0], tuner.train
        loss = make_loss(cfg, penalised=True)
        sg = jax.lax.stop_gradient

        def cut_at(self, value):
            if "table" in cut:  # the first row keeps its derivative, so the reverse scan runs

                def first_row_only(a):
                    # the table's values, with the first row's derivative on every row: no
                    # (K, 8) cotangent per scenario-step, one row's
                    a = jax.numpy.asarray(a)
                    return sg(a) + (a[0] - sg(a[0]))[None, :]

                self = gains_module.ScheduledGains(
                    self.variable, self.knots, first_row_only(self.eta), first_row_only(self.gamma)
                )
            return at(self, sg(value) if "state" in cut else value)

        jax.clear_caches()  # each variant traced afresh
        gains_module.ScheduledGains.at = cut_at
        try:
            f = jax.jit(lambda z: loss(z, train)[0]).lower(z).compile()
            g = jax.jit(jax.value_and_grad(lambda z: loss(z, train)[0])).lower(z).compile()
        finally:
            gains_module.ScheduledGains.at = at
        return z, f, g

    K = args.knots
    variants = {
        "constant gains": compiled(1),
        f"{K} knots": compiled(K),
        f"{K} knots, cotangent of knot 1 only (bound)": compiled(K, "table"),
        f"{K} knots, no slope in the state (bound)": compiled(K, "state"),
        f"{K} knots, neither (bound)": compiled(K, "table+state"),
    }
    times: dict[tuple[str, str], list[float]] = {}
    for name, (z, f, g) in variants.items():
        for kind, fn in (("forward", f), ("value+grad", g)):
            jax.block_until_ready(fn(z))
            times[(name, kind)] = []
    for _ in range(args.repeats):
        for name, (z, f, g) in variants.items():
            for kind, fn in (("forward", f), ("value+grad", g)):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(z))
                times[(name, kind)].append(time.perf_counter() - t0)
    steps = args.B * round(args.T / args.dt)
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; B = {args.B}, "
        f"T = {args.T} s, dt = {args.dt} s; medians of {args.repeats}, ns per scenario-step"
    )
    print(f"{'variant':44s} {'forward':>9s} {'value+grad':>11s} {'ratio':>6s}")
    for name in variants:
        f = statistics.median(times[(name, "forward")]) / steps * 1e9
        g = statistics.median(times[(name, "value+grad")]) / steps * 1e9
        print(f"{name:44s} {f:9.1f} {g:11.1f} {g / f:6.2f}")


if __name__ == "__main__":
    main()
