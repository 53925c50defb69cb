"""The computed-once reverse step (bsmc_jax.sim.reverse): the same values as the plain function,
shared chains compiled once, and the same gradient as `jax.checkpoint` — on toy functions and on
the tuner's objective of every system."""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsmc_jax import fastmath as fm
from bsmc_jax.sim.reverse import once_step, shared_once
from tuning.tuner import TuneConfig, Tuner, _local_parts


def _chain(x):
    """A long chain of cheap operations (a polynomial), then read by several expensive ones."""
    y = x
    for k in range(12):
        y = y * x + (0.1 + 0.01 * k)
    return y


def _toy(x, w):
    y = _chain(x)
    inner = jax.checkpoint(lambda a: fm.sin(a) * a + jnp.where(a > 0, a, -a))
    z = jax.jit(lambda a, b: inner(a) * b)(y, w)
    return jnp.tanh(y) + jnp.exp(-jnp.abs(y)) * w, jnp.log1p(jnp.abs(y)) / (1 + z * z), y


def test_shared_once_changes_no_value():
    x = jnp.array([0.3, -1.7, 2.5, 0.0, -0.0, jnp.inf, -jnp.inf, jnp.nan, 1e-300, 7.0])
    w = jnp.linspace(-2.0, 2.0, x.size)
    want = jax.jit(_toy)(x, w)
    for min_chain in (1, 4, 12):
        got = jax.jit(shared_once(_toy, min_chain))(x, w)
        for g, e in zip(got, want, strict=True):
            g, e = np.asarray(g), np.asarray(e)
            assert np.array_equal(g, e, equal_nan=True), (min_chain, g, e)
            assert np.array_equal(np.signbit(g), np.signbit(e))


def test_only_small_values_are_computed_once():
    """A shared chain's value is kept through a reduction when it has at most ``MAX_SIZE``
    elements; a longer vector is left to XLA (marking a schedule's 16 weights made the
    tuner's gradient 1.45x slower at 128 scenarios per device)."""
    from bsmc_jax.sim import reverse

    def shared(a):
        y = _chain(a)  # read by two operations
        return jnp.tanh(y) + y * y

    def reductions(shape):
        jaxpr = jax.make_jaxpr(shared_once(shared, 4))(jnp.full(shape, 0.3))
        return str(jaxpr).count("reduce[")

    assert reductions(()) == 1 and reductions((reverse.MAX_SIZE,)) == 1
    assert reductions((reverse.MAX_SIZE + 1,)) == 0


def _reverse_loop_multiplications(hlo: str) -> int:
    """Multiplications in the largest while-loop body of a compiled module (the reverse scan),
    its fused kernels included."""
    comps = dict(re.findall(r"\n%?([\w.\-]+) [^\n]*\{\n(.*?)\n\}", hlo, re.S))

    def count(name: str) -> int:
        text = comps[name]
        called = re.findall(r"calls=%?([\w.\-]+)", text)
        return len(re.findall(r" multiply\(", text)) + sum(count(c) for c in called)

    return max(count(b) for b in re.findall(r"body=%?([\w.\-]+)", hlo))


def test_shared_chains_are_compiled_once_in_the_reverse_step():
    # Several kernels of the tuner's reverse step read the same values of the re-run step and
    # XLA copies their chains into each of them, unless they are computed once. Counted here:
    # 4 576 multiplications with jax.checkpoint, 1 781 computed once, and 3 311 with the same
    # step but nothing computed once (MIN_CHAIN set past any chain), which fails.
    counts = {
        reverse: _reverse_loop_multiplications(
            _compiled_gradient("cart-pole", reverse)[0].as_text()
        )
        for reverse in ("checkpoint", "once")
    }
    assert counts["once"] <= 0.7 * counts["checkpoint"], counts


def test_once_step_gradient_equals_checkpoint():
    def loss(p, step_fn):
        def body(state, i):
            x, count = state
            t = i * 0.01
            x = x + 0.01 * (jnp.tanh(p[0] * _chain(x)) - p[1] * x * jnp.cos(t)) / (1 + x * x)
            return (x, count + 1), None

        (x, count), _ = jax.lax.scan(step_fn(body), (jnp.linspace(-1, 1, 8), 0), jnp.arange(200))
        return jnp.sum(x**2) + count * 0.0

    p = jnp.array([0.7, 1.3])
    want_v, want_g = jax.value_and_grad(loss)(p, jax.checkpoint)
    got_v, got_g = jax.jit(jax.value_and_grad(loss), static_argnums=1)(p, once_step)
    np.testing.assert_allclose(got_v, want_v, rtol=1e-14)
    np.testing.assert_allclose(got_g, want_g, rtol=1e-12)


