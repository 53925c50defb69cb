"""Every system against independent truths: its own symbolic Lagrangian derivation, energy
conservation, the regular-form identities along trajectories, the virtual control, the law's
backstepping design equations along the closed loop, a SciPy DOP853 integration of the closed
loop, and gradients with respect to the gains against central finite differences.

The symbolic models below are written from each system's physical description (positions of
the bodies, kinetic and potential energy, generalised forces), not from the library's code.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

from bsmc_jax import (
    BSMC,
    SYSTEMS,
    CartPole,
    Crane,
    Gains,
    Scenario,
    Status,
    Tora,
    rk4_step,
    simulate,
    switching,
    trajectory_metrics,
)

NAMES = list(SYSTEMS)


# --- independent symbolic models ---------------------------------------------------------


@functools.cache
def lagrangian_model(name: str):
    """``(accelerations(q, qd, force, *params), param symbols)`` from the Euler–Lagrange
    equations of each system's physical description, solved for the two accelerations."""
    t = sp.symbols("t")
    q1, q2 = sp.Function("q1")(t), sp.Function("q2")(t)
    d1, d2 = q1.diff(t), q2.diff(t)
    F = sp.symbols("F")
    if name == "cart-pole":
        # Cart at q1, uniform rod (mass m, half-length l, inertia m l²/3) at angle q2 from up.
        M, m, l, g, bc, bp = sp.symbols("M m l g b_c b_p", positive=True)
        xc, yc = q1 + l * sp.sin(q2), l * sp.cos(q2)
        T = M * d1**2 / 2 + m * (xc.diff(t) ** 2 + yc.diff(t) ** 2) / 2 + m * l**2 / 3 * d2**2 / 2
        V = m * g * yc
        Q = (F - bc * d1, -bp * d2)
        params = (M, m, l, g, bc, bp)
    elif name == "crane":
        # Trolley at q1, point load m on a rope of length l at angle q2 from down.
        M, m, l, g, bc, bp = sp.symbols("M m l g b_c b_p", positive=True)
        xl, yl = q1 + l * sp.sin(q2), -l * sp.cos(q2)
        T = M * d1**2 / 2 + m * (xl.diff(t) ** 2 + yl.diff(t) ** 2) / 2
        V = m * g * yl
        Q = (F - bc * d1, -bp * d2)
        params = (M, m, l, g, bc, bp)
    else:
        # TORA: cart at q1 on a spring k, rotor (inertia I) at angle q2 carrying m at radius e,
        # in a horizontal plane; the torque F acts on the rotor.
        M, m, e, I, k, bx, bt = sp.symbols("M m e I k b_x b_theta", positive=True)
        xm, ym = q1 + e * sp.sin(q2), e * sp.cos(q2)
        T = M * d1**2 / 2 + m * (xm.diff(t) ** 2 + ym.diff(t) ** 2) / 2 + I * d2**2 / 2
        V = k * q1**2 / 2
        Q = (-bx * d1, F - bt * d2)
        params = (M, m, e, I, k, bx, bt)
    L = T - V
    a1, a2, p1, p2, v1, v2 = sp.symbols("a1 a2 p1 p2 v1 v2")
    eqs = []
    for q, Qi in zip((q1, q2), Q, strict=True):
        eq = sp.diff(L.diff(q.diff(t)), t) - L.diff(q) - Qi
        eq = eq.subs({q1.diff(t, 2): a1, q2.diff(t, 2): a2})
        eq = eq.subs({d1: v1, d2: v2}).subs({q1: p1, q2: p2})
        eqs.append(eq)
    sol = sp.solve(eqs, [a1, a2], dict=True)[0]
    f = sp.lambdify((p1, v1, p2, v2, F, *params), [sol[a1], sol[a2]], "numpy")
    return f, [str(s) for s in params]


