"""The generated closed-form laws: the committed file is the generator's output, and each law
equals the automatic-differentiation law (the reference) in value and in gradient."""

import functools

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


@functools.cache
def _states(name: str) -> np.ndarray:
    """Random states inside 60 % of the law's domain (capped at ±1), and states along the
    system's default closed-loop trajectory."""
    system = get_system(name)
    rng = np.random.default_rng(7)
    lo = np.array([max(a, -1.0) for a, _ in system.domain])
    hi = np.array([min(b, 1.0) for _, b in system.domain])
    random = rng.uniform(0.6 * lo, 0.6 * hi, (400, 4))
    ctrl = BSMC.for_system(system, law="ad")
    traj = simulate(ctrl, Scenario.default_for(system), T=10.0, dt=1e-3)
    along = np.asarray(traj.x)[::25]
    return np.concatenate([random, along])


def _rel(a, b, floor):
    return np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.maximum(np.abs(np.asarray(b)), floor))


@pytest.mark.parametrize("name,variant", CASES)
def test_generated_law_equals_the_ad_law_in_value_and_gradient(name, variant):
    """``u``, ``s``, the ``U`` coefficient and ``∂u/∂(η, γ, ε, x)`` of the closed form equal
    those of the AD law, over random and trajectory states."""
    system = get_system(name)
    assert generated_law(BSMC.for_system(system, variant=variant)) is not None
    assert generated_law(BSMC.for_system(system, variant=variant, law="ad")) is None
    X = jnp.asarray(_states(name))
    g0 = Gains.for_system(system)
    theta0 = jnp.concatenate([jnp.asarray(g0.eta), jnp.asarray(g0.gamma), jnp.array([0.01])])

    def evaluate(law):
        def u(theta, x):
            c = BSMC.for_system(
                system,
                variant=variant,
                law=law,
                gains=Gains(eta=theta[:4], gamma=theta[4:8]),
                epsilon=theta[8],
            )
            out = c(x, 0.0)
            return out.u, (out.s, out.coeff)

        vg = jax.value_and_grad(u, argnums=(0, 1), has_aux=True)
        lowered = jax.jit(jax.vmap(vg, in_axes=(None, 0))).lower(theta0, X)
        # The reference compiled by XLA's older CPU emitters: 2.5x faster to compile (4.7 s
        # against 1.9 s for the AD law's program, measured), and a reference need not be
        # fast; the generated law is compiled as users run it.
        options = {"xla_cpu_use_fusion_emitters": False} if law == "ad" else None
        return lowered.compile(options)(theta0, X)

    ((uf, (sf, cf)), (gt_f, gx_f)) = evaluate("auto")
    ((ur, (sr, cr)), (gt_r, gx_r)) = evaluate("ad")
    scale = np.median(np.abs(np.asarray(ur)))
    assert _rel(uf, ur, 1e-3 * scale) <= 1e-10
    # s and the coefficient: relative to each entry, or for entries below a millionth of
    # their column's largest to that millionth — along a trajectory s4 = z2 - θ2* cancels
    # terms of order one down to ~1e-5, where the two laws' roundings (~5e-15, and they
    # differ from one CPU to another) are 5e-10 of the entry.
    assert _rel(sf, sr, 1e-6 * np.max(np.abs(np.asarray(sr)), axis=0)) <= 1e-10
    assert _rel(cf, cr, 1e-6 * np.max(np.abs(np.asarray(cr)), axis=0)) <= 1e-10
    # gradients: relative to each entry, or for entries below 1 % of their column's largest
    # (where the rounding of larger terms that cancel dominates) to 1 % of that largest;
    # e.g. ∂u/∂γ4 is proportional to tanh(s4/ε) and inherits s4's relative error above
    floor_t = 1e-2 * np.max(np.abs(np.asarray(gt_r)), axis=0)
    floor_x = 1e-2 * np.max(np.abs(np.asarray(gx_r)), axis=0)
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
