"""`bsmc simulate/batch/tune --system crane|tora`: short horizons, the files they write, the
gains-file round trip through the CLI, and bad input naming the problem with status 2."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from bsmc_jax import BSMC, SYSTEMS, Scenario, load_gains_file, simulate
from bsmc_jax.cli import main

SHORT = ["--T", "2", "--dt", "0.01"]
HEADERS = {
    "cart-pole": "t,p,p_dot,theta,theta_dot,u,s1,s2,s3,s4",
    "crane": "t,p,p_dot,phi,phi_dot,u,s1,s2,s3,s4",
    "tora": "t,x,x_dot,theta,theta_dot,u,s1,s2,s3,s4",
}


@pytest.mark.parametrize("name", ["crane", "tora"])
def test_simulate_writes_the_systems_columns(tmp_path, capsys, name):
    out = tmp_path / "traj.csv"
    rc = main(["simulate", "--system", name, *SHORT, "--out", str(out), "--plot",
               str(tmp_path / "f.png")])  # fmt: skip
    assert rc == 0
    lines = out.read_text().splitlines()
    assert lines[0] == HEADERS[name]
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    system = SYSTEMS[name]()
    ref = simulate(BSMC.for_system(system), Scenario.default_for(system), T=2.0, dt=0.01)
    np.testing.assert_allclose(data[:, 1:5], np.asarray(ref.x), rtol=1e-8, atol=1e-10)
    text = capsys.readouterr().out
    first = system.outputs[0]
    assert f"{first.name.capitalize()}" in text and "Settling time [s]" in text
    assert (tmp_path / "f.png").stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.parametrize("name, knots", [("crane", 1), ("tora", 2)])
def test_batch_and_tune_round_trip(tmp_path, capsys, name, knots):
    """`bsmc tune --system NAME` writes a schema-2 file for NAME, of constant gains for one
    knot and of a schedule for more; `bsmc batch --gains` on the recorded validation
    scenarios reproduces its recorded validation metrics. (As many training as validation
    scenarios: the run's evaluations and metrics of both then share compiled programs.)"""
    g, png = tmp_path / "g.json", tmp_path / "curve.png"
    rc = main(["tune", "--system", name, "--T", "1", "--dt", "0.01", "--steps", "1",
               "--train", "3", "--val", "3", "--knots", str(knots), "--method", "gradient",
               "--out", str(g), "--plot", str(png)])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert f"method: gradient (adam, lr {0.03 if knots == 1 else 0.1:g}" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(g.read_text())
    assert doc["schema"] == "bsmc-gains/2" and doc["system"] == name
    if knots == 1:  # constant gains: four numbers each, no schedule
        assert set(doc["gains"]) == {"eta", "gamma"} and len(doc["gains"]["eta"]) == 4
        assert "constant gains" in text
    else:
        assert doc["gains"]["variable"] == SYSTEMS[name].schedule_variable
        assert len(doc["gains"]["eta"]) == knots
    spec = load_gains_file(g)
    assert spec.system == name
    val = doc["metrics"]["validation"]
    out, summary = tmp_path / "m.csv", tmp_path / "s.json"
    rc = main(["batch", "--system", name, "--gains", str(g), "--n", "3", "--seed", "1", "--T",
               "1", "--dt", "0.01", "--out", str(out), "--summary", str(summary)])  # fmt: skip
    assert rc == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 3
    system = SYSTEMS[name]
    for s in system.state_names:
        assert f"{s}0" in rows[0]
    for e in system.errors:
        assert e.name in rows[0]
    for o in system.outputs:
        assert f"{o.name}.settling_time" in rows[0]
    s = json.loads(summary.read_text())
    assert s["success_rate"] == pytest.approx(val["success_rate"], abs=1e-12)
    o0 = system.outputs[0]
    key = f"settling_time_{system.state_names[o0.state]}_mean"
    got = s["metrics"][f"{o0.name}.settling_time"]["mean"]
    if val[key] is None:
        assert got is None
    else:
        assert got == pytest.approx(val[key], rel=1e-9)
    capsys.readouterr()


@pytest.mark.parametrize(
    "args, match",
    [
        (["simulate", "--system", "boat"], "unknown system 'boat'"),
        (["simulate", "--system", "cran"], "did you mean 'crane'"),
        (
            ["simulate", "--system", "crane", "--theta0", "0.2"],
            "--theta0 is not an initial state of crane",
        ),
        (["simulate", "--system", "tora", "--p0", "0.2"], "--p0 is not an initial state of tora"),
        (["simulate", "--system", "crane", "--phi0", "1.6"], "--phi0 1.6 rad is outside"),
        (
            ["simulate", "--system", "crane", "--phi0", "1.45"],
            "beyond the divergence threshold --phi-max",
        ),
        (["simulate", "--system", "crane", "--phi-max", "2.0"], "--phi-max must be inside"),
        (["batch", "--system", "tora", "--theta-max", "1"], "--theta-max is not a bounded state"),
        (["simulate", "--thetaa0", "0.2"], "did you mean --theta0"),
    ],
)
def test_bad_system_input_is_one_line_status_2(tmp_path, capsys, args, match):
    import re

    assert main([*args, *SHORT, "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err
    assert not (tmp_path / "x.csv").exists()


def test_gains_file_for_another_system_is_refused(tmp_path, capsys):
    from bsmc_jax import GainsFile, Tora, save_gains_file

    g = tmp_path / "tora.json"
    save_gains_file(g, GainsFile.for_system(Tora()))
    assert main(["simulate", "--system", "crane", "--gains", str(g), *SHORT]) == 2
    err = capsys.readouterr().err
    assert "is for the tora system, not crane (add --system tora)" in err
    assert main(["simulate", "--gains", str(g), *SHORT]) == 2  # the default is cart-pole
    assert main(["tune", "--system", "crane", "--init", str(g), "--steps", "1"]) == 2


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_help_lists_the_systems_states(capsys, name):
    with pytest.raises(SystemExit):
        main(["simulate", "--system", name, "--help"])
    text = capsys.readouterr().out
    for s in SYSTEMS[name].state_names:
        assert "--" + s.replace("_", "-") + "0" in text
