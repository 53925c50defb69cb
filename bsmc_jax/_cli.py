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
from typing import Any, NamedTuple, NoReturn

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


def _add_controller_options(p: argparse.ArgumentParser) -> None:
    from . import SWITCHING_KINDS, VARIANTS

    g = p.add_argument_group("controller")
    g.add_argument("--gains", metavar="FILE", help="gains file (JSON, schema bsmc-gains/1)")
    g.add_argument("--variant", choices=VARIANTS, help="law variant (default: paper)")
    g.add_argument("--switching", choices=SWITCHING_KINDS, help="switching (default: tanh)")
    g.add_argument("--epsilon", type=_finite("--epsilon"), help="boundary layer ε (default 0.01)")
    g.add_argument("--u-max", type=_finite("--u-max"), help="actuator limit [N] (default: none)")


def _add_numerics_options(p: argparse.ArgumentParser) -> None:
    from . import MODES

    n = p.add_argument_group("numerics")
    n.add_argument("--T", type=_finite("--T"), default=40.0, help="horizon [s] (40)")
    n.add_argument("--dt", type=_finite("--dt"), default=1e-3, help="RK4 step [s] (0.001)")
    n.add_argument("--mode", choices=MODES, default="sampled", help="law timing (sampled)")
    n.add_argument(
        "--dtype", choices=("float64", "float32"), default="float64", help="precision (float64)"
    )
    n.add_argument(
        "--theta-max", type=_finite("--theta-max"), default=1.4, help="divergence |θ| [rad] (1.4)"
    )


def build_parser() -> argparse.ArgumentParser:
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
    _add_controller_options(sim)
    s = sim.add_argument_group("scenario")
    s.add_argument("--p0", type=_finite("--p0"), help="cart position [m] (0)")
    s.add_argument("--p-dot0", type=_finite("--p-dot0"), help="cart speed [m/s] (0)")
    s.add_argument("--theta0", type=_finite("--theta0"), help="rod angle [rad] (0.5)")
    s.add_argument("--theta-dot0", type=_finite("--theta-dot0"), help="rod rate [rad/s] (0)")
    s.add_argument(
        "--disturbance",
        choices=DISTURBANCE_PRESETS,
        help="paper: 0.3 cos(t) N on [20, 30] s; none (default: paper)",
    )
    s.add_argument(
        "--replay",
        metavar="METRICS.csv",
        help="take the whole scenario (state, disturbances, plant errors) from a row of "
        "bsmc batch --out; with --id",
    )
    s.add_argument("--id", type=int, help="scenario id to replay")
    _add_numerics_options(sim)
    o = sim.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="write the trajectory as CSV")
    o.add_argument(
        "--decimate",
        type=_positive_int("--decimate"),
        default=1,
        help="keep every K-th sample in --out (1)",
    )
    o.add_argument("--plot", metavar="FILE.png", help="plot p, θ, u and s1..s4 (Figs 2–5)")

    bat = sub.add_parser(
        "batch",
        help="simulate many sampled scenarios and summarise the outcomes",
        description="Simulate a seeded batch of scenarios (initial states, disturbances, plant "
        "errors) under BSMC and report the distribution of the SPEC §6 metrics.",
    )
    _add_controller_options(bat)
    b = bat.add_argument_group("scenarios")
    b.add_argument("--n", type=_positive_int("--n"), default=4096, help="scenarios (4096)")
    b.add_argument("--seed", type=int, default=0, help="sampler seed (0)")
    b.add_argument("--ranges", metavar="FILE", help="sampling ranges (JSON); default ranges else")
    _add_numerics_options(bat)
    bat.add_argument(
        "--chunk", type=_positive_int("--chunk"), default=1024, help="scenarios per call (1024)"
    )
    o = bat.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="one row per scenario: parameters, metrics")
    o.add_argument("--summary", metavar="FILE.json", help="summary statistics as JSON")
    o.add_argument("--plot", metavar="FILE.png", help="histograms of settling time, peak, energy")
    o.add_argument("--worst", type=_positive_int("--worst"), default=5, help="worst cases listed")

    rep = sub.add_parser(
        "reproduce",
        help="the paper's test for BSMC (Table 1 and tuned gains), LQR and SMC: Figs 2-5, Table 2",
        description="Simulate the paper's test (theta0 = 0.5 rad, 0.3 cos t N on [20, 30] s) "
        "for each controller and write Figs 2-5 (PNG) and Table 2 (Markdown and CSV) into "
        "--outdir. Without --gains the tuned gains come from `bsmc tune` with its defaults "
        "(written to OUTDIR/tuned_gains.json).",
    )
    rep.add_argument("--outdir", required=True, metavar="DIR", help="folder for the outputs")
    rep.add_argument("--gains", metavar="FILE", help="tuned gains file (default: tune now)")
    rep.add_argument(
        "--controllers",
        default="bsmc_table1,bsmc_tuned,lqr,smc",
        help="comma-separated: bsmc_table1, bsmc_tuned, lqr, smc (all)",
    )
    rep.add_argument("--theta0", type=_finite("--theta0"), default=0.5, help="rod angle [rad]")
    rep.add_argument("--T", type=_finite("--T"), default=40.0, help="horizon [s] (40)")
    rep.add_argument("--dt", type=_finite("--dt"), default=1e-3, help="RK4 step [s] (0.001)")

    from tuning.cli import add_parser as add_tune_parser

    add_tune_parser(sub, sys.modules[__name__])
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


