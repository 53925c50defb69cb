"""`bsmc simulate` and `bsmc batch` as a user runs them: subprocesses, their files, their exit
status (most bad input is checked in this process, on the same code path)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from bsmc_jax import BSMC, GainsFile, paper_scenario, save_gains_file, simulate, trajectory_metrics

SHORT = ["--T", "2", "--dt", "0.01"]


def _env(tmp):
    return dict(os.environ, BSMC_CACHE_DIR=str(tmp / "jax-cache"), MPLBACKEND="Agg")


def _run(args, tmp, **kw):
    return subprocess.run(
        [sys.executable, "-m", "bsmc_jax", *args],
        capture_output=True,
        text=True,
        env=_env(tmp),
        cwd=tmp,
        timeout=300,
        **kw,
    )


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def good_run(tmp):
    out = _run(
        ["simulate", *SHORT, "--out", "traj.csv", "--plot", "fig.png", "--decimate", "2"], tmp
    )
    return out


def test_simulate_writes_csv_plot_and_table(good_run, tmp):
    assert good_run.returncode == 0, good_run.stderr
    lines = (tmp / "traj.csv").read_text().splitlines()
    assert lines[0] == "t,p,p_dot,theta,theta_dot,u,s1,s2,s3,s4"
    data = np.loadtxt(tmp / "traj.csv", delimiter=",", skiprows=1)
    assert data.shape == (101, 10)  # 201 samples, every 2nd kept
    ref = simulate(BSMC(), paper_scenario(0.5), T=2.0, dt=0.01)
    np.testing.assert_allclose(data[:, 1:5], np.asarray(ref.x)[::2], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(data[:, 5], np.asarray(ref.u)[::2], rtol=1e-8, atol=1e-10)
    assert (tmp / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp / "fig.png").stat().st_size > 20_000
    # The printed settling times are the library's metrics of the same run.
    m = trajectory_metrics(ref, paper_scenario(0.5))
    row = next(r for r in good_run.stdout.splitlines() if r.startswith("Settling time"))
    printed = [float(v) if v != "—" else np.nan for v in row.split()[-2:]]
    np.testing.assert_allclose(
        printed, [m["pendulum"].settling_time, m["cart"].settling_time], rtol=1e-3
    )
    assert not [f for f in os.listdir(tmp) if f.endswith(".tmp")]


def test_gains_file_is_used_and_options_override_it(tmp):
    path = tmp / "g.json"
    save_gains_file(path, GainsFile(variant="exact", switching="sat", epsilon=0.05))
    out = _run(
        [
            "simulate",
            *SHORT,
            "--gains",
            "g.json",
            "--switching",
            "tanh",
            "--dtype",
            "float32",
            "--disturbance",
            "none",
            "--theta0",
            "-0.3",
        ],
        tmp,
    )
    assert out.returncode == 0, out.stderr
    title = out.stdout.splitlines()[0]
    assert "exact" in title and "tanh" in title and "0.05" in title and "-0.3" in title
    assert "float32" in out.stdout


BAD = [
    (["--theta0", "1.6"], "theta0"),
    (["--theta0", "nan"], "finite"),
    (["--p0", "inf"], "finite"),
    (["--dt", "0"], "dt must be > 0"),
    (["--dt", "5"], "larger than the horizon"),
    (["--T", "0"], "T must be > 0"),
    (["--T", "abc"], "must be a number"),
    (["--epsilon", "0"], "epsilon"),
    (["--mode", "fast"], "invalid choice"),
    (["--switching", "relay"], "invalid choice"),
    (["--disturbance", "big"], "invalid choice"),
    (["--gains", "missing.json"], "cannot read"),
    (["--gains", "bad.json"], "gains.eta"),
    (["--gains", "garbage.json"], "invalid JSON"),
    (["--out", "nodir/x.csv"], "does not exist"),
    (["--out", "x.txt"], ".csv"),
    (["--decimate", "0"], "decimate"),
    (["--u-max", "-3"], "u-max"),
    (["--frobnicate"], "unrecognized"),
    (["--replay", "missing.csv", "--id", "1"], "cannot read"),
    (["--replay", "bad.json", "--id", "1"], "no 'id' column"),
    (["--id", "3"], "--replay and --id go together"),
]


def _bad_files(tmp):
    doc = GainsFile().to_json()
    doc["gains"]["eta"] = [1.0, 2.0]
    (tmp / "bad.json").write_text(json.dumps(doc))
    (tmp / "garbage.json").write_text("{oops")
    (tmp / "r_minmax.json").write_text(json.dumps({"theta0": [0.5, 0.1]}))
    (tmp / "r_noise.json").write_text(json.dumps({"noise_theta": [-0.01, 0.0]}))
    (tmp / "r_pi.json").write_text(json.dumps({"theta0": [-1.6, 0.0]}))
    (tmp / "r_key.json").write_text(json.dumps({"theta_zero": [0, 0.1]}))


def _check_refused(rc, stderr, message, out_file):
    assert "Traceback" not in stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("bsmc: error:") and message in lines[0], lines[0]
    assert rc == 2
    assert not out_file.exists()


@pytest.mark.parametrize("i", range(len(BAD)), ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_exits_2_with_one_line(tmp, i, capsys, monkeypatch):
    # In this process (the command's code path is the same); as a process: the test below.
    from bsmc_jax.cli import main

    _bad_files(tmp)
    monkeypatch.chdir(tmp)
    args, message = BAD[i]
    out = f"out{i}.csv"
    extra = [] if "--out" in args else ["--out", out]
    rc = main(["simulate", *SHORT, *args, *extra])
    _check_refused(rc, capsys.readouterr().err, message, tmp / out)


def test_bad_input_as_a_process_is_one_line_and_status_2(tmp):
    """What a shell sees: the status and one line on stderr, for a refused option and a
    refused file of each command, the processes run side by side."""
    _bad_files(tmp)
    cases = [("simulate", ["--dt", "0"], "dt must be > 0"),
             ("simulate", ["--gains", "garbage.json"], "invalid JSON"),
             ("batch", ["--n", "0"], "--n"),
             ("batch", ["--ranges", "r_pi.json"], "π/2")]  # fmt: skip
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "bsmc_jax", cmd, *SHORT, *args, "--out", f"p{i}.csv"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(tmp),
            cwd=tmp,
        )  # fmt: skip
        for i, (cmd, args, _) in enumerate(cases)
    ]
    for i, p in enumerate(procs):
        _, err = p.communicate(timeout=300)
        _check_refused(p.returncode, err, cases[i][2], tmp / f"p{i}.csv")


@pytest.fixture(scope="module")
def batch_run(tmp):
    return _run(
        [
            "batch",
            "--n",
            "12",
            "--T",
            "6",
            "--dt",
            "0.02",
            "--chunk",
            "6",  # a multiple of one and of two host devices (chunks round up to that)
            "--out",
            "m.csv",
            "--summary",
            "s.json",
            "--plot",
            "h.png",
            "--seed",
            "3",
        ],
        tmp,
    )


def test_batch_writes_rows_summary_and_histograms(batch_run, tmp):
    assert batch_run.returncode == 0, batch_run.stderr
    import csv

    rows = list(csv.DictReader((tmp / "m.csv").open()))
    assert len(rows) == 12 and rows[0]["id"] == "0"
    for col in (
        "theta0",
        "amplitude",
        "M_scale",
        "pendulum.settling_time",
        "input.energy",
        "diverged",
        "success",
    ):
        assert col in rows[0]
    summary = json.loads((tmp / "s.json").read_text())
    assert summary["n"] == 12 and 0.0 <= summary["success_rate"] <= 1.0
    n_success = sum(float(r["success"]) == 1.0 for r in rows)
    assert summary["n_success"] == n_success
    assert (tmp / "h.png").read_bytes()[:4] == b"\x89PNG"
    assert "scenario-steps/s" in batch_run.stdout


BAD_BATCH = [
    (["--n", "0"], "--n"),
    (["--chunk", "0"], "--chunk"),
    (["--ranges", "r_minmax.json"], "low 0.5 > high 0.1"),
    (["--ranges", "r_noise.json"], "noise_theta"),
    (["--ranges", "r_pi.json"], "π/2"),
    (["--ranges", "r_key.json"], "unknown range 'theta_zero'"),
    (["--ranges", "nope.json"], "cannot read"),
    (["--summary", "s.txt"], ".json"),
    (["--dt", "0"], "dt must be > 0"),
]


@pytest.mark.parametrize("i", range(len(BAD_BATCH)), ids=[" ".join(a) for a, _ in BAD_BATCH])
def test_bad_batch_input_exits_2(tmp, i, capsys, monkeypatch):
    from bsmc_jax.cli import main

    _bad_files(tmp)
    monkeypatch.chdir(tmp)
    args, message = BAD_BATCH[i]
    rc = main(["batch", "--T", "2", "--dt", "0.02", *args, "--out", f"bad{i}.csv"])
    _check_refused(rc, capsys.readouterr().err, message, tmp / f"bad{i}.csv")
