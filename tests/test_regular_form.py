"""Regular form: round trip, and ÿ independent of u."""

import jax
import jax.numpy as jnp
import numpy as np

from bsmc_jax import CartPole, CartPoleParams, cart_pole_dynamics

RNG = np.random.default_rng(1)
STATES = RNG.uniform([-3, -3, -1.5, -6], [3, 3, 1.5, 6], size=(200, 4))


def test_round_trip():
    rf = CartPole()
    back = jax.vmap(lambda x: rf.from_regular(rf.to_regular(x)))(jnp.asarray(STATES))
    np.testing.assert_allclose(back, STATES, rtol=0, atol=1e-12)
    xi = jax.vmap(rf.to_regular)(jnp.asarray(STATES))
    again = jax.vmap(lambda v: rf.to_regular(rf.from_regular(v)))(xi)
    np.testing.assert_allclose(again, xi, rtol=1e-13, atol=1e-11)


def _regular_rates(params, x, u):
    """ξ̇ through the physical plant: d/dt to_regular(x(t)) by the chain rule (jvp)."""
    rf = CartPole(params)
    return jax.jvp(rf.to_regular, (x,), (cart_pole_dynamics(params, x, u),))[1]


def test_y_ddot_is_independent_of_u_and_matches_the_regular_form():
    params = CartPoleParams()
    rf = CartPole(params)
    for x in STATES[:50]:
        x = jnp.asarray(x)
        xi = rf.to_regular(x)
        rates = [_regular_rates(params, x, u) for u in (-30.0, 0.0, 17.0)]
        for r in rates[1:]:
            np.testing.assert_allclose(r[1], rates[0][1], rtol=1e-12, atol=1e-10)
        theta, theta_dot = x[2], x[3]
        # ẏ2 = Γ1 tanθ1, θ̇2 = Γ2 + Υ2 U with U = u + m l θ̇² sinθ.
        np.testing.assert_allclose(
            rates[0][1], rf.Gamma1(theta, theta_dot) * jnp.tan(theta), rtol=1e-12, atol=1e-10
        )
        u = 17.0
        U = u + params.m * params.l * theta_dot**2 * jnp.sin(theta)
        np.testing.assert_allclose(
            rates[2][3], rf.Gamma2(theta) + rf.Upsilon2(theta) * U, rtol=1e-12, atol=1e-10
        )
        # The same ξ̇ comes from the regular-form interface (drift + input direction).
        U_of_u = u - float(rf.input_from_U(xi, 0.0))
        np.testing.assert_allclose(
            rates[2], rf.drift(xi) + rf.input_direction(xi) * U_of_u, rtol=1e-11, atol=1e-10
        )


def test_paper_sign_typo_would_break_the_regular_form():
    """With the paper's printed −(4/3)U in p̈, ÿ would depend on u: the test above has teeth."""

    def typo_dynamics(params, x, u):
        good = cart_pole_dynamics(params, x, u)
        r = 4 / 3 * (params.M + params.m) - params.m * jnp.cos(x[2]) ** 2
        U = u + params.m * params.l * x[3] ** 2 * jnp.sin(x[2])
        return good.at[1].add(-2 * (4 / 3) * U / r)

    params = CartPoleParams()
    rf = CartPole(params)
    x = jnp.array([0.0, 0.0, 0.3, 0.1])
    a = jax.jvp(rf.to_regular, (x,), (typo_dynamics(params, x, 0.0),))[1][1]
    b = jax.jvp(rf.to_regular, (x,), (typo_dynamics(params, x, 10.0),))[1][1]
    assert abs(float(a - b)) > 1.0


def test_deltas_enter_the_regular_form_as_specified():
    """δ2 adds to ẏ2 and δ4 to θ̇2, through the physical plant's p̈, θ̈."""
    params = CartPoleParams()
    rf = CartPole(params)
    for x in STATES[:20]:
        x = jnp.asarray(x)

        def rates(d2, d4, x=x):
            xdot = cart_pole_dynamics(params, x, 3.0, d2, d4)
            return jax.jvp(rf.to_regular, (x,), (xdot,))[1]

        base = rates(0.0, 0.0)
        np.testing.assert_allclose(rates(0.7, 0.0) - base, [0, 0.7, 0, 0], atol=1e-11)
        np.testing.assert_allclose(rates(0.0, -1.3) - base, [0, 0, 0, -1.3], atol=1e-11)
