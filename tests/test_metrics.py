"""Response metrics: the step-response identity against python-control, and
hand-checkable signals for the other branches."""

import control
import numpy as np
import pytest

from bsmc_jax import (
    BSMC,
    input_metrics,
    paper_scenario,
    signal_metrics,
    simulate,
    trajectory_metrics,
)


@pytest.mark.parametrize("zeta, wn", [(0.2, 2.0), (0.5, 1.0), (0.7, 3.0)])
def test_step_response_identity_with_python_control(zeta, wn):
    sys = control.tf([wn**2], [1.0, 2 * zeta * wn, wn**2])
    t = np.linspace(0.0, 30.0 / (zeta * wn), 20001)
    _, y = control.step_response(sys, T=t)
    info = control.step_info(y, timepts=t, final_output=1.0)
    m = signal_metrics(t, 1.0 - y)
    np.testing.assert_allclose(m.rise_time, info["RiseTime"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.settling_time, info["SettlingTime"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.peak_time, info["PeakTime"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(-100.0 * m.undershoot, info["Overshoot"], rtol=1e-10)


def test_start_at_rest_branch_on_an_analytic_pulse():
    """e(t) = t e^{−t}: peak 1/e at t = 1; 10 %/90 % crossings solve t e^{−t} = c/e."""
    t = np.linspace(0.0, 20.0, 200001)
    e = t * np.exp(-t)
    m = signal_metrics(t, e, band=1e-3)
    from scipy.optimize import brentq

    t10 = brentq(lambda s: s * np.exp(-s) - 0.1 / np.e, 0.0, 1.0)
    t90 = brentq(lambda s: s * np.exp(-s) - 0.9 / np.e, 0.0, 1.0)
    ts = brentq(lambda s: s * np.exp(-s) - 1e-3, 1.0, 20.0)
    dt = t[1] - t[0]
    np.testing.assert_allclose(m.peak_time, 1.0, atol=dt)
    np.testing.assert_allclose(m.rise_time, t90 - t10, atol=2 * dt)
    np.testing.assert_allclose(m.settling_time, ts, atol=2 * dt)
    np.testing.assert_allclose(m.overshoot, 1 / np.e, rtol=1e-9)
    assert float(m.undershoot) == 0.0


def test_not_settled_and_no_sign_change_give_nan():
    t = np.linspace(0.0, 10.0, 1001)
    m = signal_metrics(t, np.exp(-0.1 * t))  # decays, never crosses zero, ends at 0.37
    assert np.isnan(float(m.settling_time))
    assert np.isnan(float(m.peak_time))
    m = signal_metrics(t, np.zeros_like(t))
    assert float(m.settling_time) == 0.0


def test_window_restricts_samples_and_times_start_at_window():
    t = np.linspace(0.0, 10.0, 1001)
    e = np.where(t < 5.0, 3.0, np.exp(-(t - 5.0)))
    m = signal_metrics(t, e, window=t >= 5.0)
    full = signal_metrics(t[t >= 5.0] - 5.0, e[t >= 5.0])
    for a, b in zip(m, full, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    empty = signal_metrics(t, e, window=t > 99.0)
    assert all(np.isnan(float(v)) for v in empty)


def test_input_metrics_by_hand():
    u = np.array([1.0, -2.0, 2.0, 0.5])
    m = input_metrics(u, 0.1)
    np.testing.assert_allclose(m.energy, (1 + 4 + 4 + 0.25) * 0.1)
    np.testing.assert_allclose(m.max_abs_u, 2.0)
    np.testing.assert_allclose(m.total_variation, 3 + 4 + 1.5)


def test_trajectory_metrics_use_the_force_windows():
    scen = paper_scenario(0.5)
    traj = simulate(BSMC(), scen, T=40.0, dt=1e-2)
    m = trajectory_metrics(traj, scen)
    t = np.asarray(traj.t)
    th = np.asarray(traj.x[:, 2])
    transient = signal_metrics(t[t < 20], th[t < 20])
    np.testing.assert_allclose(m["pendulum"].settling_time, transient.settling_time)
    np.testing.assert_allclose(m.disturbance_of("pendulum").peak_abs, np.max(np.abs(th[t >= 20])))
    np.testing.assert_allclose(m.input.energy, np.sum(np.asarray(traj.u[:-1]) ** 2) * 1e-2)
    assert float(m["pendulum"].overshoot) == pytest.approx(0.5)
    assert 0 < float(m["pendulum"].settling_time) < 20
