"""Baseline controllers (issue 5): LQR and conventional SMC behind the BSMC interface."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bsmc_jax import (
    LQR,
    SMC,
    CartPole,
    CartPoleParams,
    linearize,
    lqr_gain,
    paper_scenario,
    sample_scenarios,
    simulate,
    simulate_batch,
    smc_surface,
    trajectory_metrics,
)

LQR_Q, LQR_R = CartPole.lqr_q, CartPole.lqr_r


@pytest.mark.parametrize(
    "params", [CartPoleParams(), CartPoleParams(M=2.0, l=0.3, b_c=0.1, b_p=0.01)]
)
def test_linearisation_equals_the_closed_form(params):
    """``linearize`` (AD of the plant) against the linearisation derived by hand (on purpose
    independent of the library's code)::

        ρ0 = 4/3 (M+m) − m
        p̈ ≈ (4/3 (u − b_c ṗ) − m g θ + b_p θ̇ / l) / ρ0
        θ̈ ≈ ((M+m) (g θ − b_p θ̇ / (m l)) − (u − b_c ṗ)) / (l ρ0)
    """
    A, B = linearize(CartPole(params))
    M, m, l, g = (float(v) for v in (params.M, params.m, params.l, params.g))
    b_c, b_p = float(params.b_c), float(params.b_p)
    r0 = 4.0 / 3.0 * (M + m) - m
    A_ref = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -4.0 / 3.0 * b_c / r0, -m * g / r0, b_p / (l * r0)],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, b_c / (l * r0), (M + m) * g / (l * r0), -(M + m) * b_p / (m * l * l * r0)],
        ]
    )
    B_ref = np.array([[0.0], [4.0 / 3.0 / r0], [0.0], [-1.0 / (l * r0)]])
    np.testing.assert_allclose(A, A_ref, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(B, B_ref, rtol=1e-13, atol=1e-14)


def test_lqr_gain_matches_scipy_and_python_control():
    import control
    from scipy.linalg import solve_continuous_are

    A, B = linearize()
    Q, R = np.diag(LQR_Q), np.array([[LQR_R]])
    P = solve_continuous_are(A, B, Q, R)
    K_ref = (np.linalg.solve(R, B.T @ P)).ravel()
    np.testing.assert_allclose(lqr_gain(), K_ref, rtol=1e-10)
    K_ctl, _, _ = control.lqr(A, B, Q, R)
    np.testing.assert_allclose(lqr_gain(), np.asarray(K_ctl).ravel(), rtol=1e-10)
    assert np.all(np.linalg.eigvals(A - B @ lqr_gain()[None]).real < 0)


def test_smc_surface_has_stable_sliding_dynamics():
    A, B = linearize()
    c = smc_surface()
    assert c[3] == 1.0
    A_eq = A - B @ np.linalg.solve((c @ B).reshape(1, 1), (c @ A).reshape(1, 4))
    eig = np.sort_complex(np.linalg.eigvals(A_eq))
    assert np.sum(np.abs(eig) < 1e-9) == 1  # the σ direction itself
    assert np.all(eig[np.abs(eig) > 1e-9].real < 0)


@pytest.mark.parametrize(
    "ctrl", [LQR(), SMC(), SMC(switching="tanh")], ids=["lqr", "smc", "smc-tanh"]
)
def test_baselines_stabilise_the_nominal_plant_from_0_2(ctrl):
    traj = simulate(ctrl, paper_scenario(0.2, disturbance="none"), T=20.0, dt=1e-3)
    assert not bool(traj.diverged)
    assert np.max(np.abs(np.asarray(traj.x[-1]))) < 5e-3
    m = trajectory_metrics(traj, paper_scenario(0.2, disturbance="none"))
    assert np.isfinite(m["pendulum"].settling_time) and np.isfinite(m["cart"].settling_time)


@pytest.mark.slow
def test_every_controller_runs_through_simulate_batch_and_the_metrics():
    """The baselines as BSMC runs there (BSMC's own check, on more metrics:
    tests/test_batch.py::test_streaming_metrics_equal_stored_trajectory_metrics)."""
    scen = sample_scenarios(jax.random.key(3), 4)
    for ctrl in (LQR(), SMC()):
        res = simulate_batch(ctrl, scen, T=4.0, dt=1e-2, chunk=4)
        assert res.diverged.shape == (4,)
        # Streamed metrics equal the metrics of the stored single runs.
        one = jax.tree.map(lambda a: a[1], scen)
        m = trajectory_metrics(simulate(ctrl, one, T=4.0, dt=1e-2), one)
        np.testing.assert_allclose(res.metrics.input.energy[1], m.input.energy, rtol=1e-10)
        np.testing.assert_allclose(
            res.metrics["pendulum"].peak_abs[1], m["pendulum"].peak_abs, rtol=1e-10
        )