def _fmt(v: Any) -> str:
    v = float(v)
    if math.isnan(v):
        return "—"
    return f"{v:.4g}"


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


def _check_common(args: argparse.Namespace) -> None:
    from ._simulate import num_steps

    try:
        num_steps(args.T, args.dt)
    except ValueError as e:
        raise BadInput(str(e)) from None
    if not 0 < args.theta_max < math.pi / 2:
        raise BadInput(f"--theta-max must be in (0, π/2) rad, got {args.theta_max}")
    if args.epsilon is not None and args.epsilon <= 0:
        raise BadInput(f"--epsilon must be > 0, got {args.epsilon}")
    if args.u_max is not None and args.u_max <= 0:
        raise BadInput(f"--u-max must be > 0, got {args.u_max}")


def _load_spec(args: argparse.Namespace) -> Any:
    from ._gains_file import GainsFile, GainsFileError, load_gains_file

    try:
        return load_gains_file(args.gains) if args.gains else GainsFile()
    except GainsFileError as e:
        raise BadInput(str(e)) from None


def _load_ranges(args: argparse.Namespace) -> Any:
    """``--ranges`` (or the defaults), validated, with ``theta0`` inside ``--theta-max``."""
    from ._sampler import ScenarioRanges, load_ranges

    try:
        ranges = load_ranges(args.ranges) if args.ranges else ScenarioRanges()
    except ValueError as e:
        raise BadInput(str(e)) from None
    if max(abs(v) for v in ranges.theta0) >= args.theta_max:
        raise BadInput(
            f"range 'theta0' {list(ranges.theta0)} reaches the divergence threshold "
            f"--theta-max {args.theta_max} rad"
        )
    return ranges


def _run_options(args: argparse.Namespace, spec: Any) -> dict[str, Any]:
    """The simulation settings shared by ``simulate`` and ``batch`` (``--u-max`` over the
    gains file's ``controller.u_max``)."""
    return dict(
        T=args.T,
        dt=args.dt,
        mode=args.mode,
        u_max=spec.u_max if args.u_max is None else args.u_max,
        theta_max=args.theta_max,
    )


class _Setup(NamedTuple):
    controller: Any
    plant: Any
    dtype: Any
    label: str


def _setup(args: argparse.Namespace, spec: Any) -> _Setup:
    """Precision, compilation cache and the controller, with CLI options over the file's."""
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    _enable_compilation_cache()

    import jax.numpy as jnp

    from ._controller import BSMC
    from ._gains import Gains
    from ._regular_form import CartPoleRegularForm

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
    label = f"BSMC ({variant}, {switching_kind}, ε = {epsilon:g}), {args.mode}, dt = {args.dt:g} s"
    return _Setup(ctrl, plant, dtype, label)


_SCENARIO_DEFAULTS = {"p0": 0.0, "p_dot0": 0.0, "theta0": 0.5, "theta_dot0": 0.0}


