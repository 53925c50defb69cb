"""``bsmc reproduce``: the paper's test, reproduced and compared (Figs 2–5 and Table 2).

A study of the cart-pendulum only (the paper's system); it lives with the command line, not in
the core library.

The paper's case: ``θ0 = 0.5 rad``, everything else 0, ``0.3 cos t`` N on ``[20, 30] s``,
``T = 40 s``. Controllers: BSMC with Table 1 gains, BSMC with tuned gains (a gains file),
LQR and conventional SMC (:mod:`bsmc_jax.control.baselines`). Each is simulated with
:func:`simulate` and measured with :func:`trajectory_metrics` (the numbers ``bsmc simulate``
prints for the same run). The paper's comparison controller (Chen & Huang 2012, its [15])
is not available and is not invented; the paper's own BSMC column is quoted beside ours.
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..io.files import atomic_write_bytes
from ..systems.catalog import CartPoleInfo
from . import common
from .common import BadInput

#: Table 2 of the paper, its BSMC columns (pendulum, cart), as printed.
PAPER_TABLE2_BSMC = {
    "Peak undershoot": (-0.725, 1.180),
    "Peak overshoot": (0.172, 0.952),
    "Rise time [s]": (0.215, 0.214),
    "Peak time [s]": (0.312, 0.457),
    "Settling time [s]": (0.865, 0.564),
}
_P, _THETA = CartPoleInfo.state_index("p"), CartPoleInfo.state_index("theta")
CONTROLLER_NAMES = ("bsmc_table1", "bsmc_tuned", "lqr", "smc")
LABELS = {
    "bsmc_table1": "BSMC, Table 1 gains",
    "bsmc_tuned": "BSMC, tuned gains",
    "lqr": "LQR",
    "smc": "SMC (first order, sign)",
}
FIGURES = (
    "fig2_cart_position.png",
    "fig3_rod_angle.png",
    "fig4_control_input.png",
    "fig5_sliding_surfaces.png",
)


class Run(NamedTuple):
    name: str
    traj: Any
    metrics: Any
    u_max: float


def controllers(names, tuned_spec=None) -> dict[str, tuple[Any, float]]:
    """``name -> (controller, u_max)`` in float64-ready form (arrays follow the state)."""
    import jax

    from ..control.baselines import LQR, SMC
    from ..control.bsmc import BSMC

    out = {}
    for name in names:
        if name == "bsmc_table1":
            out[name] = (BSMC(), math.inf)
        elif name == "bsmc_tuned":
            s = tuned_spec
            out[name] = (
                BSMC(
                    gains=jax.tree.map(np.asarray, s.gains),
                    epsilon=s.epsilon,
                    variant=s.variant,
                    switching=s.switching,
                ),
                s.u_max,
            )
        elif name == "lqr":
            out[name] = (LQR(), math.inf)
        elif name == "smc":
            out[name] = (SMC(), math.inf)
        else:
            raise ValueError(f"unknown controller {name!r}; expected one of {CONTROLLER_NAMES}")
    return out


def run_all(names, tuned_spec=None, *, theta0=0.5, T=40.0, dt=1e-3) -> list[Run]:
    from ..metrics.signal import trajectory_metrics
    from ..sim.loop import simulate
    from ..systems.cart_pole import paper_scenario

    scen = paper_scenario(theta0)
    runs = []
    for name, (ctrl, u_max) in controllers(names, tuned_spec).items():
        traj = simulate(ctrl, scen, T=T, dt=dt, u_max=u_max)
        runs.append(Run(name, traj, trajectory_metrics(traj, scen), u_max))
    return runs


def table_rows(runs: list[Run]) -> list[tuple[str, list[float]]]:
    """Table 2 rows: (label, one value per run, pendulum then cart), then the input's."""
    rows = []
    for label, key in (
        ("Peak undershoot", "undershoot"),
        ("Peak overshoot", "overshoot"),
        ("Rise time [s]", "rise_time"),
        ("Peak time [s]", "peak_time"),
        ("Settling time [s]", "settling_time"),
    ):
        rows.append((f"{label} (pendulum θ [rad])", label, "pendulum", key))
        rows.append((f"{label} (cart p [m])", label, "cart", key))  # the paper's outputs
    out = []
    for full, label, part, key in rows:
        vals = [float(getattr(r.metrics[part], key)) for r in runs]
        paper = PAPER_TABLE2_BSMC[label][0 if part == "pendulum" else 1]
        out.append((full, vals, paper))
    for full, key in (
        ("Energy Σu²dt [N²·s]", "energy"),
        ("Peak input magnitude max abs(u) [N]", "max_abs_u"),
        ("Total variation of u [N]", "total_variation"),
    ):
        out.append((full, [float(getattr(r.metrics.input, key)) for r in runs], None))
    return out


