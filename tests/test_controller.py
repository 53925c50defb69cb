"""The BSMC law: convergence, the backstepping identities, and a SciPy check."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bsmc_jax import (
    BSMC,
    CartPoleParams,
    Gains,
    Scenario,
    cart_pole_dynamics,
    paper_scenario,
    simulate,
    switching,
)


@pytest.mark.parametrize("variant", ["paper", "exact"])
def test_converges_from_theta0_half_rad(variant):
    traj = simulate(BSMC(variant=variant), paper_scenario(0.5, disturbance="none"), T=10.0, dt=2e-3)
    assert not bool(traj.diverged)
    assert not bool(traj.singular)
    late = np.asarray(traj.t) >= 8.0
    assert np.max(np.abs(np.asarray(traj.x)[late])) < 1e-4
    assert np.max(np.abs(np.asarray(traj.s)[late])) < 1e-4
    # The sliding variables start far from zero: the test is not trivially met.
    assert np.max(np.abs(np.asarray(traj.s[0]))) > 1.0


def _closed_loop_rate(ctrl, params, x, t):
    out = ctrl(x, t)
    return cart_pole_dynamics(params, x, out.u)


@pytest.mark.parametrize("switch", ["tanh", "sat"])
@pytest.mark.parametrize("with_reference", [False, True])
def test_exact_variant_enforces_every_backstepping_step(switch, with_reference):
    """Along the nominal closed loop (exact variant, no frozen term), the sliding variables
    obey their design equations exactly:

        ṡ1 = s2 − η1 s1 − γ1 sgn(s1)        ṡ3 = s4 − η3 s3 − γ3 sgn(s3)
        ṡ4 = −s3 − η4 s4 − γ4 sgn(s4)
        ṡ2 = −s1 − η2 s2 − γ2 sgn(s2) + (Γ1 tanθ1 − g tanθ1*)

    ṡ is computed independently here, as a jvp of s(x, t) along the physical plant's closed-loop
    vector field (not the controller's regular-form field)."""
    ref = (lambda t: 0.2 * jnp.sin(0.7 * t)) if with_reference else None
    gains = Gains(eta=np.array([1.3, 2.1, 2.9, 3.4]), gamma=np.array([0.05, 0.1, 0.2, 0.3]))
    ctrl = BSMC(gains=gains, epsilon=0.05, variant="exact", switching=switch, reference=ref)
    params = CartPoleParams()
    eta, gamma = gains.eta, gains.gamma
    rng = np.random.default_rng(3)
    xs = jnp.asarray(rng.uniform([-1, -1, -0.6, -1], [1, 1, 0.6, 1], size=(10, 4)))
    ts = jnp.asarray(rng.uniform(0, 5, size=10))

    def s_and_rate(x, t):
        rate = _closed_loop_rate(ctrl, params, x, t)
        return jax.jvp(lambda x, t: ctrl(x, t).s, (x, t), (rate, jnp.ones_like(t)))

    s, s_dot = jax.jit(jax.vmap(s_and_rate))(xs, ts)

    def sg(v):
        return switching(switch, v, 0.05)

    rf = ctrl.system
    theta, theta_dot = xs[:, 2], xs[:, 3]
    theta1_star = theta - s[:, 2]
    mismatch = rf.Gamma1(theta, theta_dot) * jnp.tan(theta) - params.g * jnp.tan(theta1_star)
    expected = jnp.stack(
        [
            s[:, 1] - eta[0] * s[:, 0] - gamma[0] * sg(s[:, 0]),
            -s[:, 0] - eta[1] * s[:, 1] - gamma[1] * sg(s[:, 1]) + mismatch,
            s[:, 3] - eta[2] * s[:, 2] - gamma[2] * sg(s[:, 2]),
            -s[:, 2] - eta[3] * s[:, 3] - gamma[3] * sg(s[:, 3]),
        ],
        axis=1,
    )
    np.testing.assert_allclose(s_dot, expected, rtol=1e-9, atol=1e-9)
    # The identities are not trivially met: the rates are far from zero.
    assert np.max(np.abs(np.asarray(s_dot))) > 0.5


def test_paper_variant_freezes_theta2_inside_gamma1_hat_only():
    """Paper variant (Γ̂1 = Γ1(θ1, θ2) with θ2 held while θ1* is differentiated). Along the
    nominal closed loop, computed independently as in the test above:

        ṡ1 = s2 − η1 s1 − γ1 sgn(s1)                                   (exact)
        ṡ2 = −s1 − η2 s2 − γ2 sgn(s2) + Γ1 (tanθ1 − tanθ1*)            (exact)
        ṡ3 = s4 − η3 s3 − γ3 sgn(s3) + sinθ1* cosθ1* / Γ1 · ∂Γ1/∂θ2 · θ̇2

    The last term is precisely the omitted one: −(∂θ1*/∂θ2 through Γ̂1)·θ̇2, with
    ∂Γ1/∂θ2 = 8 l θ2 / (3 cosθ1). A stop_gradient freeze or an unfrozen Γ̂1 breaks it."""
    ctrl = BSMC(variant="paper")
    params = CartPoleParams()
    eta, gamma = ctrl.gains.eta, ctrl.gains.gamma
    rng = np.random.default_rng(5)
    xs = jnp.asarray(rng.uniform([-1, -1, -0.6, -1], [1, 1, 0.6, 1], size=(10, 4)))
    ts = jnp.zeros(10)

    def s_and_rate(x, t):
        rate = _closed_loop_rate(ctrl, params, x, t)
        s, s_dot = jax.jvp(lambda x, t: ctrl(x, t).s, (x, t), (rate, jnp.ones_like(t)))
        return s, s_dot, rate

    s, s_dot, rate = jax.jit(jax.vmap(s_and_rate))(xs, ts)
    sg = jnp.tanh(s / 0.01)
    rf = ctrl.system
    th1, th2, th2_dot = xs[:, 2], xs[:, 3], rate[:, 3]
    th1s = th1 - s[:, 2]
    G1 = rf.Gamma1(th1, th2)
    dG1_dth2 = 8 * params.l * th2 / (3 * jnp.cos(th1))
    expected = jnp.stack(
        [
            s[:, 1] - eta[0] * s[:, 0] - gamma[0] * sg[:, 0],
            -s[:, 0] - eta[1] * s[:, 1] - gamma[1] * sg[:, 1] + G1 * (jnp.tan(th1) - jnp.tan(th1s)),
            s[:, 3]
            - eta[2] * s[:, 2]
            - gamma[2] * sg[:, 2]
            + jnp.sin(th1s) * jnp.cos(th1s) / G1 * dG1_dth2 * th2_dot,
        ],
        axis=1,
    )
    np.testing.assert_allclose(s_dot[:, :3], expected, rtol=1e-9, atol=1e-9)
    # The frozen term is not negligible at these states, so the check has teeth.
    frozen = jnp.sin(th1s) * jnp.cos(th1s) / G1 * dG1_dth2 * th2_dot
    assert float(jnp.max(jnp.abs(frozen))) > 1e-2


def _numpy_plant(x, force, P):
    """Independent NumPy re-implementation of the model (docs/model_and_law.md), on purpose
    not the library's code."""
    p, pd, th, thd = x
    s, c = np.sin(th), np.cos(th)
    Mt = P["M"] + P["m"]
    A = np.array([[Mt, P["m"] * P["l"] * c], [P["m"] * P["l"] * c, 4 / 3 * P["m"] * P["l"] ** 2]])
    rhs = np.array(
        [
            force - P["b_c"] * pd + P["m"] * P["l"] * thd**2 * s,
            P["m"] * P["g"] * P["l"] * s - P["b_p"] * thd,
        ]
    )
    pdd, thdd = np.linalg.solve(A, rhs)
    return np.array([pd, pdd, thd, thdd])


@pytest.mark.parametrize("variant", ["exact"])  # the paper variant's: test_systems.py
def test_continuous_mode_matches_scipy_dop853(variant):
    """The continuous-mode closed loop (RK4, 1 ms) against solve_ivp DOP853 at rtol = atol =
    1e-12 of the same law on an independent NumPy plant: max state error ≤ 1e-6 over 10 s.
    The scenario has plant errors, friction and a smooth force on from t = 0. (The paper
    variant, the default, against the symbolic plant for every system:
    tests/test_systems.py::test_continuous_mode_matches_scipy_dop853.)"""
    scen = Scenario(
        x0=np.array([0.1, 0.0, 0.5, -0.2]),
        amplitude=0.4,
        omega=2.0,
        phase=0.3,
        t_on=0.0,
        t_off=100.0,
        bias=0.05,
        errors={"M_scale": 1.1, "m_scale": 0.9, "l_scale": 1.05, "b_c": 0.1, "b_p": 0.01},
    )
    ctrl = BSMC(variant=variant)
    traj = simulate(ctrl, scen, T=10.0, dt=1e-3, mode="continuous", decimate=100)
    law = jax.jit(lambda x, t: ctrl(x, t).u)
    P = dict(M=1.1, m=0.09, l=0.525, g=9.8, b_c=0.1, b_p=0.01)

    def rhs(t, x):
        force = float(law(x, t)) + 0.4 * np.cos(2.0 * t + 0.3) + 0.05
        return _numpy_plant(x, force, P)

    t_eval = np.asarray(traj.t)
    ref = solve_ivp(
        rhs,
        (0.0, 10.0),
        np.asarray(scen.x0),
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        t_eval=t_eval,
    )
    assert ref.success
    err = np.max(np.abs(ref.y.T - np.asarray(traj.x)))
    assert err <= 1e-6, err
    assert np.max(np.abs(np.asarray(traj.x[0]) - np.asarray(traj.x[-1]))) > 0.1
