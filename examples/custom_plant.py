"""A custom plant: the cart-pendulum with Coulomb friction on the cart, which the controller
does not know. A subclass of a system changes its model; the law then runs on automatic
differentiation (no generated closed form applies to a subclass).

Run: python examples/custom_plant.py
"""

import dataclasses

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

from bsmc_jax import BSMC, CartPole, paper_scenario, simulate, trajectory_metrics  # noqa: E402


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CoulombCartPole(CartPole):
    """The cart-pendulum with a smoothed Coulomb friction force ``−F_c tanh(ṗ / v_s)``."""

    friction: float = 0.05  # F_c [N]

    def dynamics(self, x, force, delta2=0.0, delta4=0.0):
        drag = self.friction * jnp.tanh(x[1] / 0.01)
        return super().dynamics(x, force - drag, delta2, delta4)


scenario = paper_scenario(theta0=0.3)
for plant in (CartPole(), CoulombCartPole(friction=0.05)):
    traj = simulate(BSMC(), scenario, T=20.0, plant=plant)
    m = trajectory_metrics(traj, scenario)
    print(
        f"{type(plant).__name__:>16}: rod settles in {float(m['pendulum'].settling_time):.2f} s, "
        f"cart in {float(m['cart'].settling_time):.2f} s"
    )
