"""Scheduled gains: the interpolant, K = 1 = constant gains, the frozen schedule, gradients
against finite differences, the gains file, and the tuner's methods and budget."""

from __future__ import annotations

import dataclasses
import json
import math
from types import SimpleNamespace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsmc_jax import (
    BSMC,
    Gains,
    GainsFile,
    Scenario,
    ScheduledGains,
    get_system,
    load_gains_file,
    save_gains_file,
    simulate,
)
from bsmc_jax.cli import main
from bsmc_jax.control.gains import hat_weights
from tuning.objective import Objective
from tuning.tuner import (
    CMAESMethod,
    TuneConfig,
    TuneError,
    Tuner,
    from_gains,
    refine,
    to_gains,
    tune,
    value_and_grad,
)

SYSTEMS = ("cart-pole", "crane", "tora")


def _random_states(system, n, rng):
    """States well inside the domain, scaled to each state's sampling range."""
    scale = []
    for name in system.state_names:
        lo, hi = system.ranges.get(f"{name}0", (-0.1, 0.1))
        scale.append(max(abs(lo), abs(hi)))
    return rng.uniform(-1, 1, (n, len(scale))) * np.array(scale)


def test_hat_weights_are_numpys_linear_interpolation():
    rng = np.random.default_rng(0)
    knots = np.sort(rng.uniform(0, 1, 6))
    values = rng.standard_normal(6)
    v = np.concatenate([rng.uniform(-0.2, 1.2, 200), knots])  # inside, outside, on knots
    got = np.array([hat_weights(jnp.asarray(x), jnp.asarray(knots)) @ values for x in v])
    np.testing.assert_allclose(got, np.interp(v, knots, values), rtol=0, atol=1e-14)


def test_the_schedules_gains_are_numpys_interpolation_with_derivatives_of_differences():
    """``ScheduledGains.at`` reads two rows (a gather) and carries its own derivative rule:
    values against ``np.interp``; derivatives in the table, the knots and the state against
    central differences, in reverse and in forward mode."""
    rng = np.random.default_rng(7)
    knots = np.sort(rng.uniform(0.0, 1.0, 5))
    eta, gamma = rng.uniform(1.0, 4.0, (5, 4)), rng.uniform(0.0, 0.05, (5, 4))

    def gains(k, e, g, v):
        at = ScheduledGains("theta", k, e, g).at(v)
        return jnp.concatenate([jnp.stack(at.eta), jnp.stack(at.gamma)])

    value = jax.jit(gains)
    rev_of = [jax.jit(jax.jacrev(gains, argnums=n)) for n in range(4)]
    fwd_of = [jax.jit(jax.jacfwd(gains, argnums=n)) for n in range(4)]
    # inside and outside the knots, both signs; not on a knot (the interpolant's kinks)
    vs = rng.choice([-1.0, 1.0], 16) * rng.uniform(-0.2, 1.2, 16)
    vs = vs[np.min(np.abs(np.abs(vs)[:, None] - knots), axis=1) > 1e-3]
    args = tuple(map(jnp.asarray, (knots, eta, gamma)))
    for v in vs:
        want = [np.interp(abs(v), knots, t[:, i]) for t in (eta, gamma) for i in range(4)]
        np.testing.assert_allclose(np.asarray(value(*args, v)), want, rtol=0, atol=1e-14)
        for n, arg in enumerate(args + (jnp.asarray(v),)):
            rev, fwd = rev_of[n](*args, v), fwd_of[n](*args, v)
            np.testing.assert_allclose(np.asarray(fwd), np.asarray(rev), rtol=0, atol=1e-13)
            flat = np.asarray(arg, np.float64).ravel()
            for j in range(flat.size):
                e = np.zeros(flat.size)
                e[j] = 1e-6
                moved = [list(args) + [jnp.asarray(v)] for _ in range(2)]
                moved[0][n] = jnp.asarray((flat + e).reshape(np.shape(arg)))
                moved[1][n] = jnp.asarray((flat - e).reshape(np.shape(arg)))
                fd = (np.asarray(value(*moved[0])) - np.asarray(value(*moved[1]))) / 2e-6
                col = np.asarray(rev).reshape(8, -1)[:, j]
                np.testing.assert_allclose(col, fd, rtol=1e-6, atol=1e-8, err_msg=f"{n} {j}")


