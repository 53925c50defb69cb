"""Simulator: divergence handling, flags, decimation, dtype, vmap."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsmc_jax import BSMC, CartPole, Gains, Limits, Scenario, num_steps, paper_scenario, simulate

T, DT = 2.0, 1e-2


@pytest.fixture(scope="module")
def nominal():
    return simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT)


def test_trajectory_shape_and_time_grid(nominal):
    n = num_steps(T, DT)
    assert nominal.t.shape == (n + 1,)
    assert nominal.x.shape == (n + 1, 4) and nominal.s.shape == (n + 1, 4)
    np.testing.assert_allclose(nominal.t, np.arange(n + 1) * DT, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(nominal.x[0], paper_scenario(0.5).x0)


@pytest.mark.parametrize("k", [5, 7])
def test_decimation_keeps_every_kth_sample(nominal, k):
    dec = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT, decimate=k)
    idx = np.arange(0, num_steps(T, DT) + 1, k)
    np.testing.assert_allclose(dec.t, nominal.t[idx], rtol=0, atol=1e-12)
    np.testing.assert_allclose(dec.x, nominal.x[idx], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dec.u, nominal.u[idx], rtol=1e-12, atol=1e-12)


def test_sampled_mode_holds_u_over_each_step(nominal):
    """Zero-order hold: the recorded u[k] is the law at x[k], t[k]."""
    ctrl = BSMC()
    for k in (0, 37, 150):
        out = ctrl(nominal.x[k], nominal.t[k])
        np.testing.assert_allclose(out.u, nominal.u[k], rtol=1e-12)
        np.testing.assert_allclose(out.s, nominal.s[k], rtol=1e-12, atol=1e-14)


@pytest.mark.slow
def test_huge_disturbance_diverges_without_nan_in_state_or_gradient():
    scen = Scenario(x0=np.array([0.0, 0.0, 0.2, 0.0]), amplitude=800.0, omega=3.0, t_on=0.0)

    def run(eta):
        return simulate(BSMC(gains=Gains(eta=eta)), scen, T=T, dt=DT)

    traj = run(Gains().eta)
    assert bool(traj.diverged)
    assert 0.0 < float(traj.t_diverged) < T
    assert np.all(np.isfinite(np.asarray(traj.x)))
    after = np.asarray(traj.t) > float(traj.t_diverged)
    assert np.all(np.asarray(traj.u)[after] == 0.0)
    frozen = np.asarray(traj.x)[after]
    assert np.all(frozen == frozen[0]) and np.all(np.abs(frozen[:, 2]) < 1.4)

    def cost(eta):
        tr = run(eta)
        return jnp.sum(tr.x[:, 2] ** 2 + tr.x[:, 0] ** 2) + 1e-3 * jnp.sum(tr.u**2)

    g = jax.jit(jax.grad(cost))(jnp.asarray(Gains().eta))
    assert np.all(np.isfinite(np.asarray(g)))


def test_actuator_limit_clips_and_flags(nominal):
    traj = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT, u_max=5.0)
    assert float(np.max(np.abs(np.asarray(traj.u)))) <= 5.0
    assert bool(traj.singular)
    assert float(traj.max_abs_u_demand) > 5.0
    assert not bool(nominal.singular)


def test_singular_coefficient_is_flagged(nominal):
    """The coefficient of U stays near Υ2(0) ≈ −1.46 on the nominal run; a threshold above
    its smallest magnitude must raise the flag, one below must not."""
    cmin = float(nominal.min_abs_coeff)
    assert 0.1 < cmin < 10
    above = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT, coeff_min=cmin * 1.01)
    below = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT, coeff_min=cmin * 0.99)
    assert bool(above.singular) and not bool(below.singular)


def test_vmap_over_scenarios_equals_single_runs():
    thetas = np.array([0.5, -0.3, 0.1])
    batch = jax.tree.map(lambda *v: jnp.stack(v), *[paper_scenario(th) for th in thetas])
    out = jax.vmap(lambda sc: simulate(BSMC(), sc, T=T, dt=DT))(batch)
    for i, th in enumerate(thetas):
        one = simulate(BSMC(), paper_scenario(th), T=T, dt=DT)
        np.testing.assert_allclose(out.x[i], one.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.u[i], one.u, rtol=1e-12, atol=1e-12)


def test_dtype_follows_inputs():
    scen = jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), paper_scenario(0.5))
    traj = simulate(BSMC(), scen, T=T, dt=DT)
    assert traj.x.dtype == jnp.float32 and traj.u.dtype == jnp.float32
    ref = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT)
    assert ref.x.dtype == jnp.float64
    np.testing.assert_allclose(traj.x, ref.x, rtol=0, atol=1e-4)


def test_library_import_leaves_jax_config_alone():
    code = "import jax, bsmc_jax; assert not jax.config.jax_enable_x64; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(T=0.0), "T must be > 0"),
        (dict(dt=-1e-3), "dt must be > 0"),
        (dict(dt=3.0), "larger than the horizon"),
        (dict(dt=0.003), "whole number of steps"),
        (dict(mode="fast"), "unknown mode"),
        (dict(decimate=0), "decimate"),
        (dict(T=float("nan")), "finite"),
        (dict(limits=Limits(bounds={"theta": 2.0})), "theta_max"),
        (dict(limits=Limits(bounds={"thetta": 1.0})), "not a state of cart-pole"),
    ],
)
def test_bad_settings_raise(kwargs, match):
    args = dict(T=T, dt=DT) | kwargs
    with pytest.raises(ValueError, match=match):
        simulate(BSMC(), paper_scenario(0.5), **args)


def test_out_of_domain_initial_state_raises():
    with pytest.raises(ValueError, match="theta"):
        simulate(BSMC(), paper_scenario(1.6), T=T, dt=DT)
    with pytest.raises(ValueError, match="variant"):
        BSMC(variant="fancy")
    with pytest.raises(ValueError, match="switching"):
        BSMC(switching="relay")


def test_measurement_noise_is_reproducible_and_only_seen_by_the_controller():
    key = np.asarray(jax.random.key_data(jax.random.key(7)))
    noisy = Scenario(
        x0=np.array([0.0, 0.0, 0.3, 0.0]), noise_std=np.array([0.01, 0, 0.01, 0]), key=key
    )
    a = simulate(BSMC(), noisy, T=T, dt=DT)
    b = simulate(BSMC(), noisy, T=T, dt=DT)
    clean = simulate(BSMC(), Scenario(x0=np.array([0.0, 0.0, 0.3, 0.0])), T=T, dt=DT)
    np.testing.assert_array_equal(a.x, b.x)
    assert float(np.max(np.abs(np.asarray(a.u - clean.u)))) > 1e-3
    # The recorded state is the true state: the first sample is the noise-free x0.
    np.testing.assert_array_equal(a.x[0], noisy.x0)
    other = simulate(
        BSMC(),
        Scenario(
            x0=noisy.x0,
            noise_std=noisy.noise_std,
            key=np.asarray(jax.random.key_data(jax.random.key(8))),
        ),
        T=T,
        dt=DT,
    )
    assert float(np.max(np.abs(np.asarray(other.u - a.u)))) > 1e-3


def test_sinusoids_advanced_by_rotation_match_direct_evaluation():
    """The closed loop advances the force wave and the δ terms by exact rotations; after
    40 000 steps they still equal cos(ωt + α), and forcing() equals force()/deltas()."""
    import dataclasses

    from bsmc_jax import Features, closed_loop

    sc = dataclasses.replace(
        paper_scenario(0.3),
        delta2_amp=jnp.array([0.01, 0.02]),
        delta2_omega=jnp.array([0.7, 4.9]),
        delta2_phase=jnp.array([0.3, 5.0]),
        delta4_amp=jnp.array([0.05, 0.03]),
        delta4_omega=jnp.array([1.3, 3.1]),
        delta4_phase=jnp.array([2.0, 1.0]),
    )
    omega, alpha = sc.sinusoids(deltas=True)
    for t in (0.0, 12.345, 25.0, 39.9995):
        force, d2, d4 = sc.forcing(t, jnp.cos(omega * t + alpha))
        np.testing.assert_allclose(force, sc.force(t), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose([d2, d4], sc.deltas(t), rtol=1e-13, atol=1e-15)
    init, step, _ = closed_loop(
        BSMC(),
        sc,
        CartPole(),
        Limits(),
        dt=1e-3,
        mode="sampled",
        features=Features(deltas=True, noise=False),
    )
    n = 40_000
    carry, _ = jax.jit(
        lambda c: jax.lax.scan(lambda c, i: (step(c, i)[0], None), c, jnp.arange(n))
    )(init)
    t_end = n * 1e-3
    np.testing.assert_allclose(carry.waves[0], jnp.cos(omega * t_end + alpha), atol=1e-10)
    np.testing.assert_allclose(carry.waves[1], jnp.sin(omega * t_end + alpha), atol=1e-10)


def test_status_says_why_a_run_ended():
    """One Status per run: a state bound (and which state), the actuator limit, a singular
    coefficient, and OK; the enumeration's order puts every divergence above the warnings."""
    from bsmc_jax import Status

    big = Scenario(x0=np.array([0.0, 0.0, 0.2, 0.0]), amplitude=800.0, omega=3.0, t_on=0.0)
    tr = simulate(BSMC(), big, T=T, dt=DT)
    assert Status(int(tr.status)) == Status.STATE_BOUND
    assert CartPole.state_names[int(tr.bound)] in ("theta", "p")
    tight = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT, limits=Limits(bounds={"p": 0.2}))
    assert Status(int(tight.status)) == Status.STATE_BOUND and int(tight.bound) == 0
    assert Status(int(simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT, u_max=15.0).status)) == (
        Status.SATURATED
    )
    coeff = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT, coeff_min=10.0)
    assert Status(int(coeff.status)) == Status.SINGULAR
    ok = simulate(BSMC(), paper_scenario(0.5), T=T, dt=DT)
    assert Status(int(ok.status)) == Status.OK and int(ok.bound) == -1
    assert all(s.diverged == (s >= Status.NON_FINITE) for s in Status)