def _random_params(name: str, rng) -> dict:
    if name == "tora":
        lo = dict(M=1.0, m=0.05, e=0.03, I=1e-4, k=100.0, b_x=0.0, b_theta=0.0)
        hi = dict(M=2.0, m=0.2, e=0.08, I=5e-4, k=300.0, b_x=0.5, b_theta=1e-3)
    else:
        lo = dict(M=0.5, m=0.05, l=0.2, g=9.0, b_c=0.0, b_p=0.0)
        hi = dict(M=2.0, m=0.8, l=1.5, g=10.0, b_c=0.5, b_p=0.5)
    return {k: rng.uniform(lo[k], hi[k]) for k in lo}


def _system(name: str, values: dict):
    cls = SYSTEMS[name]
    return cls(params=type(cls().params)(**values))


def _numpy_rates(name: str, values: dict):
    """ẋ(x, force) of the independent symbolic model, as a NumPy function."""
    acc, names = lagrangian_model(name)
    args = [values[n] for n in names]

    def rates(x, force):
        a1, a2 = acc(x[0], x[1], x[2], x[3], force, *args)
        return np.array([x[1], a1, x[3], a2])

    return rates


@pytest.mark.parametrize("name", NAMES)
def test_dynamics_match_symbolic_lagrangian(name):
    rng = np.random.default_rng(10)
    for _ in range(30):
        values = _random_params(name, rng)
        rates = _numpy_rates(name, values)
        x = rng.uniform([-2, -3, -1.4, -5], [2, 3, 1.4, 5])
        F = rng.uniform(-20, 20)
        got = np.asarray(_system(name, values).dynamics(jnp.asarray(x), F))
        np.testing.assert_allclose(got, rates(x, F), rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("name", NAMES)
def test_uncontrolled_plant_conserves_energy(name):
    """RK4 at 1 ms over 3 s, frictionless and unforced: relative energy drift < 1e-8."""
    system = SYSTEMS[name]()
    x0 = jnp.array([0.01, 0.02, 0.4, 0.3])

    def step(x, _):
        x = rk4_step(lambda t, x, c: system.dynamics(x, 0.0), 0.0, x, 1e-3)
        return x, system.energy(x)

    _, energies = jax.jit(lambda x: jax.lax.scan(step, x, None, length=3000))(x0)
    e0 = float(system.energy(x0))
    assert np.max(np.abs(np.asarray(energies) - e0)) <= 1e-8 * max(abs(e0), 1e-3)


# --- regular form ------------------------------------------------------------------------

STATES = np.random.default_rng(1).uniform([-1, -1, -1.2, -3], [1, 1, 1.2, 3], size=(40, 4))


@pytest.mark.parametrize("name", NAMES)
def test_regular_form_round_trip(name):
    system = SYSTEMS[name]()
    back = jax.vmap(lambda x: system.from_regular(system.to_regular(x)))(jnp.asarray(STATES))
    np.testing.assert_allclose(back, STATES, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_regular_form_identities_along_the_plant(name):
    """ξ̇ = d/dt to_regular(x) along the physical plant (chain rule, jvp) equals the regular
    form: ẏ1 = y2, ẏ2 = f(ξ) with no input in it, ż2 = F2 + G2·U with u = input_from_U(U);
    δ2 adds to ẏ2 and δ4 to ż2."""
    system = SYSTEMS[name]()
    for x in STATES[:25]:
        x = jnp.asarray(x)
        xi = system.to_regular(x)

        def rates(u, d2=0.0, d4=0.0, x=x):
            return jax.jvp(system.to_regular, (x,), (system.dynamics(x, u, d2, d4),))[1]

        r0, r1 = rates(0.0), rates(7.0)
        np.testing.assert_allclose(r0[0], xi[1], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            [r0[1], r1[1]], [system.y2_drift(xi)] * 2, rtol=1e-11, atol=1e-11
        )
        U = 7.0 - float(system.input_from_U(xi, 0.0))  # input_from_U is affine in U
        np.testing.assert_allclose(
            r1, system.drift(xi) + system.input_direction(xi) * U, rtol=1e-11, atol=1e-10
        )
        np.testing.assert_allclose(rates(3.0, 0.7, 0.0) - rates(3.0), [0, 0.7, 0, 0], atol=1e-11)
        np.testing.assert_allclose(rates(3.0, 0.0, -1.3) - rates(3.0), [0, 0, 0, -1.3], atol=1e-11)


def _demanded_v(name: str, system, xi, z1_star):
    """The ``y2`` drift the law demanded, recovered from its virtual control ``z1*`` by the
    hand-derived inverse (exact variant: ẑ2 = 0). Cart-pendulum ``g tan z1*``; crane
    ``−g tan z1*``; TORA ``b S artanh(sin z1* / S) − a y1`` with ``a = k/(M+m)``,
    ``b = k m e/(M+m)²`` (the saturation undone)."""
    P = system.params
    if name == "cart-pole":
        return P.g * jnp.tan(z1_star)
    if name == "crane":
        return -P.g * jnp.tan(z1_star)
    a = P.k / (P.M + P.m)
    b = P.k * P.m * P.e / (P.M + P.m) ** 2
    S = 0.9
    return b * S * jnp.arctanh(jnp.sin(z1_star) / S) - a * xi[0]


@pytest.mark.parametrize("name", ["crane", "tora"])  # the cart-pendulum's: test_controller.py
@pytest.mark.parametrize("switch", ["tanh", "sat"])
def test_exact_variant_enforces_every_backstepping_step(name, switch):
    """Along the nominal closed loop (exact variant), with ṡ computed independently as a jvp
    of s(x) along the physical plant's closed-loop vector field::

        ṡ1 = s2 − η1 s1 − γ1 sgn(s1)        ṡ3 = s4 − η3 s3 − γ3 sgn(s3)
        ṡ2 = −s1 − η2 s2 − γ2 sgn(s2) + (f(ξ) − v)
        ṡ4 = −s3 − η4 s4 − γ4 sgn(s4)

    where v is the demanded y2 drift (recovered from z1* = z1 − s3) and f(ξ) the true one."""
    system = SYSTEMS[name]()
    gains = Gains(eta=np.array([1.3, 2.1, 2.9, 3.4]), gamma=np.array([0.05, 0.1, 0.2, 0.3]))
    ctrl = BSMC(gains=gains, epsilon=0.05, variant="exact", switching=switch, system=system)
    eta, gamma = gains.eta, gains.gamma
    rng = np.random.default_rng(3)
    scale = np.array([0.01, 0.01, 0.3, 0.3]) if name == "tora" else np.array([1, 1, 0.6, 1])
    xs = jnp.asarray(rng.uniform(-scale, scale, size=(10, 4)))

    def s_and_rate(x):
        rate = system.dynamics(x, ctrl(x, 0.0).u)
        return jax.jvp(lambda x: ctrl(x, 0.0).s, (x,), (rate,))

    s, s_dot = jax.jit(jax.vmap(s_and_rate))(xs)
    xi = jax.vmap(system.to_regular)(xs)
    v = jax.vmap(lambda xi_, z: _demanded_v(name, system, xi_, z))(xi, xi[:, 2] - s[:, 2])
    f = jax.vmap(system.y2_drift)(xi)

    def sg(v):
        return switching(switch, v, 0.05)

    expected = jnp.stack(
        [
            s[:, 1] - eta[0] * s[:, 0] - gamma[0] * sg(s[:, 0]),
            -s[:, 0] - eta[1] * s[:, 1] - gamma[1] * sg(s[:, 1]) + (f - v),
            s[:, 3] - eta[2] * s[:, 2] - gamma[2] * sg(s[:, 2]),
            -s[:, 2] - eta[3] * s[:, 3] - gamma[3] * sg(s[:, 3]),
        ],
        axis=1,
    )
    scale_sd = float(jnp.max(jnp.abs(s_dot)))
    np.testing.assert_allclose(s_dot, expected, rtol=1e-8, atol=1e-9 * max(scale_sd, 1.0))
    assert scale_sd > 1e-2  # the rates are far from zero: the identities are not trivial


def test_tora_virtual_control_saturates_inside_the_invertible_range():
    """|sin z1*| ≤ S = 0.9 < 1 for any demand, and z1* = asin(w) to first order for small w."""
    system = Tora()
    rng = np.random.default_rng(4)
    for v, y1 in rng.uniform([-50, -0.05], [50, 0.05], size=(50, 2)):
        xi = jnp.array([y1, 0.0, 0.0, 0.0])
        z = system.virtual_control(xi, jnp.asarray(v), 0.0)
        assert abs(float(jnp.sin(z))) <= 0.9 * (1 + 1e-15)
    P = system.params
    a, b = P.k / (P.M + P.m), P.k * P.m * P.e / (P.M + P.m) ** 2
    xi = jnp.array([1e-5, 0.0, 0.0, 0.0])
    w = 1e-3
    z = system.virtual_control(xi, jnp.asarray(b * w - a * 1e-5), 0.0)
    np.testing.assert_allclose(float(jnp.sin(z)), w, rtol=1e-6)


# --- closed loop -------------------------------------------------------------------------

_SCIPY_CASES = {
    "cart-pole": np.array([0.1, 0.0, 0.4, -0.2]),
    "crane": np.array([-1.0, 0.1, 0.2, -0.1]),
    "tora": np.array([0.004, 0.0, 0.2, 0.0]),
}


@pytest.mark.parametrize("name", NAMES)
def test_continuous_mode_matches_scipy_dop853(name):
    """The continuous-mode closed loop (RK4, 1 ms) against solve_ivp DOP853 at rtol = atol =
    1e-12 of the same law on the independent symbolic plant, with parameter errors, friction
    and a smooth disturbance on from t = 0: max state error ≤ 1e-6 of the state's scale."""
    system = SYSTEMS[name]()
    errors = {e.name: (1.05 if e.kind == "scale" else 0.01) for e in system.errors}
    amp = 0.002 if name == "tora" else 0.3
    scen = Scenario.default_for(
        system, x0=_SCIPY_CASES[name], amplitude=amp, omega=2.0, phase=0.3, t_on=0.0,
        t_off=100.0, errors=errors,
    )  # fmt: skip
    ctrl = BSMC.for_system(system)
    T = 6.0
    traj = simulate(ctrl, scen, T=T, dt=1e-3, mode="continuous", decimate=100)
    assert int(traj.status) == Status.OK
    law = jax.jit(lambda x, t: ctrl(x, t).u)
    true = system.perturbed(errors)
    values = {k: float(getattr(true.params, k)) for k in lagrangian_model(name)[1]}
    rates = _numpy_rates(name, values)

    def rhs(t, x):
        return rates(x, float(law(x, t)) + amp * np.cos(2.0 * t + 0.3))

    ref = solve_ivp(rhs, (0.0, T), scen.x0, method="DOP853", rtol=1e-12, atol=1e-12,
                    t_eval=np.asarray(traj.t))  # fmt: skip
    assert ref.success
    scale = np.max(np.abs(ref.y), axis=1)
    err = np.max(np.abs(ref.y.T - np.asarray(traj.x)) / scale)
    assert err <= 1e-6, err
    assert np.max(np.abs(np.asarray(traj.x[0]) - np.asarray(traj.x[-1]))) > 0.1 * scale.min()


@pytest.mark.slow
@pytest.mark.parametrize("name, variant", [("crane", "paper"), ("tora", "exact")])
def test_gain_gradient_matches_central_differences(name, variant):
    """Reverse-mode gradient of a trajectory cost with respect to all eight gains against
    extrapolated central finite differences, float64, relative 1e-5. (One variant per
    system; the cart-pendulum's two: tests/test_gradients.py. The other variants' law
    gradients equal the reference law's: tests/test_generated_laws.py.)"""
    system = SYSTEMS[name]()
    scen = Scenario.default_for(system)
    T, DT = 2.0, 1e-2
    w = jnp.array([1.0 / float(scen.x0[0]) ** 2 if scen.x0[0] else 1.0, 0.0, 1.0, 0.0])

    def cost(theta):
        gains = Gains(eta=theta[:4], gamma=theta[4:])
        traj = simulate(BSMC(gains=gains, variant=variant, system=system), scen, T=T, dt=DT)
        return jnp.sum(traj.t[:, None] * w * traj.x**2) * DT + 0.01 * jnp.sum(traj.u**2) * DT

    theta0 = jnp.concatenate([jnp.asarray(system.default_eta), jnp.array([0.05, 0.08, 0.03, 0.1])])
    vg = jax.jit(jax.value_and_grad(cost))
    value, grad = vg(theta0)
    f = lambda theta: vg(theta)[0]  # noqa: E731  (the differences reuse the one compiled program)

    def central(h):
        return np.array([(f(theta0 + h * e) - f(theta0 - h * e)) / (2 * h) for e in jnp.eye(8)])

    # Richardson extrapolation cancels the O(h²) error of the central difference: the
    # switching terms tanh(s/ε) with ε = 0.01 make the cost's third derivative large, the
    # TORA's most (its γ1 difference quotient converges to the AD value only below h ≈ 1e-6,
    # measured), so it gets a smaller step.
    h = 2e-7 if name == "tora" else 2e-5
    fd = (4.0 * central(h / 2) - central(h)) / 3.0
    grad = np.asarray(grad)
    assert np.all(np.isfinite(grad)) and float(value) > 0
    rel = np.abs(grad - fd) / np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
    assert np.max(rel) <= 1e-5, (rel, grad, fd)


def test_crane_default_gains_settle_the_default_scenario():
    system = Crane()
    scen = Scenario.default_for(system)
    traj = simulate(BSMC.for_system(system), scen, T=20.0, dt=1e-3)
    m = trajectory_metrics(traj, scen, system)
    assert int(traj.status) == Status.OK
    assert float(m["trolley"].settling_time) < 8.0 and float(m["swing"].settling_time) < 8.0
    assert np.max(np.abs(np.asarray(traj.x[-1]))) < 1e-3


def test_crane_settles_from_a_grid_of_initial_states():
    system = Crane()
    ctrl = BSMC.for_system(system)
    grid = [(p0, phi0) for p0 in (-1.5, 0.0, 1.5) for phi0 in (-0.3, 0.0, 0.3)]
    x0 = np.array([[p0, 0.0, phi0, 0.0] for p0, phi0 in grid])
    base = Scenario.default_for(system)
    batch = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (len(grid), *np.shape(a))), base)
    batch = batch.__class__(**{**batch.__dict__, "x0": x0})
    from bsmc_jax import simulate_batch

    res = simulate_batch(ctrl, batch, T=20.0, dt=2e-3)
    assert np.all(res.success), res.status
    assert np.nanmax(np.asarray(res.metrics["trolley"].settling_time)) < 10.0


def test_tora_settles_from_its_default_scenario():
    system = Tora()
    scen = Scenario.default_for(system)
    traj = simulate(BSMC.for_system(system), scen, T=20.0, dt=1e-3)
    m = trajectory_metrics(traj, scen, system)
    assert int(traj.status) == Status.OK
    assert np.isfinite(float(m["cart"].settling_time))


def test_cart_pole_is_the_default_system():
    assert isinstance(BSMC().system, CartPole)
    np.testing.assert_array_equal(Gains.for_system(CartPole).eta, Gains().eta)
