"""How low can the tuning objective go with *any* input? A per-scenario open-loop bound (a
script).

For each scenario of a tuning run's validation batch, the input is a free sequence — one value
per block of ``--block`` seconds, ``u = u_max·tanh(v)`` so it respects the actuator limit —
optimised by Adam on that scenario's own objective (the same simulation, soft settling times,
energy term and divergence penalty the tuner uses), starting from the input the BSMC law with
the given gains applied (block-averaged). A feedback law sees the same scenario only through
its state, so every controller's cost on a scenario is at least the open-loop infimum there;
what the optimiser finds is an upper estimate of that infimum (it may stop in a local
minimum), and the gap between it and the tuned law says how much room is left for *any*
controller, not only for better gains.

Reported: the batch objective of the law's gains, of their own block-held input (the starting
point), and of the optimised inputs after each ``--report`` Adam steps; the parts (mean soft
settling time per output, energy term).

Usage: ``python experiments/input_bound.py [--system crane] [--gains FILE] [--val 128]
[--steps 400] [--block 0.02] [--lr 0.1]``
"""

from __future__ import annotations

import argparse
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from bsmc_jax.control.bsmc import ControlOutput  # noqa: E402
from bsmc_jax.sim.loop import Features, closed_loop  # noqa: E402
from tuning.config import TuneConfig  # noqa: E402
from tuning.objective import aggregate, scenario_cost  # noqa: E402
from tuning.tuner import _has_noise, batch_parts, controller, scenario_batches  # noqa: E402