def _fmt(v) -> str:
    if v is None:
        return "–"
    return "not settled" if isinstance(v, float) and math.isnan(v) else f"{v:.4g}"


def table_markdown(runs: list[Run], note: str) -> str:
    rows = table_rows(runs)
    head = "| specification | " + " | ".join(LABELS[r.name] for r in runs) + " | paper's BSMC |"
    lines = [head, "|---|" + "---:|" * (len(runs) + 1)]
    for full, vals, paper in rows:
        lines.append(f"| {full} | " + " | ".join(_fmt(v) for v in vals) + f" | {_fmt(paper)} |")
    return "\n".join(lines) + "\n\n" + note + "\n"


def table_csv(runs: list[Run]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["specification", *[r.name for r in runs], "paper_bsmc"])
    for full, vals, paper in table_rows(runs):
        w.writerow([full, *[repr(v) for v in vals], "" if paper is None else repr(paper)])
    return buf.getvalue()


def _figures(runs: list[Run], disturbance: tuple[float, float]) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.axes_grid1.inset_locator import inset_axes, mark_inset

    styles = {"bsmc_table1": "C0-", "bsmc_tuned": "C3-", "lqr": "C2--", "smc": "C1-"}
    # SMC's sign switching fills a band at 1 kHz: draw it thin and underneath.
    weight = {"smc": dict(lw=0.5, zorder=1)}
    t_on, t_off = disturbance
    T = float(runs[0].traj.t[-1])
    out = {}

    def save(fig, tight: bool = True) -> bytes:
        buf = io.BytesIO()
        if tight:
            fig.tight_layout()
        fig.savefig(buf, format="png", dpi=110, bbox_inches=None if tight else "tight")
        plt.close(fig)
        return buf.getvalue()

    def shade(ax):
        if t_on < T:
            ax.axvspan(t_on, min(t_off, T), color="0.9", zorder=0, label="0.3 cos t N")

    for fname, idx, ylabel, title in (
        ("fig2_cart_position.png", _P, "cart position p [m]", "Fig. 2: cart position"),
        ("fig3_rod_angle.png", _THETA, "rod angle θ [rad]", "Fig. 3: rod angle"),
    ):
        fig, ax = plt.subplots(figsize=(7.5, 3.8))
        shade(ax)
        for r in runs:
            ax.plot(r.traj.t, r.traj.x[:, idx], styles[r.name], lw=1.2, label=LABELS[r.name])
        ax.set_xlabel("time t [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(title + f" (θ0 = {float(runs[0].traj.x[0, _THETA]):g} rad)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        out[fname] = save(fig)

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    shade(ax)
    for r in runs:
        kw = weight.get(r.name, dict(lw=1.0, zorder=2))
        ax.plot(r.traj.t, r.traj.u, styles[r.name], label=LABELS[r.name], **kw)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("control input u [N]")
    inside = t_on + 0.05 <= T
    where = (
        f"the 50 ms after the disturbance starts at {t_on:g} s"
        if inside
        else f"the first 50 ms; the disturbance at {t_on:g} s lies past T = {T:g} s"
    )
    ax.set_title(f"Fig. 4: control input (inset: {where})", fontsize=10)
    # SMC's chattering band would hide the others: the axis follows the other controllers
    # (its band is drawn faint and clipped at the frame; the inset shows it whole).
    others = [np.asarray(r.traj.u) for r in runs if r.name != "smc"]
    if others and any(r.name == "smc" for r in runs):
        lo_, hi_ = (np.percentile(np.concatenate(others), q) for q in (0.1, 99.9))
        span = hi_ - lo_ + 1e-9
        ax.set_ylim(lo_ - 0.4 * span, hi_ + 0.4 * span)
        for line in ax.get_lines():
            if line.get_label() == LABELS["smc"]:
                line.set_alpha(0.35)
                line.set_label(LABELS["smc"] + " (chattering; clipped)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    # Zoom on a switching interval: 50 ms after the disturbance starts (or at the start).
    z0 = t_on if inside else 0.0
    z1 = min(z0 + 0.05, T)
    ins = inset_axes(ax, width="38%", height="38%", loc="upper right", borderpad=1.0)
    lo, hi = np.inf, -np.inf
    for r in runs:
        t = np.asarray(r.traj.t)
        sel = (t >= z0) & (t <= z1)
        u = np.asarray(r.traj.u)[sel]
        ins.plot(t[sel], u, styles[r.name], lw=0.8, marker="." if r.name == "smc" else None, ms=2)
        lo, hi = min(lo, u.min()), max(hi, u.max())
    pad = 0.1 * (hi - lo + 1e-9)
    ins.set_xlim(z0, z1)
    ins.set_ylim(lo - pad, hi + pad)
    ins.tick_params(labelsize=7)
    ins.set_xlabel("t [s]", fontsize=7)
    ins.set_ylabel("u [N]", fontsize=7)
    mark_inset(ax, ins, loc1=2, loc2=4, fc="none", ec="0.5")
    out["fig4_control_input.png"] = save(fig, tight=False)

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 7.0), sharex=True)
    for r in runs:
        if r.name.startswith("bsmc"):
            axes[0].plot(r.traj.t, r.traj.s[:, 1], styles[r.name], lw=1.0, label=LABELS[r.name])
            axes[1].plot(r.traj.t, r.traj.s[:, 3], styles[r.name], lw=1.0, label=LABELS[r.name])
        elif r.name == "smc":
            axes[2].plot(r.traj.t, r.traj.s[:, 0], styles[r.name], lw=1.0, label=LABELS[r.name])
    axes[0].set_ylabel("s2 [m/s]")
    axes[1].set_ylabel("s4 [rad/s]")
    axes[2].set_ylabel("SMC σ [rad/s]")
    axes[2].set_xlabel("time t [s]")
    axes[0].set_title("Fig. 5: sliding surfaces (LQR has none)")
    for a in axes:
        shade(a)
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8)
    out["fig5_sliding_surfaces.png"] = save(fig)
    return out