def test_a_traced_start_outside_the_domain_ends_the_run_at_t0():
    """Under jit the eager checks cannot see the values; the run then ends at t = 0 with the
    matching status instead of producing NaN."""
    from bsmc_jax import Status

    run = jax.jit(lambda x0: simulate(BSMC(), Scenario(x0=x0), T=T, dt=DT))
    out = run(jnp.array([0.0, 0.0, 1.6, 0.0]))
    assert Status(int(out.status)) == Status.OUT_OF_DOMAIN and float(out.t_diverged) == 0.0
    beyond = run(jnp.array([60.0, 0.0, 0.1, 0.0]))
    assert Status(int(beyond.status)) == Status.STATE_BOUND and int(beyond.bound) == 0
    assert np.all(np.isfinite(np.asarray(out.x)))
    nan = run(jnp.array([0.0, jnp.nan, 0.1, 0.0]))
    assert Status(int(nan.status)) == Status.NON_FINITE


def test_a_controller_function_gets_the_state_vector_and_bsmc_the_same_result():
    """A plain ``(x, t)`` controller is passed the state as one vector; BSMC, which takes the
    state's components, gives the same closed loop as when called through such a function."""
    from bsmc_jax import Features, closed_loop

    shapes = []

    def as_function(x, t):
        shapes.append(jnp.shape(x) if isinstance(x, jax.Array) else type(x).__name__)
        return BSMC()(x, t)

    def run(ctrl):
        init, step, _ = closed_loop(
            ctrl, paper_scenario(0.5), CartPole(), Limits(), dt=DT, mode="sampled",
            features=Features(deltas=True, noise=False),
        )  # fmt: skip
        scan = jax.jit(lambda c: jax.lax.scan(lambda c, i: step(c, i), c, jnp.arange(500)))
        return scan(init)[1]

    direct, wrapped = run(BSMC()), run(as_function)
    assert shapes and all(s == (4,) for s in shapes)
    np.testing.assert_allclose(wrapped.x, direct.x, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(wrapped.u, direct.u, rtol=1e-12, atol=1e-14)


def test_the_loops_initial_carry_is_batched_like_what_it_depends_on():
    """Under ``vmap`` over scenarios or over gains every leaf of the loop's initial carry is
    batched, so that batching its scan traces the body once (``bsmc_jax.sim.loop.tied_to``);
    the disturbance's phase, which depends on the scenario only, stays shared over gains."""
    import dataclasses

    from bsmc_jax import Features, closed_loop
    from bsmc_jax.sim.loop import Carry

    base = paper_scenario(0.3)

    def field_of(name, x0, eta):
        init, _, _ = closed_loop(
            BSMC(gains=Gains(eta=eta, gamma=Gains().gamma)),
            dataclasses.replace(base, x0=x0),
            CartPole(),
            Limits(),
            dt=1e-3,
            mode="sampled",
            features=Features(deltas=False, noise=False),
        )
        return getattr(init, name)

    x0 = jnp.asarray(base.x0)
    eta = jnp.asarray(Gains().eta)
    x0s, etas = jnp.stack([x0, 0.5 * x0]), jnp.stack([eta, 2.0 * eta])

    def batched(f, arg):
        try:  # a batched output cannot be returned unmapped
            jax.vmap(f, out_axes=None)(arg)
        except ValueError:
            return True
        return False

    for name in Carry._fields:
        assert batched(lambda a, n=name: field_of(n, a, eta), x0s), name
        assert batched(lambda a, n=name: field_of(n, x0, a), etas) == (name != "waves"), name