class BlockInput:
    """An input set per block ``k`` (``t ∈ [k·h, (k+1)·h)``): open loop, ``u_max·tanh(v[k])``;
    or with ``law`` given, the law's input plus ``v[k]`` newtons (the loop clips the sum)."""

    def __init__(self, v, block: float, u_max: float, law=None):
        self.v, self.block, self.u_max, self.law = v, block, u_max, law

    def __call__(self, x, t):
        k = jnp.clip(jnp.floor(t / self.block + 1e-9).astype(jnp.int32), 0, self.v.shape[0] - 1)
        if self.law is not None:
            out = self.law(x, t)
            return out._replace(u=out.u + self.v[k])
        return ControlOutput(
            u=self.u_max * jnp.tanh(self.v[k]),
            s=jnp.zeros(4, x.dtype),
            coeff=jnp.asarray(jnp.inf, x.dtype),
            ok=jnp.asarray(True),
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="crane")
    ap.add_argument("--gains", help="a gains file (constant gains); default: the shipped gains")
    ap.add_argument("--val", type=int, default=128, help="validation scenarios")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--report", type=int, default=50)
    ap.add_argument("--block", type=float, default=0.02, help="input block [s]")
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument(
        "--input",
        choices=("open", "feedback"),
        default="feedback",
        help="open: a free input from the law's (block-held); feedback: the law plus a free "
        "correction per block, from zero (both give inputs any controller could apply)",
    )
    ap.add_argument(
        "--save", metavar="FILE.npz", help="save the law's and the best inputs and states"
    )
    args = ap.parse_args()

    cfg = TuneConfig.for_system(args.system, n_val=args.val)
    if args.gains:
        from bsmc_jax.io.gains_file import load_gains_file

        g = load_gains_file(args.gains).gains
        theta = np.concatenate([np.ravel(g.eta), np.ravel(g.gamma)])
        if theta.shape != (8,):
            raise SystemExit(f"{args.gains}: constant gains only (8 numbers)")
    else:
        theta = np.asarray(cfg.init, dtype=np.float64)
    theta = jnp.asarray(theta, jnp.float64)
    _, val = scenario_batches(cfg, jnp.float64)
    n = int(round(cfg.T / cfg.dt))
    per_block = int(round(args.block / cfg.dt))
    nb = -(-n // per_block)
    u_max = cfg.limits.u_max
    feats = Features(deltas=True, noise=_has_noise(cfg.ranges))

    ctrl = controller(theta, cfg)
    law_parts = jax.jit(lambda sc: batch_parts(theta, sc, cfg))(val)
    J_law = float(aggregate(law_parts.cost, law_parts.diverged, cfg.objective))

    def law_input(s):
        init, step, _ = closed_loop(
            ctrl, s, ctrl.system, cfg.limits, dt=cfg.dt, mode=cfg.mode, features=feats
        )
        _, smp = jax.lax.scan(step, init, jnp.arange(n))
        return smp.u

    u_law = jax.jit(jax.vmap(law_input))(val)  # (B, n)
    pad = nb * per_block - n
    u_blk = jnp.pad(u_law, ((0, 0), (0, pad)), mode="edge").reshape(-1, nb, per_block).mean(-1)
    if args.input == "open":
        v0 = jnp.arctanh(jnp.clip(u_blk / u_max, -0.999, 0.999))
    else:
        v0 = jnp.zeros_like(u_blk)
    law = ctrl if args.input == "feedback" else None

    def parts(v):
        def one(vi, s):
            return scenario_cost(
                BlockInput(vi, args.block, u_max, law),
                s,
                ctrl.system,
                cfg.limits,
                cfg.objective,
                n=n,
                dt=cfg.dt,
                mode=cfg.mode,
                features=feats,
            )

        return jax.vmap(one)(v, val)

    def loss(v):
        p = parts(v)
        # Each scenario's cost depends on its own input only: the mean's gradient is each
        # scenario's own gradient over B, so one Adam over the batch optimises all at once.
        return aggregate(p.cost, p.diverged, cfg.objective), p

    vg = jax.jit(jax.value_and_grad(loss, has_aux=True))
    opt = optax.adam(args.lr)
    opt_state = opt.init(v0)

    def describe(p):
        ts = ", ".join(f"{float(jnp.mean(t)):.3f} s" for t in p.soft_settling)
        e = float(jnp.mean(p.energy)) * cfg.objective.w_energy
        return f"soft settling {ts}; energy term {e:.3f}; diverged {int(jnp.sum(p.diverged))}"

    print(f"# {args.system}, {args.val} validation scenarios, T = {cfg.T} s, dt = {cfg.dt} s,")
    print(f"# {args.input} input, blocks of {args.block} s ({nb} per scenario), Adam lr {args.lr}")
    print(f"# machine: {platform.machine()} {platform.processor() or ''}, JAX {jax.__version__}")
    print(f"law, gains {np.round(np.asarray(theta), 4).tolist()}: J = {J_law:.4f}")
    print(f"  {describe(law_parts)}")
    v, best, best_p, best_v = v0, None, None, v0
    t0 = time.perf_counter()
    for k in range(args.steps + 1):
        (J, p), g = vg(v)
        J = float(J)
        if best is None or J < best:
            best, best_p, best_v = J, p, v
        if k == 0:
            what = "the law's input held per block" if law is None else "the law, no correction"
            print(f"{what}: J = {J:.4f}  ({describe(p)})")
        elif k % args.report == 0 or k == args.steps:
            print(
                f"step {k}: J = {J:.4f}, best {best:.4f} ({100 * (best / J_law - 1):+.1f} % "
                f"against the law), {time.perf_counter() - t0:.0f} s"
            )
        if k < args.steps:
            upd, opt_state = opt.update(g, opt_state, v)
            v = optax.apply_updates(v, upd)
    print(f"best inputs: J = {best:.4f} ({100 * (best / J_law - 1):+.1f} % against the law)")
    print(f"  {describe(best_p)}")
    if args.save:

        def traj(s, c):
            init, step, _ = closed_loop(
                c, s, ctrl.system, cfg.limits, dt=cfg.dt, mode=cfg.mode, features=feats
            )
            _, smp = jax.lax.scan(step, init, jnp.arange(n))
            return smp.u, smp.x

        u_b, x_b = jax.jit(jax.vmap(lambda vi, s: traj(s, BlockInput(vi, args.block, u_max, law))))(
            best_v, val
        )
        _, x_l = jax.jit(jax.vmap(lambda s: traj(s, ctrl)))(val)
        np.savez(args.save, u_law=u_law, x_law=x_l, u_best=u_b, x_best=x_b, dt=cfg.dt)


if __name__ == "__main__":
    main()