@pytest.mark.parametrize("name", SYSTEMS)
def test_one_knot_is_the_constant_law_bit_for_bit(name):
    system = get_system(name)
    const = BSMC.for_system(system)
    sched = BSMC.for_system(
        system, gains=ScheduledGains.constant(const.gains, system.schedule_variable, [0.3])
    )
    for x in _random_states(system, 20, np.random.default_rng(1)):
        a, b = const(jnp.asarray(x), 0.0), sched(jnp.asarray(x), 0.0)
        for f in ("u", "s", "coeff"):
            np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))


@pytest.mark.parametrize("name", SYSTEMS)
def test_the_schedule_is_frozen_the_constant_law_at_the_interpolated_gains(name):
    """The documented choice: at each state the law is the constant-gain law with the gains
    read off the schedule there (no derivative of the gains enters the law)."""
    system = get_system(name)
    rng = np.random.default_rng(2)
    i = system.state_names.index(system.schedule_variable)
    knots = np.array([0.0, 0.4, 1.0]) * system.schedule_span
    eta = rng.uniform(1.5, 4.0, (3, 4))
    gamma = rng.uniform(0.0, 0.02, (3, 4))
    g = ScheduledGains(system.schedule_variable, knots, eta, gamma)
    sched = BSMC.for_system(system, gains=g)
    for x in _random_states(system, 30, rng):
        v = abs(x[i])
        at = Gains(
            eta=np.array([np.interp(v, knots, eta[:, j]) for j in range(4)]),
            gamma=np.array([np.interp(v, knots, gamma[:, j]) for j in range(4)]),
        )
        want = BSMC.for_system(system, gains=at)(jnp.asarray(x), 0.0)
        got = sched(jnp.asarray(x), 0.0)
        np.testing.assert_allclose(float(got.u), float(want.u), rtol=1e-12, atol=1e-12)


def test_scheduled_law_gradients_match_central_differences():
    system = get_system("cart-pole")
    knots = np.array([0.0, 0.2, 0.45, 0.7])
    rng = np.random.default_rng(3)
    eta0, gamma0 = rng.uniform(1.5, 4, (4, 4)), rng.uniform(0.002, 0.02, (4, 4))
    x = jnp.array([0.1, -0.05, 0.31, 0.2])  # |θ| between knots 1 and 2

    def u_of(eta, gamma, x):
        ctrl = BSMC.for_system(system, gains=ScheduledGains("theta", knots, eta, gamma))
        return ctrl(x, 0.0).u

    grads = jax.grad(u_of, argnums=(0, 1, 2))(jnp.asarray(eta0), jnp.asarray(gamma0), x)
    for k, (arg, g) in enumerate(zip((eta0, gamma0, np.asarray(x)), grads, strict=True)):
        flat = np.asarray(arg, np.float64).ravel()
        for j in range(flat.size):
            h = 1e-6 * max(1.0, abs(flat[j]))
            args = [np.asarray(eta0), np.asarray(gamma0), np.asarray(x)]
            plus, minus = flat.copy(), flat.copy()
            plus[j] += h
            minus[j] -= h
            args[k] = plus.reshape(np.shape(arg))
            up = float(u_of(*map(jnp.asarray, args)))
            args[k] = minus.reshape(np.shape(arg))
            down = float(u_of(*map(jnp.asarray, args)))
            fd = (up - down) / (2 * h)
            assert float(np.ravel(g)[j]) == pytest.approx(fd, rel=1e-5, abs=1e-6), (k, j)


TINY = TuneConfig(n_train=4, n_val=4, T=2.0, dt=0.01, steps=3, val_every=1, knots=3)


@pytest.mark.slow
def test_objective_gradient_in_both_modes_matches_central_differences():
    """The tuner's objective (with its total-variation and overshoot terms on) in the knot
    parameters: the reverse-mode gradient equals the forward-mode one and central
    differences."""
    cfg = dataclasses.replace(TINY, objective=Objective(w_tv=0.01, w_overshoot=0.5))
    train = Tuner(cfg).train
    z = jnp.asarray(from_gains(cfg.init_theta, cfg.bounds))
    z = z + 0.3 * jnp.asarray(np.random.default_rng(4).standard_normal(z.shape))
    rev = jax.jit(value_and_grad(cfg))
    (J, _), g = rev(z, train)
    (J_fwd, _), g_fwd = jax.jit(value_and_grad(dataclasses.replace(cfg, grad="fwd")))(z, train)
    assert float(J) == pytest.approx(float(J_fwd), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g_fwd), np.asarray(g), rtol=1e-8, atol=1e-12)
    g = np.asarray(g)
    f = lambda z_: rev(z_, train)[0][0]  # noqa: E731  (the differences reuse its program)
    assert np.count_nonzero(g) > 8  # more than one knot's gains move the cost
    for idx in [(0, 0), (1, 2), (2, 5), (1, 7), (0, 4)]:
        e = np.zeros(z.shape)
        e[idx] = 1e-5
        fd = (float(f(z + e)) - float(f(z - e))) / 2e-5
        assert g[idx] == pytest.approx(fd, rel=2e-4, abs=1e-7), idx


