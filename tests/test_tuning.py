"""The tuner: surrogate, one compiled step, resume, revert, sharding (gradients in both modes
against finite differences: tests/test_schedule.py)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsmc_jax import BSMC, paper_scenario, signal_metrics, simulate
from tuning.objective import Objective, soft_settling_time
from tuning.tuner import (
    Bounds,
    GradientMethod,
    TuneConfig,
    TuneError,
    Tuner,
    from_gains,
    to_gains,
    tune,
)

ROOT = Path(__file__).resolve().parent.parent

# A small but complete configuration: 4 + 4 scenarios, 4 s at 10 ms.
TINY = TuneConfig(n_train=4, n_val=4, T=4.0, dt=0.01, steps=4, val_every=2, lr=0.05, restarts=2)


def test_surrogate_tends_to_the_hard_settling_time():
    traj = simulate(BSMC(), paper_scenario(0.5, disturbance="none"), T=8.0, dt=1e-3)
    t, x = traj.t[:-1], traj.x[:-1]
    for idx in (0, 2):  # cart, pendulum
        hard = float(signal_metrics(t, x[:, idx]).settling_time)  # independent implementation
        errors = []
        for tau in (1.0, 0.1, 0.01, 0.001):
            soft, hard_scan = soft_settling_time(t, x[:, idx], 1e-3, 0.01, tau, tau / 10)
            assert float(hard_scan) == pytest.approx(hard, abs=1e-12)
            errors.append(abs(float(soft) - hard))
        assert errors[-1] < 2e-3, errors
        assert errors[-1] <= errors[0] + 1e-12


def test_surrogate_with_reentries_tends_to_the_last_exit():
    # Leaves the band at 1 s, re-enters, leaves again until 3 s: settling 3 s (+ one step).
    dt = 1e-3
    t = jnp.arange(0.0, 6.0, dt)
    e = jnp.where(t < 1.0, 1.0, jnp.where(t < 2.0, 0.001, jnp.where(t < 3.0, 0.5, 0.0)))
    hard = float(signal_metrics(t, e).settling_time)
    assert hard == pytest.approx(3.0, abs=2 * dt)
    errs = [
        abs(float(soft_settling_time(t, e, dt, 0.01, tau, 0.05)[0]) - hard)
        for tau in (1.0, 0.1, 0.01)
    ]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3, errs


def test_reparameterisation_round_trip_and_bounds():
    b = Bounds(low=(0.1,) * 4 + (0.0,) * 4, high=(25.0,) * 4 + (0.5,) * 4)
    theta = np.array([2.45, 2.41, 2.40, 2.24, 0.006, 0.006, 0.3, 0.006])
    np.testing.assert_allclose(
        np.asarray(to_gains(jnp.asarray(from_gains(theta, b)), b)), theta, rtol=1e-12
    )
    g = np.asarray(to_gains(jnp.array([-40.0, 40.0] * 4), b))
    assert np.all(g >= np.array(b.low)) and np.all(g <= np.array(b.high))
    # The gains keep the parameters' precision (float64 bounds must not promote float32).
    z32 = jnp.asarray(from_gains(theta, b), jnp.float32)
    assert to_gains(z32, b).dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(to_gains(z32, b)), theta, rtol=1e-5)


@pytest.fixture(scope="module")
def tiny_tuner():
    return Tuner(TINY)


@pytest.mark.slow
def test_step_compiles_once_and_lowers_the_training_cost(tiny_tuner):
    res = tune(TINY, tuner=tiny_tuner)
    # steps 2..4 reused the compiled step (traced here, or by an earlier tuner of the same
    # programs in this process)
    assert tiny_tuner.traces <= 1
    assert sum(key[0] == "step" for key in tiny_tuner._compiled) == 1
    assert res.steps_done == 4 and res.stopped == "finished"
    assert res.history.train_cost[-1] < res.history.train_cost[0]
    assert res.best_val_cost == min(res.history.val_cost)
    lo, hi = np.array(TINY.bounds.low), np.array(TINY.bounds.high)
    theta = np.concatenate([res.gains.eta, res.gains.gamma])
    assert np.all((theta > lo) & (theta < hi))


@pytest.mark.slow
def test_tuner_sharded_over_two_devices_equals_one(tiny_tuner):
    """The same run with its scenarios sharded over two host devices (a subprocess, as the
    device count is fixed when JAX starts) and on this process's one device (the programs
    the tests above compiled)."""
    code = textwrap.dedent(
        """
        import json, jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        import sys; sys.path.insert(0, "tests")
        from test_tuning import TINY
        import tuning.tuner as tt
        assert len(jax.devices()) == 2, jax.devices()
        t = tt.Tuner(TINY)
        assert t.sharding is not None and len(t.train.x0.sharding.device_set) == 2
        r = tt.tune(TINY, tuner=t)
        print(json.dumps({"train": r.history.train_cost, "val": r.history.val_cost,
                          "eta": np.asarray(r.gains.eta).tolist()}))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    sharded = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(jax.devices()) == 1
    single = tune(TINY, tuner=tiny_tuner)
    np.testing.assert_allclose(sharded["train"], single.history.train_cost, rtol=1e-12)
    np.testing.assert_allclose(sharded["val"], single.history.val_cost, rtol=1e-12)
    np.testing.assert_allclose(sharded["eta"], single.gains.eta, rtol=1e-10)


