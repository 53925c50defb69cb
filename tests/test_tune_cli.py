"""`bsmc tune` as a user runs it: its gains file, its plot, its bad-input handling."""

from __future__ import annotations

import json

import pytest

from bsmc_jax.cli import main

pytestmark = pytest.mark.slow  # CLI subprocesses and tuning runs

TINY = [
    "--train",
    "3",
    "--val",
    "3",
    "--steps",
    "2",
    "--T",
    "3",
    "--dt",
    "0.01",
    "--val-every",
    "1",
]


def test_tune_writes_a_gains_file_whose_metrics_bsmc_batch_reproduces(tmp_path, capsys):
    """The default method on a schedule; constant gains through the CLI:
    ``tests/test_systems_cli.py::test_batch_and_tune_round_trip[crane]``. (In this process:
    ``bsmc batch`` below then runs the program that computed the file's metrics.)"""
    d = tmp_path
    # (CMA-ES on all three knots: its candidates then score in the same program as the
    # gradient phase's and the start's)
    # (the first line's horizon with a warm start: tests/test_tune_defaults.py)
    args = [*TINY, "--knots", "3", "--hybrid-knots", "3", "--out", str(d / "g.json"),
            "--plot", str(d / "curve.png"), "--seed", "5"]  # fmt: skip
    assert main(["tune", *args]) == 0
    res = capsys.readouterr()
    first = res.out.splitlines()[0]
    assert "scenarios, T = 3 s, dt = 0.01 s" in first, first
    doc = json.loads((d / "g.json").read_text())
    assert doc["schema"] == "bsmc-gains/2" and doc["system"] == "cart-pole"
    assert set(doc["metrics"]) == {"initial", "train", "validation"}
    assert set(doc["metrics"]["initial"]) == {"train", "validation"}
    prov = doc["provenance"]
    for key in ("created", "bsmc_jax", "jax", "seed", "steps", "command", "scenarios"):
        assert key in prov
    sc = prov["scenarios"]
    assert sc["validation"] == {"seed": 6, "n": 3} and sc["train"] == {"seed": 5, "n": 3}
    assert doc["controller"]["u_max"] == 30.0
    g = doc["gains"]
    assert g["variable"] == "theta" and g["knots"] == pytest.approx([0.0, 0.35, 0.7])
    assert len(g["eta"]) == len(g["gamma"]) == 3 and prov["knots"] == 3
    assert "tuned schedule (|theta| [rad]" in res.out
    # the default method, and why it is the default
    assert "method: hybrid" in res.out and "the default" in res.out
    assert "validation batch" in res.out and "initial" in res.out
    # Never worse than the start on validation: a run that did not beat it writes the start.
    m = doc["metrics"]
    assert m["validation"]["objective"] <= m["initial"]["validation"]["objective"]
    if prov["kept_initial_gains"]:
        assert "wrote the initial gains" in res.out
        assert prov["initial_gains"]["eta"] == doc["gains"]["eta"]
    assert (d / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Re-simulate the written gains on the recorded validation scenarios with bsmc batch.
    (d / "ranges.json").write_text(json.dumps(sc["ranges"]))
    rc = main(
        [
            "batch",
            "--gains",
            str(d / "g.json"),
            "--n",
            "3",
            "--seed",
            "6",
            "--ranges",
            str(d / "ranges.json"),
            "--T",
            "3",
            "--dt",
            "0.01",
            "--summary",
            str(d / "s.json"),
        ]
    )
    assert rc == 0
    s = json.loads((d / "s.json").read_text())
    v = doc["metrics"]["validation"]
    assert s["success_rate"] == v["success_rate"]
    for mine, theirs in (
        ("settling_time_theta_mean", ("pendulum.settling_time", "mean")),
        ("settling_time_p_p95", ("cart.settling_time", "p95")),
        ("energy_mean", ("input.energy", "mean")),
        ("total_variation_mean", ("input.total_variation", "mean")),
        ("max_abs_u_max", ("input.max_abs_u", "max")),
    ):
        ref = s["metrics"][theirs[0]][theirs[1]]
        if v[mine] is None:
            assert ref is None
        else:
            assert v[mine] == pytest.approx(ref, rel=1e-9), mine


@pytest.mark.parametrize(
    "args, message",
    [
        (["--steps", "0"], "--steps must be > 0"),
        (["--optimizer", "bogus"], "unknown optimizer 'bogus'"),
        (["--objective", "energy=-1"], "w_energy must be >= 0"),
        (["--objective", "speed=1"], "unknown entry 'speed=1'"),
        (["--eta-bounds", "5", "1"], "lower 5.0 must be < upper 1.0"),
        (["--eta-bounds", "3", "10"], "initial gain eta1 = 2.45 is outside the bounds"),
        (["--init", "missing.json"], "--init: gains file missing.json"),
        (["--resume"], "--resume needs --checkpoint DIR"),
        (["--aggregate", "cvar:x"], "alpha is not a number"),
        (["--aggregate", "cvar:1.5"], "alpha must be in [0, 1)"),
        (["--lr", "0"], "lr must be a finite number > 0"),
        (["--T", "1.005"], "whole number of steps"),
        (["--out", "g.txt"], "must end in .json"),
        (["--knots", "0"], "--knots: must be >= 1, got 0"),
        (["--knots", "1.5"], "--knots: must be an integer, got '1.5'"),
        (["--budget", "0"], "--budget must be > 0 seconds"),
        (["--budget", "-3"], "--budget must be > 0 seconds"),
        (["--method", "annealing"], "invalid choice: 'annealing'"),
        (["--warm-start", "20"], "warm-start horizon must be > 0 and shorter than T"),
        (["--method", "cmaes", "--restarts", "2"], "restarts apply to the gradient methods"),
        (["--budget", "5", "--checkpoint", "ck"], "--checkpoint works with --method gradient"),
        (["--revert", "-1"], "--revert: must be >= 0, got -1"),
        (["--method", "cmaes", "--revert", "2"], "--revert works with the gradient, lbfgs and"),
        (["--hybrid-split", "1"], "the hybrid's CMA-ES share must be in (0, 1), got 1.0"),
        (["--hybrid-split", "0"], "the hybrid's CMA-ES share must be in (0, 1), got 0.0"),
        (["--hybrid-split", "nan"], "--hybrid-split"),
        (["--hybrid-knots", "0"], "--hybrid-knots: must be >= 1, got 0"),
        (["--sigma0", "0"], "--sigma0 must be > 0, got 0"),
        (["--knots", "4", "--hybrid-knots", "5"], "CMA-ES knots must be an integer from 1 to"),
    ],
)
def test_bad_input_is_one_line_and_status_2(args, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "gains.json").write_text("previous")
    assert main(["tune", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("bsmc: error:"), err
    assert message in err, err
    assert (tmp_path / "gains.json").read_text() == "previous"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gains.json"]


def test_a_method_whose_extra_is_missing_names_the_extra(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "cmaes" else real(name, *a)
    )
    monkeypatch.chdir(tmp_path)
    for method in ("cmaes", "hybrid"):
        assert main(["tune", "--method", method]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "pip install 'bsmc_jax[cmaes]'" in err, err
    assert list(tmp_path.iterdir()) == []


def test_resume_from_a_checkpoint_of_other_settings_is_refused(tmp_path, capsys, monkeypatch):
    from tuning.tuner import History, TuneConfig, Tuner, save_checkpoint

    monkeypatch.chdir(tmp_path)
    cfg = TuneConfig(steps=3)
    tu = Tuner(cfg)
    best = {"cost": 1.0, "z": [0.0] * 8, "step": 0, "since": 0}
    save_checkpoint(tmp_path / "ck", cfg, tu.init_state(), best, History([], [], [], [], [], []))
    assert main(["tune", "--steps", "4", "--checkpoint", "ck", "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "made with other settings" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "gains.json").exists()