def test_scheduled_gains_file_round_trip_and_schema_1_still_loads(tmp_path):
    sys_ = get_system("crane")
    knots = np.array([0.0, 0.1, 0.35])
    g = ScheduledGains("phi", knots, np.full((3, 4), 2.0), np.full((3, 4), 0.01))
    save_gains_file(tmp_path / "g.json", GainsFile.for_system(sys_, gains=g))
    back = load_gains_file(tmp_path / "g.json")
    assert isinstance(back.gains, ScheduledGains) and back.gains.variable == "phi"
    np.testing.assert_array_equal(back.gains.knots, g.knots)
    np.testing.assert_array_equal(back.gains.eta, g.eta)
    np.testing.assert_array_equal(back.gains.gamma, g.gamma)
    v1 = {
        "schema": "bsmc-gains/1",
        "gains": {"eta": [1.0, 2.0, 3.0, 4.0], "gamma": [0.0, 0.01, 0.0, 0.01]},
        "controller": {"variant": "paper", "switching": "tanh", "epsilon": 0.01},
        "plant": GainsFile().to_json()["plant"],
    }
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    old = load_gains_file(tmp_path / "v1.json")
    assert isinstance(old.gains, Gains) and old.system == "cart-pole"


def _scheduled_doc():
    doc = GainsFile().to_json()
    doc["gains"] = {
        "variable": "theta",
        "knots": [0.0, 0.35, 0.7],
        "eta": [[2.0] * 4] * 3,
        "gamma": [[0.01] * 4] * 3,
    }
    return doc


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda g: g.update(knots=[0.0, 0.7, 0.35]), "knots must be increasing"),
        (lambda g: g.update(knots=[0.0, 0.35, 0.35]), "knots must be increasing"),
        (lambda g: g.update(knots=[-0.1, 0.35, 0.7]), "knots must be >= 0"),
        (lambda g: g["eta"].__setitem__(1, [2.0, -1.0, 2.0, 2.0]), "must be > 0"),
        (lambda g: g["gamma"].__setitem__(2, [0.0, 0.0, -0.1, 0.0]), "must be >= 0"),
        (lambda g: g["eta"].__setitem__(0, [2.0, 1e999, 2.0, 2.0]), "not finite"),
        (lambda g: g.update(eta=[[2.0] * 4] * 2), "one list of 4 numbers per knot"),
        (lambda g: g.update(variable="omega"), "variable must be one of"),
        (lambda g: g.pop("variable"), "missing field 'gains.variable'"),
    ],
)
def test_bad_schedule_files_are_one_line_status_2_nothing_written(
    mutate, message, tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    doc = _scheduled_doc()
    mutate(doc["gains"])
    (tmp_path / "g.json").write_text(json.dumps(doc).replace("Infinity", "1e999"))
    before = sorted(p.name for p in tmp_path.iterdir())
    for argv in (["simulate", "--gains", "g.json", "--T", "0.1"],
                 ["batch", "--gains", "g.json", "--n", "2", "--T", "0.1"]):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_bsmc_simulate_runs_a_scheduled_file(tmp_path, monkeypatch):
    """A schedule whose rows are all equal simulates as its constant gains, bit for bit (the
    law's identity above); one whose rows differ is read as a schedule and changes the run."""
    monkeypatch.chdir(tmp_path)
    const = Gains(eta=[3.0, 4.0, 5.0, 5.0], gamma=[0.01] * 4)
    knots = [0.0, 0.35, 0.7]
    flat = ScheduledGains.constant(const, "theta", knots)
    steep = ScheduledGains("theta", knots=knots, eta=[[3.0, 4, 5, 5], [4, 5, 6, 6], [6, 7, 8, 8]],
                           gamma=[[0.01] * 4] * 3)  # fmt: skip
    runs = {}
    for name, gains in (("const", const), ("flat", flat), ("steep", steep)):
        save_gains_file(tmp_path / f"{name}.json", GainsFile(gains=gains))
        argv = ["simulate", "--gains", f"{name}.json", "--T", "0.5", "--dt", "0.01",
                "--out", f"{name}.csv"]  # fmt: skip
        assert main(argv) == 0
        runs[name] = (tmp_path / f"{name}.csv").read_text()
    assert runs["flat"] == runs["const"]
    assert runs["steep"] != runs["const"]


class _Quadratic:
    """A stand-in for the tuner's batched objective with a known minimum ``z*``."""

    def __init__(self, cfg, z_star):
        self.cfg, self.z_star = cfg, z_star
        self.dtype = jnp.float64
        self.train = self.val = None

    def compile(self, *args):
        pass

    def place(self, x):
        return x

    def evaluate(self, z, scenarios):
        z = np.asarray(z)
        return np.sum((z - self.z_star) ** 2, axis=(1, 2)), None

    def train_batch(self, unit):
        return self.train


def test_cmaes_through_the_tuner_finds_a_known_optimum():
    pytest.importorskip("cmaes", reason="CMA-ES needs the cmaes extra")
    cfg = dataclasses.replace(TINY, knots=2, method="cmaes")
    z_star = np.random.default_rng(5).uniform(-1.5, 1.5, (2, 8))
    fake = _Quadratic(cfg, z_star)
    m = CMAESMethod(fake)
    for _ in range(300):
        m.advance(fake, 0.0)
    np.testing.assert_allclose(m.candidates()[0], z_star, atol=1e-3)


def test_a_kept_cmaes_candidate_does_not_move_with_the_search():
    """``cmaes`` updates its mean in place: a candidate kept as the best (as ``tune`` keeps
    the best validated one) must be a copy, or the gains returned drift to the final mean."""
    pytest.importorskip("cmaes", reason="CMA-ES needs the cmaes extra")
    cfg = dataclasses.replace(TINY, knots=2, method="cmaes")
    fake = _Quadratic(cfg, np.random.default_rng(6).uniform(-1.5, 1.5, (2, 8)))
    m = CMAESMethod(fake)
    kept = m.candidates()
    before = kept.copy()
    for _ in range(5):
        m.advance(fake, 0.0)
    np.testing.assert_array_equal(kept, before)
    assert not np.array_equal(m.candidates(), before)


def test_a_coarse_schedule_refined_to_the_tuners_knots_is_the_same_function():
    """The hybrid's CMA-ES phase on 4 knots is evaluated (and handed to the gradient) as the
    16-knot schedule ``refine`` makes: the same piecewise-linear gains at every |θ| as NumPy's
    interpolation of the 4 knots (the fine knots include the coarse ones); a 1-knot row is
    every knot alike, and the tuner's own knot count is left as it is."""
    cfg = TuneConfig.for_system("cart-pole", knots=16)
    rng = np.random.default_rng(11)
    z = rng.uniform(-2, 2, (3, 4, 8))
    fine = refine(z, cfg)
    assert fine.shape == (3, 16, 8)
    coarse_knots = np.linspace(0.0, cfg.knot_values[-1], 4)
    at = rng.uniform(0, 1.2 * cfg.knot_values[-1], 50)
    g_coarse = np.asarray(to_gains(jnp.asarray(z), cfg.bounds))
    g_fine = np.asarray(to_gains(jnp.asarray(fine), cfg.bounds))
    for p in range(3):
        for j in range(8):
            np.testing.assert_allclose(
                np.interp(at, cfg.knot_values, g_fine[p, :, j]),
                np.interp(at, coarse_knots, g_coarse[p, :, j]),
                rtol=1e-12,
            )
    np.testing.assert_array_equal(refine(z[:, :1], cfg), np.broadcast_to(z[:, :1], (3, 16, 8)))
    np.testing.assert_array_equal(refine(fine, cfg), fine)


def test_the_hybrid_on_coarse_knots_hands_its_mean_to_the_gradient_refined():
    pytest.importorskip("cmaes", reason="CMA-ES needs the cmaes extra")
    from tuning.tuner import HybridMethod

    cfg = dataclasses.replace(TINY, knots=3, method="hybrid", hybrid_knots=2)
    fake = _Quadratic(cfg, np.zeros((3, 8)))
    m = HybridMethod(fake)
    assert m.cmaes.shape == (2, 8)
    for _ in range(3):
        m.advance(fake, 0.1)  # the CMA-ES phase: populations evaluated on 3 knots
    mean = np.asarray(m.cmaes.es.mean).reshape(1, 2, 8)
    np.testing.assert_allclose(m.candidates(), refine(mean, cfg), rtol=1e-12)
    assert m.candidates().shape == (1, 3, 8)
    with pytest.raises(TuneError, match="CMA-ES knots must be an integer from 1 to the 3"):
        dataclasses.replace(cfg, hybrid_knots=4)
    with pytest.raises(TuneError, match="CMA-ES knots must be an integer from 1 to the 3"):
        HybridMethod(fake, cmaes_knots=4)  # the benchmark's own coarse knots, checked alike


def test_with_resample_each_cmaes_generation_draws_the_minibatch_of_its_count():
    """``--resample`` gives every CMA-ES generation fresh training scenarios, drawn as a
    gradient step at that step count draws them; without it, the fixed batch."""
    pytest.importorskip("cmaes", reason="CMA-ES needs the cmaes extra")
    from bsmc_jax import sample_scenarios

    # (the hybrid test's programs below: a population of 10 on 2 knots, as its CMA-ES phase)
    cfg = dataclasses.replace(
        TINY, T=1.0, knots=2, method="cmaes", resample=True, restarts=1, popsize=10
    )
    tuner = Tuner(cfg)
    seen, real = [], tuner.evaluate
    tuner.evaluate = lambda z, sc: (seen.append(np.asarray(sc.x0)), real(z, sc))[1]
    m = CMAESMethod(tuner)
    for _ in range(2):
        m.advance(tuner, 0.0)
    key = jax.random.key(cfg.seeds["minibatch"])
    for g, x0 in enumerate(seen):
        ref = sample_scenarios(jax.random.fold_in(key, g), cfg.n_train, cfg.ranges, jnp.float64)
        # jitted against eager: the same draws up to rounding (other draws differ by O(1))
        np.testing.assert_allclose(x0, np.asarray(ref.x0), rtol=1e-12, atol=1e-15)
    assert not np.array_equal(seen[0], seen[1])
    fixed = Tuner(dataclasses.replace(cfg, resample=False))
    assert fixed.train_batch(5) is fixed.train


class _Batch(NamedTuple):
    x0: np.ndarray


class _Spread(_Quadratic):
    """A stand-in tuner whose scenario ``i`` costs ``a_i·(1 + s)`` for candidate ``s`` (``a_i``
    the scenario's ``x0[i, 0]``), and whose scenario 0 diverges for candidate 0 alone; each
    unit draws fresh scenarios."""

    sharding = None

    def __init__(self, cfg):
        super().__init__(cfg, np.zeros((cfg.knots, 8)))
        self.seen = []

    def train_batch(self, unit):
        rng = np.random.default_rng(100 + unit)
        return _Batch(rng.uniform(0.0, 1.0, (self.cfg.n_train, 4)))

    def evaluate(self, z, scenarios):
        self.seen.append(np.asarray(scenarios.x0))
        a = np.asarray(scenarios.x0)[:, 0]
        cost = a[None, :] * (1.0 + np.arange(len(z)))[:, None]
        diverged = np.zeros_like(cost, bool)
        diverged[0, 0] = True
        return cost.mean(axis=1), SimpleNamespace(cost=cost, diverged=diverged)


def test_hard_keep_carries_the_scenarios_whose_costs_spread_most_into_the_next_generation():
    """``hard_keep = h``: each generation after the first evaluates ``n_train − h`` fresh
    scenarios and the ``h`` of the generation before on which the population's costs
    (divergence penalty included) had the largest standard deviation."""
    pytest.importorskip("cmaes", reason="CMA-ES needs the cmaes extra")
    cfg = dataclasses.replace(TINY, n_train=12, knots=2, method="cmaes", resample=True, hard_keep=3)
    fake = _Spread(cfg)
    m = CMAESMethod(fake)
    m.advance(fake, 0.0)
    m.advance(fake, 0.0)
    first, second = fake.seen
    fresh = fake.train_batch(1).x0
    np.testing.assert_array_equal(second[:9], fresh[:9])
    # By hand: the spread of a_i·(1 + s) over s is a_i·std(1..S); scenario 0 adds
    # w_div·std of one divergence among S candidates, far larger with w_div = 20.
    S = m.es.population_size
    spread = first[:, 0] * np.std(1.0 + np.arange(S))
    spread[0] = np.std(
        first[0, 0] * (1.0 + np.arange(S)) + cfg.objective.w_div * (np.arange(S) == 0)
    )
    expect = np.sort(np.argsort(-spread)[:3])
    assert 0 in expect
    np.testing.assert_array_equal(second[9:], first[expect])
    with pytest.raises(TuneError, match="hard_keep needs resample"):
        dataclasses.replace(cfg, resample=False)
    with pytest.raises(TuneError, match="hard_keep must be an integer in"):
        dataclasses.replace(cfg, hard_keep=12)


def test_the_hybrids_gradient_steps_draw_on_after_its_cmaes_generations():
    pytest.importorskip("cmaes", reason="CMA-ES needs the cmaes extra")
    from tuning.tuner import HybridMethod

    cfg = dataclasses.replace(TINY, T=1.0, knots=2, method="hybrid", resample=True, restarts=1)
    tuner = Tuner(cfg)
    m = HybridMethod(tuner)
    for progress in (0.0, 0.1, 0.2):  # three generations (the CMA-ES share is 1/3)
        m.advance(tuner, progress)
    assert m.grad is None and m.cmaes.generation == 3
    m.advance(tuner, 0.5)  # the first gradient step draws minibatch 3, then counts on
    assert int(m.grad.state.step) == 4


@pytest.mark.slow
def test_the_budget_is_respected_within_one_step():
    cfg = dataclasses.replace(TINY, budget=1.5, steps=10**9, val_every=2)
    res = tune(cfg)
    assert res.stopped == "budget"
    unit = np.diff([0.0, *res.history.time])
    assert res.tuning_s >= cfg.budget
    assert res.tuning_s <= cfg.budget + unit.max() + 1e-9
    assert res.compile_s > 0 and math.isfinite(res.best_val_cost)
    assert isinstance(res.gains, ScheduledGains) and res.gains.eta.shape == (3, 4)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["lbfgs", "cmaes"])  # hybrid: the tune CLI's default test