def test_resume_after_interrupt_equals_uninterrupted_run(tiny_tuner, tmp_path):
    full = tune(TINY, tuner=tiny_tuner)

    def stop_at_3(step, J, v):
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tune(TINY, tuner=tiny_tuner, checkpoint=tmp_path, checkpoint_every=100, on_step=stop_at_3)
    resumed = tune(TINY, tuner=tiny_tuner, checkpoint=tmp_path, resume=True)
    np.testing.assert_array_equal(resumed.gains.eta, full.gains.eta)
    np.testing.assert_array_equal(resumed.gains.gamma, full.gains.gamma)
    # Everything but the wall-clock times, which no two runs share.
    assert resumed.history._replace(time=None) == full.history._replace(time=None)
    assert len(resumed.history.time) == len(full.history.time)
    other = dataclasses.replace(TINY, lr=0.01)
    with pytest.raises(TuneError, match="other settings"):
        tune(other, tuner=Tuner(other), checkpoint=tmp_path, resume=True)


def test_revert_goes_back_to_the_best_gains_and_a_resumed_run_repeats_it(tmp_path, monkeypatch):
    # A rate high enough that validations stop improving; --revert 1 then restarts from the
    # best gains after every validation without a new best, halving the rate each time.
    cfg = dataclasses.replace(TINY, lr=3.0, steps=6, val_every=1, revert=1, restarts=1)
    tuner = Tuner(cfg)
    seen = []
    restart = GradientMethod.restart_from

    def spy(self, tuner_, z, lr_factor=0.5):
        restart(self, tuner_, z, lr_factor)
        step = int(self.state.step)
        seen.append((step, np.asarray(z).copy(), np.asarray(self.state.z[0]).copy(), self.lr_scale))

    monkeypatch.setattr(GradientMethod, "restart_from", spy)
    full = tune(cfg, tuner=tuner)
    assert seen, "no validation without a new best: the test needs a higher rate"
    for k, (_, best_z, z, scale) in enumerate(seen):
        np.testing.assert_allclose(z, best_z, rtol=0, atol=1e-12)  # back to the best gains
        assert scale == 0.5 ** (k + 1)
    steps_full = [k for k, *_ in seen]
    assert any(k >= 3 for k in steps_full)  # so that the resumed run below has one to repeat

    def stop_at_3(step, J, v):
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tune(cfg, tuner=tuner, checkpoint=tmp_path, checkpoint_every=1, on_step=stop_at_3)
    seen.clear()
    resumed = tune(cfg, tuner=tuner, checkpoint=tmp_path, resume=True)
    # The interrupt kept step 2, the last one finished: the reverts from step 3 on repeat.
    assert [k for k, *_ in seen] == [k for k in steps_full if k >= 3]
    for a, b in zip(resumed.history._replace(time=[]), full.history._replace(time=[]), strict=True):
        np.testing.assert_array_equal(np.asarray(a, float), np.asarray(b, float))  # NaN = NaN
    np.testing.assert_array_equal(resumed.gains.eta, full.gains.eta)
    np.testing.assert_array_equal(resumed.gains.gamma, full.gains.gamma)


@pytest.mark.slow
def test_the_hybrid_reverts_in_its_gradient_phase_only(monkeypatch):
    pytest.importorskip("cmaes", reason="the hybrid method needs the cmaes extra")
    cfg = dataclasses.replace(
        TINY, method="hybrid", lr=3.0, steps=9, val_every=1, revert=1, restarts=1
    )
    unit, seen = [0], []
    restart = GradientMethod.restart_from

    def spy(self, tuner_, z, lr_factor=0.5):
        restart(self, tuner_, z, lr_factor)
        seen.append((unit[0], self.lr_scale))

    monkeypatch.setattr(GradientMethod, "restart_from", spy)
    res = tune(cfg, on_step=lambda k, J, v: unit.__setitem__(0, k + 1))
    assert res.steps_done == 9
    assert seen, "no validation without a new best in the gradient phase: raise the rate"
    assert all(k > cfg.hybrid_split * cfg.steps for k, _ in seen)  # not in CMA-ES's
    assert [scale for _, scale in seen] == [0.5 ** (j + 1) for j in range(len(seen))]


