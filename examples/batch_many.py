"""Simulate a batch of sampled scenarios (metrics only, O(batch) memory) and summarise it.

Run: python examples/batch_many.py
"""

import jax

jax.config.update("jax_enable_x64", True)

from bsmc_jax import (  # noqa: E402
    BSMC,
    Limits,
    ScenarioRanges,
    sample_scenarios,
    simulate_batch,
    summarize,
)

ranges = ScenarioRanges(theta0=(-0.4, 0.4))  # the default ranges, with a narrower θ0
scenarios = sample_scenarios(jax.random.key(0), 256, ranges)
result = simulate_batch(BSMC(), scenarios, T=12.0, dt=2e-3, limits=Limits(u_max=30.0))
s = summarize(result, scenarios)

print(f"{s['n']} scenarios: success {100 * s['success_rate']:.1f} %, diverged {s['n_diverged']}")
st = s["metrics"]["pendulum.settling_time"]
print(f"rod settling time [s]: mean {st['mean']:.2f}, p95 {st['p95']:.2f} ({st['count']} settled)")
print("worst scenario:", s["worst"][0]["id"], s["worst"][0]["status"])
