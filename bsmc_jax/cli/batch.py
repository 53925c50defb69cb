"""``bsmc batch``: a seeded batch of scenarios, its per-scenario CSV, summary and histograms."""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
import time
from typing import Any

from . import common


def add_parser(sub: Any, system_cls: Any) -> None:
    S = system_cls
    bat = sub.add_parser(
        "batch",
        help="simulate many sampled scenarios and summarise the outcomes",
        description=f"Simulate a seeded batch of {S.title} scenarios (initial states, "
        "disturbances, plant errors) under BSMC and report the distribution of the metrics "
        f"of {', '.join(o.name for o in S.outputs)} and of the input.",
    )
    common.add_system_option(bat, S)
    common.add_controller_options(bat, S)
    b = bat.add_argument_group("scenarios")
    b.add_argument("--n", type=common.positive_int("--n"), default=4096, help="scenarios (4096)")
    b.add_argument("--seed", type=int, default=0, help="sampler seed (0)")
    b.add_argument(
        "--ranges",
        metavar="FILE",
        help="sampling ranges (JSON); default ranges else; names: " + ", ".join(_range_names(S)),
    )
    common.add_numerics_options(bat, S)
    bat.add_argument(
        "--chunk",
        type=common.positive_int("--chunk"),
        default=1024,
        help="scenarios per call (1024)",
    )
    o = bat.add_argument_group("output")
    o.add_argument("--out", metavar="FILE.csv", help="one row per scenario: parameters, metrics")
    o.add_argument("--summary", metavar="FILE.json", help="summary statistics as JSON")
    o.add_argument("--plot", metavar="FILE.png", help="histograms of settling time, peak, energy")
    o.add_argument(
        "--worst", type=common.positive_int("--worst"), default=5, help="worst cases listed"
    )


def _range_names(S: Any) -> list[str]:
    from ..sim.sampler import range_names

    return list(range_names(S))


class Progress:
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


def batch_csv_bytes(scenarios: Any, result: Any, n: int, system: Any) -> bytes:
    import numpy as np

    from ..sim.batch import metric_columns, scenario_columns

    cols = {"id": np.arange(n)}
    cols |= {k: v[:n] for k, v in scenario_columns(scenarios, system).items()}
    cols |= {k: v[:n] for k, v in metric_columns(result.metrics).items()}
    for k in ("diverged", "t_diverged", "singular", "min_abs_coeff", "max_abs_u_demand"):
        cols[k] = np.asarray(getattr(result, k))[:n]
    cols["success"] = np.asarray(result.success)[:n]
    cols["status"] = np.asarray(result.status)[:n]
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    data = [np.asarray(v, dtype=float) for v in cols.values()]
    for i in range(n):
        buf.write(",".join("nan" if v[i] != v[i] else f"{v[i]:.10g}" for v in data) + "\n")
    return buf.getvalue().encode("utf-8")


