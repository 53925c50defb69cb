"""What a newcomer meets: replays that replay, statistics without the diverged runs,
interrupts that keep their word, warnings for a disturbance the horizon never reaches."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bsmc_jax.cli import main

ENV = dict(os.environ, BSMC_CACHE_DIR="off", MPLBACKEND="Agg")


def _bsmc(args, cwd, **kw):
    return subprocess.run(
        [sys.executable, "-m", "bsmc_jax", *args],
        capture_output=True, text=True, env=ENV, cwd=cwd, timeout=600, **kw,
    )  # fmt: skip


@pytest.fixture(scope="module")
def batch_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    out, summary = str(d / "m.csv"), str(d / "s.json")
    args = ["batch", "--n", "6", "--T", "3", "--dt", "0.005", "--u-max", "20", "--seed", "3",
            "--mode", "sampled", "--out", out, "--summary", summary]  # fmt: skip
    assert main(args) == 0
    return d


@pytest.mark.slow
def test_a_replayed_row_has_the_rows_metrics(batch_dir, capsys, monkeypatch):
    d = batch_dir
    monkeypatch.chdir(d)
    settings = json.loads((d / "m.settings.json").read_text())
    assert settings["T"] == 3 and settings["dt"] == 0.005 and settings["u_max"] == 20
    assert settings["gains_file"]["schema"] == "bsmc-gains/2"
    rows = {r["id"]: r for r in csv.DictReader(open(d / "m.csv"))}
    capsys.readouterr()
    for i in ("4",):  # a row inside the batch: an id off by one would give another's metrics
        assert main(["simulate", "--replay", "m.csv", "--id", i, "--summary", f"r{i}.json"]) == 0
        printed = capsys.readouterr().out
        assert "as the batch m.csv ran" in printed and "|u| ≤ 20 N" in printed
        got = json.loads((d / f"r{i}.json").read_text())["metrics"]
        compared = 0
        for k, v in got.items():
            want = float(rows[i][k])
            if math.isnan(want):
                assert v is None, k
            else:
                assert v == pytest.approx(want, rel=1e-9, abs=1e-12), k
                compared += 1
        assert compared >= 12  # the rest are NaN in both (no disturbance window in 3 s)


@pytest.mark.slow
def test_a_replay_refuses_options_that_contradict_the_batch(batch_dir, capsys, monkeypatch):
    monkeypatch.chdir(batch_dir)
    for extra, msg in (
        (["--T", "5"], "--T 5.0 contradicts the replayed batch's T = 3.0"),
        (["--u-max", "30"], "--u-max 30.0 contradicts"),
        (["--gains", "g.json"], "drop --gains"),
    ):
        assert main(["simulate", "--replay", "m.csv", "--id", "1", *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err
    (batch_dir / "alone.csv").write_text((batch_dir / "m.csv").read_text())
    assert main(["simulate", "--replay", "alone.csv", "--id", "1"]) == 2
    assert "no alone.settings.json beside it" in capsys.readouterr().err


def test_statistics_leave_the_diverged_runs_out():
    import jax

    from bsmc_jax import (
        BSMC,
        CartPole,
        Limits,
        ScenarioRanges,
        metric_columns,
        sample_scenarios,
        simulate_batch,
        summarize,
    )

    jax.config.update("jax_enable_x64", True)
    sc = sample_scenarios(jax.random.key(0), 64, ScenarioRanges(CartPole, theta0=(-0.6, 0.6)))
    # A weak actuator: some rods fall over (diverge at |θ| = 1.4), the rest settle.
    res = simulate_batch(BSMC(), sc, T=4.0, dt=0.005, limits=Limits(u_max=6.0))
    div = np.asarray(res.diverged)
    assert 0 < div.sum() < div.size
    s = summarize(res, sc)
    assert s["n_not_diverged"] == int((~div).sum()) and s["n_diverged"] == int(div.sum())
    cols = metric_columns(res.metrics)
    energy = cols["input.energy"][~div]
    assert s["metrics"]["input.energy"]["mean"] == pytest.approx(float(np.mean(energy)))
    assert s["metrics"]["input.energy"]["count"] == energy.size
    peak = cols["pendulum.peak_abs"][~div]
    assert s["metrics"]["pendulum.peak_abs"]["max"] == pytest.approx(float(np.max(peak)))
    assert s["metrics"]["pendulum.peak_abs"]["max"] < 1.4  # not the divergence bound


@pytest.mark.slow
def test_interrupt_at_start_up_is_one_line_status_130_nothing_written(tmp_path):
    p = subprocess.Popen(
        [sys.executable, "-m", "bsmc_jax", "batch", "--n", "100", "--out", "m.csv"],
        cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(0.4)  # while importing JAX
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bsmc: interrupted"), err
    assert "nothing was written" in lines[0] or "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_while_jax_starts_is_held_to_the_end_of_that_block():
    """JAX's extension modules call Python while they initialise; an interrupt raised inside
    such a call aborted the process (status -6), so ``bsmc`` holds it until JAX is imported."""
    from bsmc_jax.cli import common

    previous, hook = signal.getsignal(signal.SIGINT), sys.unraisablehook
    reached = []
    try:
        common.catch_interrupts()
        with pytest.raises(KeyboardInterrupt):
            with common.deferred_interrupts():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)  # the handler runs here, and must not raise
                reached.append(common.interrupted())
        assert reached == [True]
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = hook
        common._interrupt.update(seen=False, defer=False)


@pytest.mark.slow
def test_interrupt_mid_batch_reports_only_what_finished(tmp_path):
    """Ctrl-C after a few chunks: the finished scenarios are written, the summary says the
    run was interrupted, every count refers to what finished, and the status is 130."""
    args = ["batch", "--n", "4096", "--chunk", "128", "--T", "3", "--dt", "0.005",
            "--out", "m.csv", "--summary", "s.json"]  # fmt: skip
    p = subprocess.Popen(
        [sys.executable, "-m", "bsmc_jax", *args], cwd=tmp_path,
        env=dict(ENV, BSMC_PROGRESS="1", BSMC_HOST_DEVICES="1"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    seen = ""
    t0 = time.time()
    while time.time() - t0 < 300:
        ch = p.stderr.read(1)
        seen += ch
        if "256/4096" in seen or "384/4096" in seen:
            break
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 130, (out, seen + err)
    s = json.loads((tmp_path / "s.json").read_text())
    rows = list(csv.DictReader(open(tmp_path / "m.csv")))
    assert s["interrupted"] is True and s["n"] == len(rows) == s["settings"]["n_done"]
    assert 0 < len(rows) < 4096 and s["settings"]["n"] == 4096
    assert len(rows) % 128 == 0  # whole chunks only, written atomically
    assert sum(s["status_counts"].values()) == len(rows)
    assert f"({s['n_success']}/{len(rows)})" in out
    assert f"{len(rows)} of 4096 scenarios finished" in out


def test_a_disturbance_past_the_horizon_is_warned_about(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--T", "0.5", "--dt", "0.005"]) == 0
    cap = capsys.readouterr()
    assert "warning: the disturbance acts on [20, 30] s, past the horizon T = 0.5 s" in cap.err
    assert "gains: the cart-pendulum's default gains" in cap.out
    assert "limits: no actuator limit" in cap.out
    assert main(["batch", "--n", "2", "--T", "0.5", "--dt", "0.005"]) == 0
    assert "none is simulated" in capsys.readouterr().err


def test_progress_without_a_terminal_is_whole_lines(tmp_path, capsys, monkeypatch):
    # (in this process: the captured stderr is no terminal; chunks of 2 scenarios, as the
    # batch of the test above compiled)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("BSMC_PROGRESS_EVERY", "0")
    monkeypatch.delenv("BSMC_PROGRESS", raising=False)
    assert main(["batch", "--n", "4", "--chunk", "2", "--T", "0.5", "--dt", "0.005"]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "scenarios," in ln]
    assert [ln.split("]")[1].split(",")[0].strip() for ln in lines] == [
        "2/4 scenarios",
        "4/4 scenarios",
    ]
    assert "\r" not in err
