"""The generated closed-form laws: the committed file is the generator's output, and each law
equals the automatic-differentiation law (the reference) in value and in gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsmc_jax import BSMC, SYSTEMS, Gains, Scenario, get_system, simulate
from bsmc_jax.control import lawgen
from bsmc_jax.control.bsmc import generated_law

CASES = [(name, variant) for name in SYSTEMS for variant in ("paper", "exact")]


def test_committed_file_is_the_generators_output():
    assert lawgen.OUTPUT.read_text(encoding="utf-8") == lawgen.source(), (
        "bsmc_jax/control/generated_laws.py is stale: run python -m bsmc_jax.control.lawgen"
    )


def _states(system, n: int, rng) -> np.ndarray:
    """Random states inside 60 % of the law's domain (capped at ±1), and states along the
    system's default closed-loop trajectory."""
    lo = np.array([max(a, -1.0) for a, _ in system.domain])
    hi = np.array([min(b, 1.0) for _, b in system.domain])
    random = rng.uniform(0.6 * lo, 0.6 * hi, (n, 4))
    ctrl = BSMC.for_system(system, law="ad")
    traj = simulate(ctrl, Scenario.default_for(system), T=10.0, dt=1e-3)
    along = np.asarray(traj.x)[:: max(1, traj.x.shape[0] // n)]
    return np.concatenate([random, along])


def _rel(a, b, floor):
    return np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.maximum(np.abs(np.asarray(b)), floor))


@pytest.mark.parametrize("name,variant", CASES)
def test_generated_law_equals_the_ad_law(name, variant):
    system = get_system(name)
    fast = BSMC.for_system(system, variant=variant)
    ref = BSMC.for_system(system, variant=variant, law="ad")
    assert generated_law(fast) is not None and generated_law(ref) is None
    X = jnp.asarray(_states(system, 1000, np.random.default_rng(7)))

    def outs(c):
        o = jax.jit(jax.vmap(lambda x: c(x, 0.0)))(X)
        return o.u, o.s, o.coeff

    (uf, sf, cf), (ur, sr, cr) = outs(fast), outs(ref)
    scale = np.median(np.abs(np.asarray(ur)))
    assert _rel(uf, ur, 1e-3 * scale) <= 1e-10
    assert _rel(sf, sr, 1e-6) <= 1e-10
    assert _rel(cf, cr, 1e-6) <= 1e-10


@pytest.mark.parametrize("name,variant", CASES)
def test_generated_law_gradient_equals_the_ad_laws(name, variant):
    """∂u/∂(η, γ, ε, x) of the closed form equals that of the AD law."""
    system = get_system(name)
    X = jnp.asarray(_states(system, 100, np.random.default_rng(8)))
    g0 = Gains.for_system(system)
    theta0 = jnp.concatenate([jnp.asarray(g0.eta), jnp.asarray(g0.gamma), jnp.array([0.01])])

    def u_of(law):
        def u(theta, x):
            c = BSMC.for_system(
                system,
                variant=variant,
                law=law,
                gains=Gains(eta=theta[:4], gamma=theta[4:8]),
                epsilon=theta[8],
            )
            return c(x, 0.0).u

        return jax.jit(jax.vmap(jax.grad(u, argnums=(0, 1)), in_axes=(None, 0)))

    (gt_f, gx_f), (gt_r, gx_r) = u_of("auto")(theta0, X), u_of("ad")(theta0, X)
    # relative to each entry, or for entries far below their column's largest (where the
    # rounding of larger terms that cancel dominates) to 1e-3 of that largest value
    floor_t = 1e-3 * np.max(np.abs(np.asarray(gt_r)), axis=0)
    floor_x = 1e-3 * np.max(np.abs(np.asarray(gx_r)), axis=0)
    assert _rel(gt_f, gt_r, floor_t) <= 1e-10
    assert _rel(gx_f, gx_r, floor_x) <= 1e-10


def test_subclass_reference_and_other_switching_use_the_ad_law():
    class Changed(SYSTEMS["cart-pole"]):
        pass

    assert generated_law(BSMC(system=Changed())) is None
    assert generated_law(BSMC(switching="sat")) is None
    assert generated_law(BSMC(reference=lambda t: 0.1 * t)) is None
    with pytest.raises(ValueError, match="unknown law"):
        BSMC(law="fast")
