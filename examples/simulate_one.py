"""Simulate the cart-pendulum once under BSMC and print its response metrics.

Run: python examples/simulate_one.py
"""

import jax

jax.config.update("jax_enable_x64", True)  # float64, as the command line uses

from bsmc_jax import BSMC, Gains, paper_scenario, simulate, trajectory_metrics  # noqa: E402

ctrl = BSMC(gains=Gains(), epsilon=0.01)  # the paper's Table 1 gains
scenario = paper_scenario(theta0=0.5)  # rod at 0.5 rad; 0.3 cos t N on [20, 30] s
traj = simulate(ctrl, scenario, T=30.0, dt=1e-3)  # RK4, law sampled every step
m = trajectory_metrics(traj, scenario)

print(f"status: {int(traj.status)} (0 = ok), diverged: {bool(traj.diverged)}")
print(f"rod angle settles in {float(m['pendulum'].settling_time):.2f} s")
print(f"cart position settles in {float(m['cart'].settling_time):.2f} s")
print(f"control energy {float(m.input.energy):.2f} N²·s, max |u| {float(m.input.max_abs_u):.2f} N")


# Gradients flow through the whole simulation: d(settling-like cost)/d(eta).
def cost(eta):
    tr = simulate(BSMC(gains=Gains(eta=eta)), scenario, T=5.0, dt=1e-2)
    return (tr.t * (tr.x[:, 0] ** 2 + tr.x[:, 2] ** 2)).sum() * 1e-2


print("d cost / d eta =", jax.grad(cost)(Gains().eta))