NOTE = (
    "Our columns: simulated with RK4 at the stated step, sampled mode, the paper's case "
    "(θ0 = 0.5 rad, 0.3 cos t N on [20, 30] s), transient window [0, 20) s, metrics by "
    "docs/model_and_law.md (bands 0.01 rad / 0.01 m). The paper's column is its Table 2 as "
    "printed (OCR). The paper does not state how it measures rise, peak and settling times or "
    "which band it uses, its printed cart undershoot is positive although an undershoot is "
    "signed, and its model has a sign typo (corrected here); the numbers are therefore not "
    "expected to agree closely (see docs/paper_fidelity.md). Chen & Huang's controller (the "
    "paper's comparison) is not available and is not reproduced."
)


def reproduce(
    outdir: str | os.PathLike,
    names=CONTROLLER_NAMES,
    tuned_spec=None,
    *,
    theta0: float = 0.5,
    T: float = 40.0,
    dt: float = 1e-3,
) -> dict[str, Path]:
    """Simulate, then write the four figures and ``table2.md`` / ``table2.csv`` into
    ``outdir`` (each atomically). Returns the written paths by file name."""
    outdir = Path(outdir)
    runs = run_all(names, tuned_spec, theta0=theta0, T=T, dt=dt)
    files = _figures(runs, (20.0, 30.0))
    note = NOTE.replace("at the stated step", f"at dt = {dt:g} s, T = {T:g} s")
    if T <= 20.0:
        note = note.replace(
            "0.3 cos t N on [20, 30] s)",
            f"the paper's 0.3 cos t N on [20, 30] s lies past T = {T:g} s and was not simulated)",
        )
    files["table2.md"] = table_markdown(runs, note).encode("utf-8")
    files["table2.csv"] = table_csv(runs).encode("utf-8")
    written = {}
    for name, data in files.items():
        atomic_write_bytes(outdir / name, data)
        written[name] = outdir / name
    return written


