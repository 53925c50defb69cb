"""The command line answers at once: ``--help``, ``--version`` and option errors need no
JAX; every ``--help`` ends with examples that parse; a mistyped option gets a suggestion."""

from __future__ import annotations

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
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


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
