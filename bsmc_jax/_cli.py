"""The ``bsmc`` command line: a thin layer that parses, validates, calls the library, formats.

Bad input of any kind prints one line ``bsmc: error: ...`` and exits with status 2; outputs
are written atomically, so a failed run leaves no file behind.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

EXIT_BAD_INPUT = 2
CACHE_ENV = "BSMC_CACHE_DIR"
PLOT_FORMATS = (".png", ".pdf", ".svg")


class BadInput(Exception):
    """Raised for any user error; turned into one line on stderr and exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise BadInput(message)


def _finite(name: str):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        return v

    parse.__name__ = name
    return parse


def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
        return v

    parse.__name__ = name
    return parse


def build_parser() -> argparse.ArgumentParser:
    from . import MODES, SWITCHING_KINDS, VARIANTS
    from ._scenario import DISTURBANCE_PRESETS

    parser = _Parser(
        prog="bsmc",
        description="Simulate and tune backstepping sliding-mode control of a cart-pendulum.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sim = sub.add_parser(
        "simulate",
        help="simulate one closed-loop run and print its Table 2 metrics",
        description="Simulate the cart-pendulum under BSMC for one scenario (default: the "
        "paper's test: theta0 = 0.5 rad, 0.3 cos t N on [20, 30] s, T = 40 s, Table 1 gains).",
    )
    g = sim.add_argument_group("controller")
    g.add_argument("--gains", metavar="FILE", help="gains file (JSON, schema bsmc-gains/1)")
    g.add_argument("--variant", choices=VARIANTS, help="law variant (default: paper)")
    g.add_argument(
        "--switching", choices=SWITCHING_KINDS, help="switching function (default: tanh)"
    )
    g.add_argument("--epsilon", type=_finite("--epsilon"), help="boundary layer ε (default 0.01)")
    g.add_argument("--u-max", type=_finite("--u-max"), help="actuator limit [N] (default: none)")
    s = sim.add_argument_group("scenario")
    s.add_argument("--p0", type=_finite("--p0"), default=0.0, help="cart position [m] (0)")
    s.add_argument("--p-dot0", type=_finite("--p-dot0"), default=0.0, help="cart speed [m/s] (0)")
    s.add_argument("--theta0", type=_finite("--theta0"), default=0.5, help="rod angle [rad] (0.5)")
    s.add_argument(
        "--theta-dot0", type=_finite("--theta-dot0"), default=0.0, help="rod rate [rad/s] (0)"
    )
    s.add_argument(
        "--disturbance",
        choices=DISTURBANCE_PRESETS,
        default="paper",
        help="paper: 0.3 cos(t) N on [20, 30] s; none (default: paper)",
    )
    n = sim.add_argument_group("numerics")
    n.add_argument("--T", type=_finite("--T"), default=40.0, help="horizon [s] (40)")
    n.add_argument("--dt", type=_finite("--dt"), default=1e-3, help="RK4 step [s] (0.001)")
    n.add_argument("--mode", choices=MODES, default="sampled", help="law timing (sampled)")
    n.add_argument(
        "--dtype", choices=("float64", "float32"), default="float64", help="precision (float64)"
    )
    n.add_argument(
        "--theta-max", type=_finite("--theta-max"), default=1.4, help="divergence |θ| [rad] (1.4)"
    )
    o = sim.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="write the trajectory as CSV")
    o.add_argument(
        "--decimate",
        type=_positive_int("--decimate"),
        default=1,
        help="keep every K-th sample in --out (1)",
    )
    o.add_argument("--plot", metavar="FILE.png", help="plot p, θ, u and s1..s4 (Figs 2–5)")
    return parser


