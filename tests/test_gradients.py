"""Gradients of a trajectory cost with respect to all eight gains against central
finite differences in float64. A `stop_gradient` used to freeze θ2 would fail this test."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsmc_jax import BSMC, Gains, paper_scenario, simulate
from bsmc_jax.control.bsmc import generated_law

T, DT = 2.0, 1e-2
SCEN = paper_scenario(0.4, disturbance="none")


def _cost(variant):
    def cost(theta):
        gains = Gains(eta=theta[:4], gamma=theta[4:])
        traj = simulate(BSMC(gains=gains, variant=variant), SCEN, T=T, dt=DT)
        p, th = traj.x[:, 0], traj.x[:, 2]
        return jnp.sum(traj.t * (p**2 + th**2)) * DT + 0.01 * jnp.sum(traj.u**2) * DT

    return cost


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["paper", "exact"])
def test_gain_gradient_matches_central_differences(variant):
    theta0 = jnp.concatenate([Gains().eta, jnp.array([0.05, 0.08, 0.03, 0.1])])
    cost = _cost(variant)
    vg = jax.jit(jax.value_and_grad(cost))
    value, grad = vg(theta0)
    f = lambda theta: vg(theta)[0]  # noqa: E731  (the differences reuse the one compiled program)
    h = 1e-5
    points = [theta0 + s * h * e for e in jnp.eye(8) for s in (1.0, -1.0)]

    def costs() -> np.ndarray:
        return np.array([float(f(p)) for p in points]).reshape(8, 2)

    c = costs()
    fd, grad = (c[:, 0] - c[:, 1]) / (2 * h), np.asarray(grad)
    assert np.all(np.isfinite(grad)) and float(value) > 0
    rel = np.abs(grad - fd) / np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
    if np.max(rel) > 1e-5:
        # Say whether the one compiled program gives the same costs a second time, and whether
        # a program compiled afresh (every cache cleared) does (a run of the whole suite once
        # failed here with some costs far off; alone it passes), with the process's settings.
        again = costs()
        same = "the same" if np.array_equal(c, again) else f"different: {again.tolist()}"
        jax.clear_caches()
        jax.config.update("jax_enable_compilation_cache", False)  # (the run's, conftest.py)
        try:
            fresh_value = float(jax.jit(cost)(theta0))
        finally:
            jax.config.update("jax_enable_compilation_cache", True)
        settings = {
            "x64": jax.config.jax_enable_x64,
            "XLA_FLAGS": os.environ.get("XLA_FLAGS"),
            "devices": jax.device_count(),
            "closed form": generated_law(BSMC(variant=variant)) is not None,
        }
        raise AssertionError(
            f"rel {rel}, grad {grad}, fd {fd}; costs at theta0 ± h·e_i {c.tolist()}, "
            f"value {float(value)!r}; evaluated again: {same}; compiled afresh: "
            f"{fresh_value!r}; {settings}"
        )