def test_every_method_runs_and_keeps_the_best_validated_gains(method):
    if method in ("cmaes", "hybrid"):
        pytest.importorskip("cmaes", reason="CMA-ES needs the cmaes extra")
    cfg = dataclasses.replace(TINY, method=method, steps=4)
    res = tune(cfg)
    assert res.steps_done == 4 and res.best_val_cost == min(res.history.val_cost)
    assert res.best_val_cost <= res.history.val_cost[0]


def test_a_schedule_with_equal_rows_is_the_constant_law_bit_for_bit():
    """A schedule at its starting point (the same gains at every knot) is exactly the
    constant law, so the tuner's start scores the same whatever K."""
    for name in SYSTEMS:
        system = get_system(name)
        const = BSMC.for_system(system)
        span = system.schedule_span
        g = ScheduledGains.constant(const.gains, system.schedule_variable, np.linspace(0, span, 16))
        sched = BSMC.for_system(system, gains=g)
        for x in _random_states(system, 20, np.random.default_rng(6)):
            np.testing.assert_array_equal(
                np.asarray(sched(jnp.asarray(x), 0.0).u), np.asarray(const(jnp.asarray(x), 0.0).u)
            )


def test_constant_schedules_simulate_as_the_constant_law():
    """A scheduled controller simulates like a constant one (jit sees a pytree), one knot
    bit for bit (equal knots give the constant law bit for bit: the test above). (One
    system: the loop is every system's.)"""
    system = get_system("cart-pole")
    scenario = Scenario.default_for(system)
    ref = simulate(BSMC.for_system(system, gains=Gains()), scenario, T=0.5)
    one = ScheduledGains.constant(Gains(), "theta", [0.3])
    traj = simulate(BSMC.for_system(system, gains=one), scenario, T=0.5)
    np.testing.assert_array_equal(np.asarray(traj.x), np.asarray(ref.x))
    np.testing.assert_array_equal(np.asarray(traj.u), np.asarray(ref.u))


@pytest.mark.slow
def test_a_warm_start_tunes_on_the_short_horizon_for_its_share_only():
    # (TINY's programs on the full horizon: compiled once for the tests above)
    cfg = dataclasses.replace(TINY, warm_T=1.0, warm_fraction=0.5, steps=4)
    tuner, warm = Tuner(cfg), Tuner(dataclasses.replace(cfg, T=1.0, warm_T=None))
    seen = []
    for t in (tuner, warm):
        step = t.step

        def spy(state, train, lr=None, _t=t, _step=step):
            seen.append(_t is warm)
            return _step(state, train, lr)

        t.step = spy
    res = tune(cfg, tuner=tuner, warm_tuner=warm)
    assert seen == [True, True, False, False]  # half the steps short, the rest full length
    assert res.steps_done == 4
    with pytest.raises(Exception, match="at least 30 %"):
        dataclasses.replace(cfg, warm_fraction=0.8)