def _check_output(path: str | None, option: str, suffixes: tuple[str, ...]) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise BadInput(f"{option} {path}: file name must end in {' or '.join(suffixes)}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise BadInput(f"{option} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise BadInput(f"{option} {path}: folder {parent} is not writable")
    if p.is_dir():
        raise BadInput(f"{option} {path}: is a folder")
    return p


def _enable_compilation_cache() -> None:
    import jax

    cache = os.environ.get(CACHE_ENV)
    if cache is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
        cache = os.path.join(base, "bsmc_jax", "jax")
    if cache.lower() in ("", "off", "0", "none"):
        return
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _fmt(v: Any, unit: str = "") -> str:
    v = float(v)
    if math.isnan(v):
        return "—"
    return f"{v:.4g}{unit}"


def metrics_table(m: Any, disturbed: bool) -> str:
    """Table 2 rows for the pendulum and the cart, then the input metrics."""
    rows = [
        ("Peak undershoot", m.pendulum.undershoot, m.cart.undershoot),
        ("Peak overshoot", m.pendulum.overshoot, m.cart.overshoot),
        ("Rise time [s]", m.pendulum.rise_time, m.cart.rise_time),
        ("Peak time [s]", m.pendulum.peak_time, m.cart.peak_time),
        ("Settling time [s]", m.pendulum.settling_time, m.cart.settling_time),
    ]
    if disturbed:
        rows += [
            (
                "Disturbance peak |e|",
                m.pendulum_disturbance.peak_abs,
                m.cart_disturbance.peak_abs,
            ),
            ("Recovery time [s]", m.pendulum_recovery_time, m.cart_recovery_time),
        ]
    lines = [f"{'Specification':<22}{'Pendulum θ [rad]':>18}{'Cart p [m]':>14}"]
    lines += [f"{name:<22}{_fmt(a):>18}{_fmt(b):>14}" for name, a, b in rows]
    lines.append(
        f"Input: energy {_fmt(m.input.energy)} N²·s, max|u| {_fmt(m.input.max_abs_u)} N, "
        f"total variation {_fmt(m.input.total_variation)} N"
    )
    return "\n".join(lines)


def _csv_bytes(traj: Any, k: int) -> bytes:
    import numpy as np

    data = np.column_stack(
        [np.asarray(traj.t), np.asarray(traj.x), np.asarray(traj.u), np.asarray(traj.s)]
    )[::k]
    buf = io.StringIO()
    np.savetxt(
        buf,
        data,
        delimiter=",",
        fmt="%.10g",
        header="t,p,p_dot,theta,theta_dot,u,s1,s2,s3,s4",
        comments="",
    )
    return buf.getvalue().encode("utf-8")


def _plot_bytes(traj: Any, scenario: Any, title: str, fmt: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.asarray(traj.t)
    x = np.asarray(traj.x)
    s = np.asarray(traj.s)
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True, constrained_layout=True)
    panels = [
        (x[:, 0], "cart position p [m]", "Fig. 2: cart position"),
        (x[:, 2], "rod angle θ [rad]", "Fig. 3: rod angle"),
        (np.asarray(traj.u), "control input u [N]", "Fig. 4: control input"),
    ]
    for ax, (y, label, name) in zip(axes, panels, strict=False):
        ax.plot(t, y, lw=1.2)
        ax.set_ylabel(label)
        ax.set_title(name, loc="left", fontsize=10)
    for i, ls in ((1, "-"), (3, "-"), (0, ":"), (2, ":")):
        axes[3].plot(t, s[:, i], ls, lw=1.2 if ls == "-" else 0.9, label=f"s{i + 1}")
    axes[3].set_ylabel("sliding variables")
    axes[3].set_title("Fig. 5: sliding variables (s2, s4 solid)", loc="left", fontsize=10)
    axes[3].legend(ncol=4, fontsize=8, loc="upper right")
    axes[3].set_xlabel("time t [s]")
    t_on, t_off = float(scenario.t_on), float(scenario.t_off)
    if math.isfinite(t_on) and float(scenario.amplitude) != 0.0:
        for ax in axes:
            ax.axvspan(t_on, min(t_off, t[-1]), color="0.9", zorder=0)
        axes[0].text(t_on, axes[0].get_ylim()[1], " disturbance", va="top", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=110)
    plt.close(fig)
    return buf.getvalue()


def cmd_simulate(args: argparse.Namespace) -> int:
    from ._simulate import num_steps

    try:
        num_steps(args.T, args.dt)
    except ValueError as e:
        raise BadInput(str(e)) from None
    if not 0 < args.theta_max < math.pi / 2:
        raise BadInput(f"--theta-max must be in (0, π/2) rad, got {args.theta_max}")
    if abs(args.theta0) >= math.pi / 2:
        raise BadInput(f"--theta0 {args.theta0} rad is outside the controller's domain |θ| < π/2")
    if abs(args.theta0) >= args.theta_max:
        raise BadInput(
            f"--theta0 {args.theta0} rad is beyond the divergence threshold "
            f"--theta-max {args.theta_max} rad"
        )
    if args.epsilon is not None and args.epsilon <= 0:
        raise BadInput(f"--epsilon must be > 0, got {args.epsilon}")
    if args.u_max is not None and args.u_max <= 0:
        raise BadInput(f"--u-max must be > 0, got {args.u_max}")
    out = _check_output(args.out, "--out", (".csv",))
    plot = _check_output(args.plot, "--plot", PLOT_FORMATS)

    from ._gains_file import GainsFile, GainsFileError, atomic_write_bytes, load_gains_file

    try:
        spec = load_gains_file(args.gains) if args.gains else GainsFile()
    except GainsFileError as e:
        raise BadInput(str(e)) from None

    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    _enable_compilation_cache()

    import jax.numpy as jnp

    from ._controller import BSMC
    from ._gains import Gains
    from ._metrics import trajectory_metrics
    from ._regular_form import CartPoleRegularForm
    from ._scenario import paper_scenario
    from ._simulate import simulate

    dtype = jnp.dtype(args.dtype)
    variant = args.variant or spec.variant
    switching_kind = args.switching or spec.switching
    epsilon = spec.epsilon if args.epsilon is None else args.epsilon

    def arr(v: Any) -> Any:
        return jnp.asarray(v, dtype=dtype)

    plant = jax.tree.map(arr, spec.plant)
    ctrl = BSMC(
        gains=Gains(eta=arr(spec.gains.eta), gamma=arr(spec.gains.gamma)),
        epsilon=arr(epsilon),
        system=CartPoleRegularForm(plant),
        variant=variant,
        switching=switching_kind,
    )
    scenario = jax.tree.map(
        arr,
        paper_scenario(args.theta0, args.p0, args.p_dot0, args.theta_dot0, args.disturbance),
    )
    t0 = time.perf_counter()
    traj = simulate(
        ctrl,
        scenario,
        T=args.T,
        dt=args.dt,
        mode=args.mode,
        plant=plant,
        u_max=math.inf if args.u_max is None else args.u_max,
        theta_max=args.theta_max,
    )
    m = jax.jit(trajectory_metrics)(traj, scenario)
    jax.block_until_ready(m)
    elapsed = time.perf_counter() - t0

    title = (
        f"BSMC ({variant}, {switching_kind}, ε = {epsilon:g}), {args.mode}, "
        f"dt = {args.dt:g} s, θ0 = {args.theta0:g} rad, disturbance: {args.disturbance}"
    )
    if out is not None:
        atomic_write_bytes(out, _csv_bytes(traj, args.decimate))
    if plot is not None:
        atomic_write_bytes(plot, _plot_bytes(traj, scenario, title, plot.suffix[1:].lower()))

    print(title)
    print(f"T = {args.T:g} s, {args.dtype}, simulated in {elapsed:.2f} s (compile included)")
    print(metrics_table(m, args.disturbance != "none"))
    if bool(traj.diverged):
        print(f"DIVERGED at t = {float(traj.t_diverged):.4g} s (state frozen from then on)")
    if bool(traj.singular):
        print(
            f"WARNING: singular point of the law: min |coeff of U| = "
            f"{float(traj.min_abs_coeff):.3g}, max demanded |u| = "
            f"{float(traj.max_abs_u_demand):.4g} N"
        )
    for path in (out, plot):
        if path is not None:
            print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_BAD_INPUT
        return {"simulate": cmd_simulate}[args.command](args)
    except BadInput as e:
        print(f"bsmc: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("bsmc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of stdout went away (e.g. `| head`); nothing more to say.
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