def _replay_row(path: str, scenario_id: int) -> dict[str, float]:
    import csv

    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if "id" not in (reader.fieldnames or []):
                raise BadInput(f"--replay {path}: no 'id' column (not a bsmc batch CSV)")
            for row in reader:
                if row["id"].strip() == str(scenario_id):
                    return {k: float(v) for k, v in row.items() if k is not None}
    except (OSError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else type(e).__name__
        raise BadInput(f"--replay {path}: cannot read ({reason})") from None
    except ValueError as e:
        raise BadInput(f"--replay {path}: malformed row ({e})") from None
    raise BadInput(f"--replay {path}: no scenario with id {scenario_id}")


def cmd_simulate(args: argparse.Namespace) -> int:
    _check_common(args)
    replay = None
    if args.replay is not None or args.id is not None:
        if args.replay is None or args.id is None:
            raise BadInput("--replay and --id go together")
        given = [k for k in (*_SCENARIO_DEFAULTS, "disturbance") if getattr(args, k) is not None]
        if given:
            raise BadInput(f"--replay sets the whole scenario; drop --{given[0].replace('_', '-')}")
        replay = _replay_row(args.replay, args.id)
        args.theta0, args.p0 = replay.get("theta0", math.nan), replay.get("p0", math.nan)
        args.disturbance = f"replay of {args.replay} id {args.id}"
    for k, v in _SCENARIO_DEFAULTS.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.disturbance is None:
        args.disturbance = "paper"
    if not math.isfinite(args.theta0) or abs(args.theta0) >= math.pi / 2:
        raise BadInput(f"--theta0 {args.theta0} rad is outside the controller's domain |θ| < π/2")
    if abs(args.theta0) >= args.theta_max:
        raise BadInput(
            f"--theta0 {args.theta0} rad is beyond the divergence threshold "
            f"--theta-max {args.theta_max} rad"
        )
    out = _check_output(args.out, "--out", (".csv",))
    plot = _check_output(args.plot, "--plot", PLOT_FORMATS)
    spec = _load_spec(args)
    ctrl, plant, dtype, label = _setup(args, spec)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from ._io import atomic_write_bytes
    from ._metrics import trajectory_metrics
    from ._scenario import paper_scenario
    from ._simulate import simulate

    if replay is not None:
        from ._batch import scenario_from_columns

        try:
            scenario = scenario_from_columns(replay)
        except ValueError as e:
            raise BadInput(f"--replay {args.replay}: {e}") from None
    else:
        scenario = paper_scenario(
            args.theta0, args.p0, args.p_dot0, args.theta_dot0, args.disturbance
        )
    scenario = jax.tree.map(
        lambda v: v if v.dtype == np.uint32 else jnp.asarray(v, dtype=dtype),
        jax.tree.map(np.asarray, scenario),
    )
    t0 = time.perf_counter()
    traj = simulate(ctrl, scenario, **_run_options(args, spec), plant=plant)
    m = jax.jit(trajectory_metrics)(traj, scenario)
    jax.block_until_ready(m)
    elapsed = time.perf_counter() - t0

    title = f"{label}, θ0 = {args.theta0:g} rad, disturbance: {args.disturbance}"
    if out is not None:
        atomic_write_bytes(out, _csv_bytes(traj, args.decimate))
    if plot is not None:
        atomic_write_bytes(plot, _plot_bytes(traj, scenario, title, plot.suffix[1:].lower()))

    print(title)
    print(f"T = {args.T:g} s, {args.dtype}, simulated in {elapsed:.2f} s (compile included)")
    print(
        metrics_table(
            m, bool(np.isfinite(np.asarray(scenario.t_on))) and args.T > float(scenario.t_on)
        )
    )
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


class _Progress:
    """A one-line progress bar on stderr, redrawn after each chunk."""

    def __init__(self, total: int, steps: int) -> None:
        self.total, self.steps = total, steps
        self.t0 = time.perf_counter()
        self.enabled = sys.stderr.isatty() or bool(os.environ.get("BSMC_PROGRESS"))

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        bar = "#" * int(30 * done / total)
        rate = done * self.steps / el if el > 0 else 0.0
        end = "\n" if done == total else "\r"
        print(
            f"\r[{bar:<30}] {done}/{total} scenarios, {el:.1f} s, {rate:.3g} scenario-steps/s",
            end=end,
            file=sys.stderr,
            flush=True,
        )


def _batch_csv_bytes(scenarios: Any, result: Any, n: int) -> bytes:
    import numpy as np

    from ._batch import metric_columns, scenario_columns

    cols = {"id": np.arange(n)}
    cols |= {k: v[:n] for k, v in scenario_columns(scenarios).items()}
    cols |= {k: v[:n] for k, v in metric_columns(result.metrics).items()}
    for k in ("diverged", "t_diverged", "singular", "min_abs_coeff", "max_abs_u_demand"):
        cols[k] = np.asarray(getattr(result, k))[:n]
    cols["success"] = np.asarray(result.success)[:n]
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    data = [np.asarray(v, dtype=float) for v in cols.values()]
    for i in range(n):
        buf.write(",".join("nan" if v[i] != v[i] else f"{v[i]:.10g}" for v in data) + "\n")
    return buf.getvalue().encode("utf-8")


def _hist_plot_bytes(result: Any, summary: dict, title: str, fmt: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    m = result.metrics
    panels = [
        (
            "settling time [s]",
            [(m.pendulum.settling_time, "pendulum θ"), (m.cart.settling_time, "cart p")],
        ),
        ("transient peak |θ| [rad]", [(m.pendulum.peak_abs, "pendulum θ")]),
        ("input energy [N²·s]", [(m.input.energy, "u")]),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    for ax, (label, series) in zip(axes, panels, strict=True):
        for values, name in series:
            v = np.asarray(values)
            v = v[np.isfinite(v) & ~np.asarray(result.diverged)]
            if not v.size:
                continue
            bins = 40
            if "energy" in label and v.min() > 0 and v.max() > 100 * v.min():
                bins = np.geomspace(v.min(), v.max(), 41)  # heavy tail: log-spaced bins
                ax.set_xscale("log")
            ax.hist(v, bins=bins, alpha=0.6, label=f"{name} ({v.size} finite)")
        ax.set_xlabel(label)
        ax.set_ylabel("scenarios")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(
        f"{title}: success {100 * summary['success_rate']:.1f} % of {summary['n']}, "
        f"{summary['n_diverged']} diverged",
        fontsize=10,
    )
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=100)
    plt.close(fig)
    return buf.getvalue()


def cmd_batch(args: argparse.Namespace) -> int:
    _check_common(args)
    out = _check_output(args.out, "--out", (".csv",))
    summary_path = _check_output(args.summary, "--summary", (".json",))
    plot = _check_output(args.plot, "--plot", PLOT_FORMATS)
    spec = _load_spec(args)

    ranges = _load_ranges(args)
    ctrl, plant, dtype, label = _setup(args, spec)

    import json

    import jax

    from ._batch import batch_result_from_chunks, simulate_batch, summarize
    from ._io import atomic_write_bytes
    from ._sampler import sample_scenarios
    from ._simulate import num_steps

    steps = num_steps(args.T, args.dt)
    scenarios = sample_scenarios(jax.random.key(args.seed), args.n, ranges, dtype=dtype)
    t0 = time.perf_counter()
    finished: list = []
    interrupted = False
    try:
        result = simulate_batch(
            ctrl,
            scenarios,
            **_run_options(args, spec),
            plant=plant,
            chunk=args.chunk,
            progress=_Progress(args.n, steps),
            sink=finished,
        )
    except KeyboardInterrupt:
        if not finished:
            raise
        # Keep every finished chunk: write the scenarios done so far, marked as partial.
        interrupted = True
        result = batch_result_from_chunks(finished)
        done = int(result.diverged.shape[0])
        scenarios = jax.tree.map(lambda a: a[:done], scenarios)
        print(f"\nbsmc: interrupted after {done} of {args.n} scenarios", file=sys.stderr)
    elapsed = time.perf_counter() - t0
    n_done = int(result.diverged.shape[0])
    summary = summarize(result, scenarios, worst=args.worst)
    summary["interrupted"] = interrupted
    summary["throughput_scenario_steps_per_s"] = n_done * steps / elapsed
    summary["wall_time_s"] = elapsed
    summary["settings"] = {
        "controller": label,
        "n": args.n,
        "seed": args.seed,
        "T": args.T,
        "dt": args.dt,
        "mode": args.mode,
        "dtype": args.dtype,
        "chunk": args.chunk,
        "gains": args.gains,
        "ranges": ranges.to_json(),
        "devices": [str(d) for d in jax.local_devices()],
    }
    if out is not None:
        atomic_write_bytes(out, _batch_csv_bytes(scenarios, result, n_done))
    if summary_path is not None:
        text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
        atomic_write_bytes(summary_path, text.encode("utf-8"))
    if plot is not None:
        atomic_write_bytes(plot, _hist_plot_bytes(result, summary, label, plot.suffix[1:].lower()))

    print(f"{label}, {n_done} scenarios (seed {args.seed}), T = {args.T:g} s, {args.dtype}")
    print(
        f"success {100 * summary['success_rate']:.1f} % ({summary['n_success']}/{args.n}), "
        f"diverged {summary['n_diverged']}, singular {summary['n_singular']}"
    )
    ms = summary["metrics"]
    print(f"{'metric (finite cases)':<34}{'mean':>10}{'median':>10}{'p95':>10}{'max':>10}")
    for key, name in (
        ("pendulum.settling_time", "settling time θ [s]"),
        ("cart.settling_time", "settling time p [s]"),
        ("pendulum.peak_abs", "transient peak |θ| [rad]"),
        ("cart.peak_abs", "transient peak |p| [m]"),
        ("pendulum_recovery_time", "recovery time θ [s]"),
        ("cart_recovery_time", "recovery time p [s]"),
        ("input.energy", "energy [N²·s]"),
        ("input.max_abs_u", "max |u| [N]"),
        ("input.total_variation", "total variation u [N]"),
    ):
        st = ms[key]
        vals = [
            _fmt(math.nan if st[k] is None else st[k]) for k in ("mean", "median", "p95", "max")
        ]
        print(f"{name:<34}" + "".join(f"{v:>10}" for v in vals))
    hint = f"bsmc simulate --replay {out} --id ID" if out else "--out FILE.csv, then --replay"
    print(f"worst scenarios (replay one with {hint}):")
    for w in summary["worst"]:
        sc = w["scenario"]
        status = (
            f"diverged at {w['t_diverged']:.3g} s"
            if w["diverged"]
            else (
                "not settled"
                if w["settling_time"] is None
                else f"settles {w['settling_time']:.3g} s"
            )
        )
        print(
            f"  id {w['id']}: {status}; θ0 {sc['theta0']:.3f} rad, θ̇0 {sc['theta_dot0']:.3f}, "
            f"p0 {sc['p0']:.3f} m, A {sc['amplitude']:.3g} N, ω {sc['omega']:.3g} rad/s"
        )
    print(
        f"throughput {summary['throughput_scenario_steps_per_s']:.3g} scenario-steps/s "
        f"({n_done} × {steps} steps in {elapsed:.2f} s, compile included)"
    )
    for path in (out, summary_path, plot):
        if path is not None:
            print(f"wrote {path}")
    return 130 if interrupted else 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from ._reproduce import CONTROLLER_NAMES

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for c in names:
        if c not in CONTROLLER_NAMES:
            raise BadInput(
                f"--controllers: unknown controller {c!r}; expected {', '.join(CONTROLLER_NAMES)}"
            )
    if not names:
        raise BadInput("--controllers: no controller given")
    outdir = Path(args.outdir)
    if outdir.exists() and not outdir.is_dir():
        raise BadInput(f"--outdir {outdir}: not a folder")
    parent = outdir if outdir.exists() else outdir.parent
    if not parent.is_dir():
        raise BadInput(f"--outdir {outdir}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise BadInput(f"--outdir {outdir}: folder {parent} is not writable")
    from ._simulate import num_steps

    try:
        num_steps(args.T, args.dt)
    except ValueError as e:
        raise BadInput(str(e)) from None
    if not abs(args.theta0) < 1.4:
        raise BadInput(f"--theta0 {args.theta0}: must satisfy |theta0| < 1.4 rad")
    spec = None
    if "bsmc_tuned" in names and args.gains:
        from ._gains_file import GainsFileError, load_gains_file

        try:
            spec = load_gains_file(args.gains)
        except GainsFileError as e:
            raise BadInput(str(e)) from None
    outdir.mkdir(exist_ok=True)
    if "bsmc_tuned" in names and spec is None:
        from ._gains_file import load_gains_file

        tuned = outdir / "tuned_gains.json"
        print(f"no --gains: tuning with the defaults of `bsmc tune`, writing {tuned}")
        rc = main(["tune", "--out", str(tuned)])
        if rc != 0:
            return rc
        spec = load_gains_file(tuned)
    import jax

    jax.config.update("jax_enable_x64", True)
    _enable_compilation_cache()
    from ._reproduce import reproduce

    written = reproduce(outdir, names, spec, theta0=args.theta0, T=args.T, dt=args.dt)
    print((outdir / "table2.md").read_text())
    for p in written.values():
        print(f"wrote {p}")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from tuning.cli import run

    return run(args, sys.modules[__name__])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_BAD_INPUT
        return {
            "simulate": cmd_simulate,
            "batch": cmd_batch,
            "tune": cmd_tune,
            "reproduce": cmd_reproduce,
        }[args.command](args)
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
