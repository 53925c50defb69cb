"""Plant: symbolic Lagrangian derivation and energy conservation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sympy as sp

from bsmc_jax import CartPoleParams, cart_pole_dynamics, rk4_step, total_energy


def _lagrangian_accelerations():
    """Independent symbolic derivation: Euler–Lagrange equations of a cart with a uniform rod
    (centre at p + l sinθ, height l cosθ, inertia m l²/3), with generalised forces
    Q_p = F − b_c ṗ and Q_θ = −b_p θ̇, solved for (p̈, θ̈)."""
    t = sp.symbols("t")
    M, m, l, g, F, bc, bp = sp.symbols("M m l g F b_c b_p", positive=True)
    p = sp.Function("p")(t)
    th = sp.Function("theta")(t)
    xc = p + l * sp.sin(th)
    yc = l * sp.cos(th)
    T = (
        sp.Rational(1, 2) * M * p.diff(t) ** 2
        + sp.Rational(1, 2) * m * (xc.diff(t) ** 2 + yc.diff(t) ** 2)
        + sp.Rational(1, 2) * (m * l**2 / 3) * th.diff(t) ** 2
    )
    V = m * g * yc
    L = T - V
    Q = {p: F - bc * p.diff(t), th: -bp * th.diff(t)}
    eqs = [sp.diff(L.diff(q.diff(t)), t) - L.diff(q) - Q[q] for q in (p, th)]
    pdd, thdd = sp.symbols("pdd thdd")
    pd, thd, pp, thp = sp.symbols("pd thd pp thp")
    subs = {p.diff(t, 2): pdd, th.diff(t, 2): thdd}
    eqs = [e.subs(subs) for e in eqs]
    subs2 = {p.diff(t): pd, th.diff(t): thd}
    eqs = [e.subs(subs2).subs({p: pp, th: thp}) for e in eqs]
    sol = sp.solve(eqs, [pdd, thdd], dict=True)[0]
    args = (pp, pd, thp, thd, F, M, m, l, g, bc, bp)
    return sp.lambdify(args, [sol[pdd], sol[thdd]], "numpy")


def test_dynamics_match_symbolic_lagrangian():
    acc = _lagrangian_accelerations()
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.uniform([-2, -3, -3.0, -5], [2, 3, 3.0, 5])
        F = rng.uniform(-20, 20)
        M, m, l, g = rng.uniform([0.5, 0.05, 0.2, 9.0], [2.0, 0.5, 1.0, 10.0])
        bc, bp = rng.uniform(0, 0.5, size=2)
        params = CartPoleParams(M=M, m=m, l=l, g=g, b_c=bc, b_p=bp)
        got = np.asarray(cart_pole_dynamics(params, jnp.asarray(x), F))
        want = acc(*x, F, M, m, l, g, bc, bp)
        np.testing.assert_allclose(got[[0, 2]], x[[1, 3]], rtol=0, atol=0)
        np.testing.assert_allclose(got[[1, 3]], want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("theta0", [0.3, 1.2, 3.0])
def test_uncontrolled_plant_conserves_energy(theta0):
    """RK4 at 1 ms has local error O(dt⁵); over 5 s the relative energy drift stays < 1e-9
    (including swings through the downward position)."""
    params = CartPoleParams()
    x0 = jnp.array([0.1, 0.2, theta0, 0.5])

    def step(x, _):
        x = rk4_step(lambda t, x, c: cart_pole_dynamics(params, x, 0.0), 0.0, x, 1e-3)
        return x, total_energy(params, x)

    _, energies = jax.lax.scan(step, x0, None, length=5000)
    e0 = total_energy(params, x0)
    drift = np.max(np.abs(np.asarray(energies) - float(e0))) / abs(float(e0))
    assert drift < 1e-9


def test_friction_dissipates_energy():
    params = CartPoleParams(b_c=0.2, b_p=0.05)
    x = jnp.array([0.0, 0.5, 0.8, -0.3])
    dE = jax.jvp(lambda x: total_energy(params, x), (x,), (cart_pole_dynamics(params, x, 0.0),))[1]
    # Power balance: dE/dt = −b_c ṗ² − b_p θ̇².
    np.testing.assert_allclose(dE, -0.2 * 0.5**2 - 0.05 * 0.3**2, rtol=1e-12)