def add_parser(sub: Any, system_cls: Any) -> None:
    rep = sub.add_parser(
        "reproduce",
        formatter_class=common.HelpFormatter,
        epilog=common.examples(
            "bsmc reproduce --outdir paper/             # tunes first, then Figs 2-5, Table 2",
            "bsmc reproduce --gains gains.json --outdir paper/",
        ),
        help="the paper's test for BSMC (Table 1 and tuned gains), LQR and SMC: Figs 2-5, Table 2",
        description="Simulate the paper's test (cart-pendulum, theta0 = 0.5 rad, 0.3 cos t N on "
        "[20, 30] s) for each controller and write Figs 2-5 (PNG) and Table 2 (Markdown and CSV) "
        "into --outdir. Without --gains the tuned gains come from `bsmc tune` with its defaults "
        "(written to OUTDIR/tuned_gains.json).",
    )
    rep.add_argument(
        "--system",
        choices=["cart-pole"],
        default="cart-pole",
        help="the paper's system (cart-pole only)",
    )
    rep.add_argument("--outdir", required=True, metavar="DIR", help="folder for the outputs")
    rep.add_argument("--gains", metavar="FILE", help="tuned gains file (default: tune now)")
    rep.add_argument(
        "--controllers",
        default="bsmc_table1,bsmc_tuned,lqr,smc",
        help="comma-separated: bsmc_table1, bsmc_tuned, lqr, smc (all)",
    )
    rep.add_argument(
        "--theta0", type=common.finite("--theta0"), default=0.5, help="rod angle [rad]"
    )
    rep.add_argument("--T", type=common.finite("--T"), default=40.0, help="horizon [s] (40)")
    rep.add_argument("--dt", type=common.finite("--dt"), default=1e-3, help="RK4 step [s] (0.001)")


def check(args: Any, system_cls: Any) -> tuple:
    """Every check of the options and the gains file, without JAX: the controllers, the
    output folder and the checked gains file (``None`` unless ``bsmc_tuned`` is drawn)."""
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
    from ..sim.limits import num_steps

    try:
        num_steps(args.T, args.dt)
    except ValueError as e:
        raise BadInput(str(e)) from None
    if not abs(args.theta0) < 1.4:
        raise BadInput(f"--theta0 {args.theta0}: must satisfy |theta0| < 1.4 rad")
    checked = None
    if "bsmc_tuned" in names and args.gains:
        from ..io.gains_doc import GainsFileError, read_gains_document

        try:
            checked = read_gains_document(args.gains)
        except GainsFileError as e:
            raise BadInput(str(e)) from None
        if checked.system != "cart-pole":
            raise BadInput(f"gains file {args.gains} is for {checked.system}, not the cart-pole")
    return names, outdir, checked


def run(args: Any, system_cls: Any) -> int:
    names, outdir, checked = common.checked(args, check, system_cls)
    from ..io.gains_file import gains_file_of, load_gains_file

    spec = None if checked is None else gains_file_of(checked)
    common.warn_disturbance(20.0, 30.0, args.T, "the paper's 0.3 cos t N")  # input is valid
    outdir.mkdir(exist_ok=True)
    if "bsmc_tuned" in names and spec is None:
        from .main import main

        tuned = outdir / "tuned_gains.json"
        print(f"no --gains: tuning with the defaults of `bsmc tune`, writing {tuned}")
        rc = main(["tune", "--out", str(tuned)])
        if rc != 0:
            return rc
        spec = load_gains_file(tuned)
    import jax

    jax.config.update("jax_enable_x64", True)
    common.enable_compilation_cache()

    written = reproduce(outdir, names, spec, theta0=args.theta0, T=args.T, dt=args.dt)
    print((outdir / "table2.md").read_text())
    for p in written.values():
        print(f"wrote {p}")
    return 0
