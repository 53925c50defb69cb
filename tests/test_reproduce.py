"""`bsmc reproduce` (issue 5): every figure and the table, values equal to the metrics."""

from __future__ import annotations

import csv
import math

import pytest

from bsmc_jax import (
    BSMC,
    LQR,
    SMC,
    GainsFile,
    ScheduledGains,
    paper_scenario,
    save_gains_file,
    simulate,
    trajectory_metrics,
)
from bsmc_jax.cli import main
from bsmc_jax.cli.reproduce import FIGURES

pytestmark = pytest.mark.slow  # CLI subprocesses and tuning runs

SHORT = ["--T", "3", "--dt", "0.01"]


#: The tuned controller's file holds a schedule on |θ| (a constant file is its one-knot case).
TUNED = ScheduledGains(
    "theta",
    knots=[0.0, 0.35, 0.7],
    eta=[[3.0, 4.0, 5.0, 5.0], [3.5, 4.0, 5.0, 5.5], [4.0, 4.5, 5.0, 6.0]],
    gamma=[[0.01] * 4, [0.012] * 4, [0.015] * 4],
)


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    d = tmp_path_factory.mktemp("rep")
    gains = GainsFile(gains=TUNED, u_max=30.0)
    save_gains_file(d / "tuned.json", gains)
    rc = main(["reproduce", "--outdir", str(d / "out"), "--gains", str(d / "tuned.json"), *SHORT])
    return d / "out", rc


def test_reproduce_writes_every_figure_and_the_table(reproduced):
    out, rc = reproduced
    assert rc == 0
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name
    md = (out / "table2.md").read_text()
    assert "paper's BSMC" in md and "Settling time" in md and "LQR" in md


def test_table_values_equal_the_metrics_of_the_same_runs(reproduced):
    out, _ = reproduced
    rows = {r["specification"]: r for r in csv.DictReader((out / "table2.csv").open())}
    scen = paper_scenario(0.5)
    tuned = BSMC(gains=TUNED)
    for name, ctrl, u_max in (
        ("bsmc_table1", BSMC(), math.inf),
        ("bsmc_tuned", tuned, 30.0),
        ("lqr", LQR(), math.inf),
        ("smc", SMC(), math.inf),
    ):
        m = trajectory_metrics(simulate(ctrl, scen, T=3.0, dt=0.01, u_max=u_max), scen)
        for spec, value in (
            ("Settling time [s] (pendulum θ [rad])", m["pendulum"].settling_time),
            ("Peak overshoot (cart p [m])", m["cart"].overshoot),
            ("Rise time [s] (cart p [m])", m["cart"].rise_time),
            ("Energy Σu²dt [N²·s]", m.input.energy),
            ("Total variation of u [N]", m.input.total_variation),
        ):
            got = float(rows[spec][name])
            if math.isnan(float(value)):
                assert math.isnan(got)
            else:
                assert got == pytest.approx(float(value), rel=1e-12), (name, spec)
    assert float(rows["Settling time [s] (cart p [m])"]["paper_bsmc"]) == 0.564


@pytest.mark.parametrize(
    "args, message",
    [
        (["--controllers", "bsmc_table1,pid"], "unknown controller 'pid'"),
        (["--gains", "missing.json"], "gains file missing.json"),
        (["--gains", "bad.json"], "invalid JSON"),
        (["--outdir", "nowhere/deeper"], "folder nowhere does not exist"),
        (["--outdir", "afile"], "not a folder"),
    ],
)
def test_bad_input_is_one_line_and_status_2(args, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "afile").write_text("x")
    base = ["reproduce", "--outdir", "out", *SHORT]
    argv = base + args if "--outdir" not in args else ["reproduce", *SHORT, *args]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("bsmc: error:"), err
    assert message in err, err
    assert not (tmp_path / "out").exists()


def test_unwritable_outdir_is_refused(tmp_path, capsys, monkeypatch):
    # The suite may run as root, for whom permission bits are not enforced; the check the
    # CLI makes is os.access, so make it report the folder as read-only.
    import os

    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(ro) else real(p, mode))
    assert main(["reproduce", "--outdir", str(ro / "out"), *SHORT]) == 2
    err = capsys.readouterr().err.strip()
    assert "not writable" in err and len(err.splitlines()) == 1
    assert not (ro / "out").exists()