def hist_plot_bytes(result: Any, summary: dict, title: str, fmt: str, system: Any) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    m = result.metrics
    o0 = system.outputs[0]
    panels = [
        (
            "settling time [s]",
            [
                (m.signals[k].settling_time, f"{o.name} {common.symbol(o.label)}")
                for k, o in enumerate(system.outputs)
            ],
        ),
        (
            f"transient peak |{common.symbol(o0.label)}| [{o0.unit}]",
            [(m.signals[0].peak_abs, f"{o0.name} {common.symbol(o0.label)}")],
        ),
        (f"input energy [{common.energy_unit(system.input_unit)}]", [(m.input.energy, "u")]),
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


def _report_rows(system: Any) -> list[tuple[str, str]]:
    rows = []
    for o in system.outputs:
        rows.append((f"{o.name}.settling_time", f"settling time {common.symbol(o.label)} [s]"))
    for o in system.outputs:
        sym = common.symbol(o.label)
        rows.append((f"{o.name}.peak_abs", f"transient peak |{sym}| [{o.unit}]"))
    for o in system.outputs:
        rows.append((f"{o.name}_recovery_time", f"recovery time {common.symbol(o.label)} [s]"))
    u = system.input_unit
    rows += [
        ("input.energy", f"energy [{common.energy_unit(u)}]"),
        ("input.max_abs_u", f"max |u| [{u}]"),
        ("input.total_variation", f"total variation u [{u}]"),
    ]
    return rows


def _scenario_brief(sc: dict, system: Any) -> str:
    """The worst case's initial state and force, leading output first."""
    lead = system.outputs[0].state
    idx = [lead, lead + 1] + [o.state for o in system.outputs[1:]]
    parts = []
    for i in idx:
        sym = common.symbol(system.state_labels[i])
        unit = f" {system.state_units[i]}" if i != lead + 1 else ""
        parts.append(f"{sym}0 {sc[system.state_names[i] + '0']:.3f}{unit}")
    u = system.input_unit
    return ", ".join(parts) + f", A {sc['amplitude']:.3g} {u}, ω {sc['omega']:.3g} rad/s"


def run(args: argparse.Namespace, system_cls: Any) -> int:
    S = system_cls
    common.check_limits_args(args, S)
    out = common.check_output(args.out, "--out", (".csv",))
    summary_path = common.check_output(args.summary, "--summary", (".json",))
    plot = common.check_output(args.plot, "--plot", common.PLOT_FORMATS)
    spec = common.load_spec(args, S)

    ranges = common.load_ranges(args, S)
    ctrl, plant, dtype, label = common.setup(args, spec)

    import json

    import jax

    from ..io.files import atomic_write_bytes
    from ..sim.batch import batch_result_from_chunks, simulate_batch, summarize
    from ..sim.loop import num_steps
    from ..sim.sampler import sample_scenarios

    steps = num_steps(args.T, args.dt)
    scenarios = sample_scenarios(jax.random.key(args.seed), args.n, ranges, dtype=dtype)
    t0 = time.perf_counter()
    finished: list = []
    interrupted = False
    try:
        result = simulate_batch(
            ctrl,
            scenarios,
            T=args.T,
            dt=args.dt,
            mode=args.mode,
            limits=common.limits_of(args, spec, S),
            plant=plant,
            chunk=args.chunk,
            progress=Progress(args.n, steps),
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
    summary = summarize(result, scenarios, worst=args.worst, system=S())
    summary["interrupted"] = interrupted
    summary["throughput_scenario_steps_per_s"] = n_done * steps / elapsed
    summary["wall_time_s"] = elapsed
    summary["settings"] = {
        "system": S.name,
        "controller": label,
        "n": args.n,
        "seed": args.seed,
        "T": args.T,
        "dt": args.dt,
        "mode": args.mode,
        "dtype": args.dtype,
        "chunk": args.chunk,
        "gains": args.gains,
        "bounds": common.bounds_of(args, S),
        "ranges": ranges.to_json(),
        "devices": [str(d) for d in jax.local_devices()],
    }
    if out is not None:
        atomic_write_bytes(out, batch_csv_bytes(scenarios, result, n_done, S()))
    if summary_path is not None:
        text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
        atomic_write_bytes(summary_path, text.encode("utf-8"))
    if plot is not None:
        atomic_write_bytes(
            plot, hist_plot_bytes(result, summary, label, plot.suffix[1:].lower(), S)
        )

    print(f"{label}, {n_done} scenarios (seed {args.seed}), T = {args.T:g} s, {args.dtype}")
    print(
        f"success {100 * summary['success_rate']:.1f} % ({summary['n_success']}/{args.n}), "
        f"diverged {summary['n_diverged']}, singular {summary['n_singular']}"
    )
    ms = summary["metrics"]
    print(f"{'metric (finite cases)':<34}{'mean':>10}{'median':>10}{'p95':>10}{'max':>10}")
    for key, name in _report_rows(S):
        st = ms[key]
        vals = [
            common.fmt(math.nan if st[k] is None else st[k])
            for k in ("mean", "median", "p95", "max")
        ]
        print(f"{name:<34}" + "".join(f"{v:>10}" for v in vals))
    hint = f"bsmc simulate --replay {out} --id ID" if out else "--out FILE.csv, then --replay"
    if S.name != "cart-pole":
        hint += f" --system {S.name}"
    print(f"worst scenarios (replay one with {hint}):")
    for w in summary["worst"]:
        status = (
            f"diverged at {w['t_diverged']:.3g} s"
            if w["diverged"]
            else (
                "not settled"
                if w["settling_time"] is None
                else f"settles {w['settling_time']:.3g} s"
            )
        )
        print(f"  id {w['id']}: {status}; {_scenario_brief(w['scenario'], S)}")
    print(
        f"throughput {summary['throughput_scenario_steps_per_s']:.3g} scenario-steps/s "
        f"({n_done} × {steps} steps in {elapsed:.2f} s, compile included)"
    )
    for path in (out, summary_path, plot):
        if path is not None:
            print(f"wrote {path}")
    return 130 if interrupted else 0