def test_once_step_under_vmap_keeps_each_scenarios_cotangents():
    """Under ``vmap`` the reverse step transposes the batched step: each scenario's gradient
    stays its own (``vmap`` of ``grad``), the batch's sum is the gradient of the sum, and a
    batch of parameters (the tuner's starts) around a batch of scenarios gets its own —
    each as ``jax.checkpoint`` gives it. Per scenario: a batched float (``w``) and integer
    (``k``) closed over, an integer in the carry; the parameters ``p`` shared."""

    def loss(p, x0, w, k, step_fn):
        def body(state, i):
            x, count = state
            drive = jnp.where(k > 1, jnp.cos(i * 0.01 * w), w)
            x = x + 0.01 * (jnp.tanh(p[0] * _chain(x)) - p[1] * x * drive) / (1 + x * x)
            return (x, count + k), x * w

        (x, count), ys = jax.lax.scan(step_fn(body), (x0, 0), jnp.arange(150))
        return x**2 + 0.1 * jnp.sum(ys) + count * 0.0

    p = jnp.array([0.7, 1.3])
    x0 = jnp.linspace(-1.0, 1.0, 6)
    w = jnp.linspace(0.5, 2.0, 6)
    k = jnp.arange(6)

    def each(step_fn):  # one gradient per scenario
        g = jax.grad(loss)
        return jax.jit(jax.vmap(lambda a, b, c: g(p, a, b, c, step_fn)))(x0, w, k)

    def summed(p, step_fn):
        return jnp.sum(jax.vmap(lambda a, b, c: loss(p, a, b, c, step_fn))(x0, w, k))

    def starts(step_fn):  # a batch of parameters around the batch of scenarios
        ps = jnp.stack([p, 1.1 * p, 0.9 * p])
        return jax.jit(jax.vmap(jax.value_and_grad(lambda q: summed(q, step_fn))))(ps)

    np.testing.assert_allclose(each(once_step), each(jax.checkpoint), rtol=1e-12)
    for got, want in zip(starts(once_step), starts(jax.checkpoint), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-12)
    total = jax.jit(jax.grad(summed), static_argnums=1)(p, once_step)
    np.testing.assert_allclose(total, jnp.sum(each(jax.checkpoint), axis=0), rtol=1e-12)


def _objective(system: str, reverse: str):
    cfg = TuneConfig.for_system(system, n_train=4, n_val=1, T=1.0, dt=2e-3)
    scenarios = Tuner(cfg).train

    def mean_cost(theta):
        return jnp.mean(_local_parts(theta, scenarios, cfg, reverse).cost)

    return mean_cost, jnp.asarray(cfg.init, jnp.float64)


@functools.cache
def _compiled_gradient(system: str, reverse: str):
    """The tuner objective's value and gradient on a small batch, compiled once per module."""
    f, theta = _objective(system, reverse)
    return jax.jit(jax.value_and_grad(f)).lower(theta).compile(), theta


@pytest.mark.slow
@pytest.mark.parametrize("system", ["cart-pole", "crane", "tora"])
def test_tuner_gradient_computed_once_equals_checkpointed(system):
    once, theta = _compiled_gradient(system, "once")
    checkpointed, _ = _compiled_gradient(system, "checkpoint")
    v1, g1 = once(theta)
    v2, g2 = checkpointed(theta)
    assert np.all(np.isfinite(np.asarray(g1))) and np.any(np.asarray(g1) != 0)
    np.testing.assert_allclose(v1, v2, rtol=1e-13)
    np.testing.assert_allclose(g1, g2, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(g2))))


def test_unknown_reverse_mode_is_refused():
    with pytest.raises(ValueError, match="reverse must be one of once, checkpoint"):
        _objective("cart-pole", "stored")[0](jnp.asarray(TuneConfig().init, jnp.float64))


@pytest.mark.slow
def test_the_loops_diagnostics_and_reported_peaks_carry_no_derivative():
    """The closed loop's diagnostics (smallest |coeff|, largest demanded |u|) and the
    objective's reported-only values (peak |u|, hard settling times) are cut from the
    gradient, so a reverse step does not transpose their updates; the cost's own parts keep
    theirs (checked against finite differences in tests/test_schedule.py and elsewhere).
    (Forward-mode derivatives along one direction of the gains: the cut is the same in both
    modes, and a forward program compiles faster than a reverse one.)"""
    from bsmc_jax import BSMC, Gains, paper_scenario, simulate

    scen = paper_scenario(0.4, disturbance="none")

    def loop(theta):
        traj = simulate(BSMC(gains=Gains(eta=theta[:4], gamma=theta[4:])), scen, T=0.2, dt=1e-2)
        return jnp.stack([traj.min_abs_coeff, traj.max_abs_u_demand, jnp.sum(traj.u**2)])

    theta = jnp.concatenate([Gains().eta, jnp.array([0.05, 0.08, 0.03, 0.1])])
    direction = jnp.linspace(1.0, 2.0, 8)
    d = np.asarray(jax.jvp(loop, (theta,), (direction,))[1])
    assert np.all(d[:2] == 0.0) and d[2] != 0.0, d

    cfg = TuneConfig(n_train=2, n_val=2, T=0.2, dt=0.01)
    train = Tuner(cfg).train

    def parts(th):
        p = _local_parts(th, train, cfg, reverse="checkpoint")  # (once_step: reverse only)
        settling = sum(jnp.sum(jnp.nan_to_num(a)) for a in p.settling)
        return jnp.stack([jnp.sum(p.max_abs_u), settling, jnp.sum(p.energy)])

    th = jnp.asarray(cfg.init_theta)
    d = np.asarray(jax.jvp(parts, (th,), (direction.reshape(th.shape),))[1])
    assert np.all(d[:2] == 0.0) and d[2] != 0.0, d
