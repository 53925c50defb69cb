"""The command line answers at once: ``--help``, ``--version`` and option errors need no
JAX; every ``--help`` ends with examples that parse; a mistyped option gets a suggestion."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time

import pytest

from bsmc_jax.cli.main import _system_from_argv, build_parser, main


def _bsmc(*args: str) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", "bsmc_jax", *args],
        capture_output=True,
        text=True,
        env=dict(os.environ, BSMC_CACHE_DIR="off"),
        timeout=120,
    )
    return res, time.perf_counter() - t0


def _run_without_jax(code: str) -> None:
    """Run ``code`` in a fresh interpreter; its own assertions (JAX absent, ...) must hold."""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_help_version_and_option_errors_do_not_import_jax():
    code = (
        "import sys\n"
        "from bsmc_jax.cli.main import main\n"
        "for argv in (['--help'], ['tune', '--help'], ['batch', '--system', 'tora', '--help'],"
        " ['--version']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "for argv in (['simulate', '--thetaa0', '1'], ['tune', '--knots', '0']):\n"
        "    assert main(argv) == 2\n"
        "assert 'jax' not in sys.modules, 'jax was imported'\n"
        "assert 'optax' not in sys.modules and 'matplotlib' not in sys.modules\n"
    )
    _run_without_jax(code)


def test_errors_in_input_files_and_settings_are_found_without_jax(tmp_path):
    # Every error that needs no computation is answered before JAX is imported: bad gains,
    # ranges and replay files, a file for another system, impossible tuning settings.
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "bsmc-gains/2", "system": "cart-pole"}')
    ranges = tmp_path / "ranges.json"
    ranges.write_text('{"theta0": [0.2, 0.1]}')
    rows = tmp_path / "rows.csv"
    rows.write_text("a,b\n1,2\n")
    crane = os.path.join(os.path.dirname(__file__), "..", "docs", "crane_gains.json")
    cases = [
        (["simulate", "--gains", str(bad)], "missing field 'gains'"),
        (["batch", "--gains", str(tmp_path / "none.json")], "cannot read"),
        (["batch", "--ranges", str(ranges)], "low 0.2 > high 0.1"),
        (["simulate", "--gains", crane], "is for the crane system"),
        (["simulate", "--replay", str(rows), "--id", "1"], "no 'id' column"),
        (["reproduce", "--outdir", str(tmp_path), "--gains", str(bad)], "missing field"),
        (["tune", "--init", str(bad)], "--init: gains file"),
        (["tune", "--warm-start", "50"], "warm-start horizon"),
        (["tune", "--method", "cmaes", "--popsize", "1"], "popsize"),
        (["tune", "--hard-keep", "32", "--resample"], "--hard-keep must be in [0, --train = 32)"),
        (["tune", "--hard-keep", "4"], "--hard-keep needs --resample"),
        (
            ["tune", "--method", "gradient", "--resample", "--hard-keep", "4"],
            "not --method gradient",
        ),
        (["simulate", "--T", "1", "--dt", "0.3"], "not a whole number of steps"),
        (["simulate", "--theta0", "2"], "outside the controller's domain"),
    ]
    code = (
        "import sys, io, contextlib, json\n"
        "from bsmc_jax.cli.main import main\n"
        f"cases = {json.dumps(cases)}\n"
        "for argv, words in cases:\n"
        "    err = io.StringIO()\n"
        "    with contextlib.redirect_stderr(err):\n"
        "        rc = main(argv)\n"
        "    assert rc == 2 and words in err.getvalue(), (argv, rc, err.getvalue())\n"
        "    assert len(err.getvalue().splitlines()) == 1, err.getvalue()\n"
        "assert 'jax' not in sys.modules, 'jax was imported'\n"
    )
    _run_without_jax(code)


def test_help_answers_within_a_second_or_so():
    # One warm-up (file-system caches), then the figure; the bound is generous for a shared
    # machine: the README quotes the measured time.
    _bsmc("--help")
    times = []
    for _ in range(3):
        res, t = _bsmc("--help")
        assert res.returncode == 0 and "COMMAND" in res.stdout
        times.append(t)
    assert min(times) < 2.0, times


def test_version():
    res, _ = _bsmc("--version")
    assert res.returncode == 0 and res.stdout.startswith("bsmc ")


def _examples():
    parser = build_parser()
    for name, sub in parser.parse_args([])._commands.items():
        lines = (sub.epilog or "").splitlines()
        assert lines and lines[0] == "examples:", f"bsmc {name} --help has no examples"
        for line in lines[1:]:
            yield name, shlex.split(line.split("#")[0])[1:]


@pytest.mark.parametrize("name, argv", list(_examples()))
def test_every_help_example_parses(name, argv):
    assert argv[0] == name
    build_parser(_system_from_argv(argv)).parse_args(argv)


@pytest.mark.parametrize(
    "argv, hint",
    [
        (["simulate", "--thetaa0", "1"], "did you mean --theta0?"),
        (["batch", "--summery", "s.json"], "did you mean --summary?"),
        (["tune", "--knts", "4"], "did you mean --knots?"),
        (["simulate", "--system", "cran"], "did you mean 'crane'?"),
        (["tune", "--method", "cmaess"], "did you mean 'cmaes'?"),
        (["batch", "--mode", "sampeld"], "did you mean 'sampled'?"),
    ],
)
def test_a_mistyped_option_or_choice_suggests_the_closest(argv, hint, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and hint in err, err