def test_revert_needs_a_gradient_method():
    with pytest.raises(TuneError, match="--revert works with the gradient, lbfgs and hybrid"):
        TuneConfig(method="cmaes", revert=2)
    with pytest.raises(TuneError, match="revert must be an integer >= 0"):
        TuneConfig(revert=-1)


def test_non_finite_objective_stops_and_keeps_the_best_gains(tiny_tuner):
    # The closed loop guards divergence, so a NaN objective needs an injected fault: the
    # compiled step's result at step 2 is replaced by a NaN cost flagged as non-finite.
    step = tiny_tuner.step

    def faulty(state, train, lr=None):
        new, J, finite = step(state, train, lr)
        bad = int(new.step) == 2
        return new, jnp.where(bad, jnp.nan, J), finite & (not bad)

    tiny_tuner.step = faulty
    try:
        res = tune(TINY, tuner=tiny_tuner)
    finally:
        tiny_tuner.step = step
    assert res.stopped == "non-finite objective"
    assert res.steps_done == 2 and math.isnan(res.history.train_cost[-1])
    assert res.best_step == 0 and res.best_val_cost == res.history.val_cost[0]
    z0 = tiny_tuner.init_state().z  # the starts; the best of them on validation is kept
    k = int(np.argmin(np.asarray(tiny_tuner.evaluate(z0, tiny_tuner.val)[0])))
    np.testing.assert_allclose(
        np.concatenate([res.gains.eta, res.gains.gamma]),
        np.asarray(to_gains(z0[k, 0], TINY.bounds)),
        rtol=1e-12,
    )


def test_restarts_keep_the_best_start_on_validation(tiny_tuner):
    state = tiny_tuner.init_state()
    assert state.z.shape == (2, 1, 8)  # two starts of one knot (constant gains)
    assert not np.allclose(state.z[0], state.z[1])
    res = tune(TINY, tuner=tiny_tuner)
    J, _ = tiny_tuner.evaluate(state.z, tiny_tuner.val)
    assert res.best_val_cost <= float(np.min(np.asarray(J))) + 1e-12
    assert tiny_tuner.traces <= 1


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: Bounds(low=(5.0,) * 4 + (1e-4,) * 4, high=(1.0,) * 4 + (0.5,) * 4),
            "lower 5.0 must be < upper 1.0",
        ),
        (
            lambda: dataclasses.replace(TINY, bounds=Bounds(low=(3.0,) * 4 + (1e-4,) * 4)),
            "outside the bounds",
        ),
        (lambda: dataclasses.replace(TINY, optimizer="nope"), "unknown optimizer"),
        (lambda: dataclasses.replace(TINY, steps=0), "steps must be a positive integer"),
        (lambda: dataclasses.replace(TINY, grad="sideways"), "unknown gradient mode"),
        (lambda: dataclasses.replace(TINY, T=1.005), "whole number of steps"),
    ],
)
def test_bad_settings_name_the_problem(make, match):
    with pytest.raises(TuneError, match=match):
        make()


def test_objective_rejects_negative_weights_and_unknown_aggregation():
    with pytest.raises(ValueError, match="w_energy must be >= 0"):
        Objective(w_energy=-1.0)
    with pytest.raises(ValueError, match="unknown aggregate"):
        Objective(aggregate="median")
    assert math.isfinite(Objective(aggregate="cvar", alpha=0.5).alpha)


def test_tuners_differing_only_in_the_loops_settings_share_their_programs():
    """A second tuner whose settings differ only where no program reads them (steps,
    method, budget, ...) reuses the first one's compiled programs: the same executable, and
    so the same numbers; one that differs in a setting the programs read compiles its own."""
    from tuning.tuner import _PROGRAMS, NOT_IN_PROGRAMS, program_settings

    cfg = dataclasses.replace(TINY, lr=3.0, restarts=1)  # the revert tests' programs
    first = Tuner(cfg)
    J1, _ = first.evaluate(first.init_state().z, first.val)
    n = len(_PROGRAMS)
    other = dataclasses.replace(cfg, steps=7, method="lbfgs", val_every=3, budget=5.0)
    assert program_settings(other) == program_settings(cfg)
    second = Tuner(other)
    J2, _ = second.evaluate(second.init_state().z, second.val)
    assert len(_PROGRAMS) == n and second.compile_s == 0.0
    np.testing.assert_array_equal(np.asarray(J1), np.asarray(J2))
    # a setting the programs read: another key, so another program
    assert program_settings(dataclasses.replace(cfg, epsilon=0.02)) != program_settings(cfg)
    # every setting left out is one of the configuration's, and T is not among them
    names = {f.name for f in dataclasses.fields(TuneConfig)}
    assert set(NOT_IN_PROGRAMS) <= names and "T" not in NOT_IN_PROGRAMS
