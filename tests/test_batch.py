"""Batches: sampler, streaming metrics, vmap vs single runs, divergence (sharded over host
devices = one device: tests/test_host_devices.py)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsmc_jax import (
    BSMC,
    ScenarioRanges,
    load_ranges,
    metric_columns,
    parse_ranges,
    sample_scenarios,
    simulate,
    simulate_batch,
    summarize,
    trajectory_metrics,
)
from bsmc_jax.metrics.streaming import segment_length

T, DT = 12.0, 1e-2
RANGES = ScenarioRanges(t_on=(3.0, 6.0), duration=(1.0, 3.0), p0=(-0.02, 0.02))


@pytest.fixture(scope="module")
def scenarios():
    return sample_scenarios(jax.random.key(0), 6, RANGES)


@pytest.fixture(scope="module")
def batch(scenarios):
    return simulate_batch(BSMC(), scenarios, T=T, dt=DT, chunk=4, record=[1, 4], decimate=1)


def _leaves(tree):
    return [np.asarray(v) for v in jax.tree.leaves(tree)]


def test_streaming_metrics_equal_stored_trajectory_metrics(scenarios, batch):
    """Each scenario's streamed metrics (vmapped, chunked, padded) equal the metrics computed
    from the stored trajectory of that scenario simulated on its own."""
    names = list(metric_columns(batch.metrics))
    for i in range(6):
        sc = jax.tree.map(lambda a, i=i: a[i], scenarios)
        traj = simulate(BSMC(), sc, T=T, dt=DT)
        ref = metric_columns(
            jax.tree.map(lambda a: np.asarray(a)[None], trajectory_metrics(traj, sc))
        )
        for name in names:
            np.testing.assert_allclose(
                metric_columns(batch.metrics)[name][i],
                ref[name][0],
                rtol=1e-10,
                atol=1e-12,
                err_msg=f"scenario {i}: {name}",
            )
        assert bool(batch.diverged[i]) == bool(traj.diverged)
        np.testing.assert_allclose(batch.max_abs_u_demand[i], traj.max_abs_u_demand, rtol=1e-12)
    # The rise-time branch for a cart starting at rest (re-simulated segment) was exercised.
    cart = metric_columns(batch.metrics)
    assert np.any(np.abs(np.asarray(scenarios.x0)[:, 0]) < 0.1 * cart["cart.peak_abs"])


def test_recorded_trajectories_are_the_single_runs(scenarios, batch):
    assert list(batch.trajectory_ids) == [1, 4]
    for j, i in enumerate([1, 4]):
        sc = jax.tree.map(lambda a, i=i: a[i], scenarios)
        traj = simulate(BSMC(), sc, T=T, dt=DT)
        np.testing.assert_allclose(batch.trajectories.x[j], traj.x, rtol=1e-12, atol=1e-12)


def test_same_seed_same_batch_and_other_seed_differs():
    a = sample_scenarios(jax.random.key(3), 50)
    b = sample_scenarios(jax.random.key(3), 50)
    c = sample_scenarios(jax.random.key(4), 50)
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(np.asarray(a.x0), np.asarray(c.x0))


def test_samples_respect_ranges():
    r = ScenarioRanges(theta0=(0.1, 0.2), amplitude=(0.3, 0.3), M_scale=(0.9, 1.1))
    s = sample_scenarios(jax.random.key(0), 500, r)
    th = np.asarray(s.x0)[:, 2]
    assert th.min() >= 0.1 and th.max() <= 0.2 and th.std() > 0.02
    np.testing.assert_allclose(s.amplitude, 0.3)
    assert np.all(np.asarray(s.t_off) >= np.asarray(s.t_on))
    assert (
        0.9 <= np.asarray(s.errors["M_scale"]).min()
        and np.asarray(s.errors["M_scale"]).max() <= 1.1
    )


def test_default_ranges_contain_the_paper_case():
    r = ScenarioRanges()
    assert r.amplitude[0] <= 0.3 <= r.amplitude[1] and r.omega[0] <= 1.0 <= r.omega[1]
    assert r.theta0[0] <= -0.6 and r.theta0[1] >= 0.6 and r.t_on[0] <= 20 <= r.t_on[1]
    assert r.M_scale == (0.8, 1.2) and r.l_scale == (0.8, 1.2)


def test_unstable_scenarios_are_reported_and_statistics_stay_finite(scenarios):
    first = jax.tree.map(lambda a: np.asarray(a)[0], scenarios)
    wild = dataclasses.replace(
        first, x0=np.array([0.0, 0.0, 0.2, 0.0]), amplitude=900.0, omega=3.0, t_on=0.0
    )
    mixed = jax.tree.map(
        lambda a, w: np.concatenate([np.asarray(a)[:3], np.asarray(w)[None]]), scenarios, wild
    )
    res = simulate_batch(BSMC(), mixed, T=T, dt=DT)
    assert list(res.diverged) == [False, False, False, True]
    assert np.isfinite(res.t_diverged[3]) and not res.success[3]
    s = summarize(res, mixed, worst=2)
    assert s["n_diverged"] == 1 and s["worst"][0]["id"] == 3
    text = json.dumps(s, allow_nan=False)  # no NaN anywhere in the summary
    assert "NaN" not in text
    st = s["metrics"]["pendulum.settling_time"]
    assert st["count"] == 3 and np.isfinite(st["mean"])


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"theta0": [0.5, -0.5]}, "theta0.*low 0.5 > high -0.5"),
        ({"noise_theta": [-0.1, 0.1]}, "noise_theta.*>= 0"),
        ({"theta0": [-1.6, 0.2]}, "theta0.*π/2"),
        ({"thetta0": [0, 1]}, "unknown range 'thetta0'"),
        ({"M_scale": [0.0, 1.0]}, "M_scale.*> 0"),
        ({"amplitude": [0, "x"]}, "amplitude.*finite"),
        ({"amplitude": 1.0}, "amplitude.*pair"),
        ([1, 2], "top level"),
    ],
)
def test_bad_ranges_name_the_field(doc, match):
    with pytest.raises(ValueError, match=match):
        parse_ranges(doc)


def test_ranges_file_round_trip(tmp_path):
    r = ScenarioRanges(theta0=(-0.3, 0.3))
    path = tmp_path / "r.json"
    path.write_text(json.dumps(r.to_json()))
    assert load_ranges(path) == r
    path.write_text('{"theta0": [NaN, 1]}')
    with pytest.raises(ValueError, match="finite"):
        load_ranges(path)


def test_bad_batch_settings():
    sc = sample_scenarios(jax.random.key(0), 3)
    with pytest.raises(ValueError, match="n must be"):
        sample_scenarios(jax.random.key(0), 0)
    with pytest.raises(ValueError, match="chunk"):
        simulate_batch(BSMC(), sc, T=1.0, dt=0.1, chunk=0)
    with pytest.raises(ValueError, match="record"):
        simulate_batch(BSMC(), sc, T=1.0, dt=0.1, record=[5])
    assert jnp.asarray(sc.x0).shape == (3, 4)


def test_default_chunks_are_balanced_and_waste_little_padding():
    from bsmc_jax.sim.batch import CHUNK_PER_DEVICE, chunk_size

    assert chunk_size(10_000, 2) == 2_000  # 5 chunks of 2 000, not 5 of 2 048
    for B in (1, 7, 999, 1_000, 2_048, 2_049, 4_097, 10_000, 123_457):
        for n_dev in (1, 2, 3, 8):
            c = chunk_size(B, n_dev)
            cap = CHUNK_PER_DEVICE * n_dev
            fewest = -(-B // cap)  # the fewest chunks of at most `cap` scenarios
            n_chunks = -(-B // c)
            assert c % n_dev == 0 and c <= max(cap, n_dev), (B, n_dev, c)
            assert n_chunks == fewest, (B, n_dev, c)
            assert n_chunks * c - B < n_dev * n_chunks, (B, n_dev, c)  # padding per chunk < n_dev
    # An explicit chunk is kept (rounded up to a multiple of the devices).
    assert chunk_size(10_000, 2, 1_001) == 1_002 and chunk_size(500, 2, 1_000) == 500


def _assert_equal_to_single_runs(got: dict, sc, T1: float, dt: float, labels: list[str]):
    """Each scenario's batch metrics (``got``, by column) equal those of its own stored
    trajectory."""
    for i, label in enumerate(labels):
        one = jax.tree.map(lambda a, i=i: a[i], sc)
        traj = simulate(BSMC(), one, T=T1, dt=dt)
        ref = metric_columns(
            jax.tree.map(lambda a: np.asarray(a)[None], trajectory_metrics(traj, one))
        )
        for name, values in got.items():
            np.testing.assert_allclose(
                values[i], ref[name][0], rtol=1e-10, atol=1e-12, err_msg=f"{label}: {name}"
            )


@pytest.mark.parametrize("T1", [0.05, 1.013, 3.0])
def test_first_times_found_after_the_scan_equal_the_stored_trajectorys(T1):
    """Rise and peak times are found after the scan, each in the one segment re-simulated from
    its checkpoint: check them against the metrics of each stored trajectory where the
    response is still rising at the end (the peak is the final sample), where a displaced
    start never changes sign or never falls to 10 % (NaN), and where it does."""
    dt = 1e-3
    rng = ScenarioRanges(t_on=(0.0, 1.0), duration=(0.2, 1.0), p0=(-0.05, 0.05))
    sc = sample_scenarios(jax.random.key(11), 8, rng)
    got = metric_columns(simulate_batch(BSMC(), sc, T=T1, dt=dt).metrics)
    _assert_equal_to_single_runs(got, sc, T1, dt, [f"T {T1}"] * 8)
    peaks = np.concatenate([got[f"{o}.peak_time"] for o in ("pendulum", "cart")])
    rises = np.concatenate([got[f"{o}.rise_time"] for o in ("pendulum", "cart")])
    assert np.any(np.isnan(peaks)) and np.any(np.isfinite(peaks))
    assert np.any(np.isnan(rises)) and np.any(np.isfinite(rises))
    if T1 == 0.05:  # the cart, at rest at first, still moving away at the end
        assert np.any(np.isclose(got["cart.peak_time"], T1, rtol=0, atol=1e-12))


def test_transient_window_ending_anywhere_is_recovered_exactly():
    """The transient and disturbance windows share their running quantities, and the
    transient window's final values come from re-simulating the segment it ended in: check
    it where that segment is the first (t_on = 0, a disturbance from the start), the last
    (t_on ≥ T: no disturbance window), the shorter last one (N not a multiple of the segment
    length), on a segment boundary and just before one, and with t_off = t_on, against the
    metrics of each stored trajectory."""
    T1, dt = 1.013, 1e-3
    C = segment_length(1013, 2)  # 1 013 steps: segments of C, the last one shorter
    assert 1013 % C and C > 2, C
    edge, last = 2 * C * dt, (1013 // C * C + 1) * dt  # a segment boundary; in the last one
    sc = sample_scenarios(jax.random.key(3), 7, RANGES)
    t_on = np.array([0.0, 5.0, 0.5, T1, edge, edge - 1e-7, last])
    t_off = np.maximum(np.asarray(sc.t_off), t_on)
    t_off[1], t_off[2] = 6.0, 0.5
    sc = dataclasses.replace(sc, t_on=jnp.asarray(t_on), t_off=jnp.asarray(t_off))
    batch = simulate_batch(BSMC(), sc, T=T1, dt=dt, chunk=8)
    got = metric_columns(batch.metrics)
    _assert_equal_to_single_runs(got, sc, T1, dt, [f"t_on {v}" for v in t_on])
    # The windows were as intended: no transient window at t_on = 0, no disturbance one at 5 s.
    assert np.isnan(got["cart.overshoot"][0]) and not np.isnan(got["cart_disturbance.overshoot"][0])
    assert not np.isnan(got["cart.overshoot"][1]) and np.isnan(got["cart_disturbance.overshoot"][1])
