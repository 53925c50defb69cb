"""`bsmc tune`'s defaults per system: what the command line turns into a configuration
(checked without JAX, as `bsmc` does before it imports it)."""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest

from bsmc_jax.cli.main import _system_from_argv, build_parser
from bsmc_jax.systems.catalog import INFOS
from tuning import cli as tune_cli
from tuning.config import TuneConfig
from tuning.defaults import SCHEDULED_LR, SCHEDULED_SMOOTH, TUNE

HAVE_CMAES = importlib.util.find_spec("cmaes") is not None


def configured(*argv: str) -> TuneConfig:
    argv = ["tune", *argv]
    S = _system_from_argv(argv)
    args = build_parser(S).parse_args(argv)
    args._argv = argv
    return tune_cli.check(args, S).cfg


@pytest.mark.parametrize("name", sorted(INFOS))
def test_a_systems_own_defaults_are_valid_settings_of_the_tuner(name):
    own = INFOS[name].tune_defaults
    fields = {f.name for f in dataclasses.fields(TuneConfig)}
    assert set(own) <= fields, set(own) - fields
    cfg = TuneConfig.for_system(name, knots=16, **own)  # raises if any is out of range
    assert all(getattr(cfg, k) == v for k, v in own.items())


def test_the_crane_tunes_with_its_own_defaults():
    cfg = configured("--system", "crane")
    assert cfg.variable == "p" and cfg.knot_values[-1] == 1.5 and cfg.knots == 16
    assert (cfg.budget, cfg.sigma0, cfg.hybrid_knots, cfg.hybrid_split) == (300.0, 0.3, 4, 0.85)
    assert (cfg.n_train, cfg.resample, cfg.lr, cfg.smooth, cfg.revert) == (64, True, 0.03, 0, 2)
    assert cfg.method == ("hybrid" if HAVE_CMAES else "gradient")
    assert (cfg.hard_keep, cfg.popsize) == ((8 if HAVE_CMAES else 0), 24)
    assert (cfg.warm_T, cfg.warm_fraction) == (6.0, 0.5)


def test_options_given_override_the_cranes_defaults():
    cfg = configured("--system", "crane", "--steps", "10")  # a step count, not the budget
    assert cfg.budget is None and cfg.steps == 10
    cfg = configured("--system", "crane", "--steps", "10", "--budget", "20")
    assert cfg.budget == 20.0 and cfg.steps == 10
    cfg = configured("--system", "crane", "--knots", "1")  # its 4 CMA-ES knots become 1
    assert cfg.knots == 1 and cfg.hybrid_knots == 1
    cfg = configured("--system", "crane", "--no-resample", "--sigma0", "0.5", "--lr", "0.1")
    assert (cfg.resample, cfg.sigma0, cfg.lr, cfg.hard_keep) == (False, 0.5, 0.1, 0)
    assert configured("--system", "crane", "--train", "16").hard_keep == (4 if HAVE_CMAES else 0)
    assert configured("--system", "crane", "--method", "gradient").hard_keep == 0
    assert configured("--system", "crane", "--popsize", "10").popsize == 10
    cfg = configured("--system", "crane", "--method", "gradient", "--checkpoint", "ck")
    assert cfg.budget is None and cfg.steps == TUNE.steps
    assert configured("--system", "crane", "--warm-start", "0").warm_T is None
    assert configured("--system", "crane", "--warm-start", "3").warm_T == 3.0
    # Its 6 s warm start gives way to a horizon or a step it does not fit ...
    assert configured("--system", "crane", "--T", "5").warm_T is None
    assert configured("--system", "crane", "--dt", "0.007", "--T", "7").warm_T is None
    # ... while a warm start given that does not fit is refused (tests/test_tune_cli.py).


@pytest.mark.parametrize("system", ["cart-pole", "tora"])
def test_systems_without_own_defaults_keep_the_commands(system):
    cfg = configured("--system", system)
    assert cfg.budget is None and cfg.steps == TUNE.steps
    assert (cfg.sigma0, cfg.hybrid_knots, cfg.resample, cfg.n_train) == (0.5, 1, False, 32)
    assert (cfg.popsize, cfg.hard_keep, cfg.warm_T) == (None, 0, None)
    assert (cfg.lr, cfg.smooth) == (SCHEDULED_LR, SCHEDULED_SMOOTH)
    assert configured("--system", system, "--knots", "1").lr == TUNE.lr


def test_the_first_line_names_both_horizons_of_a_warm_start():
    assert tune_cli.horizon_text(configured("--T", "3")) == "T = 3 s"
    text = tune_cli.horizon_text(configured("--T", "3", "--warm-start", "1"))
    assert text == "T = 3 s (1 s for the first 50% of the run)"
