"""Load a gains file (constant or scheduled gains) and simulate with it.

Run: python examples/reuse_gains_file.py [GAINS.json]   (default: docs/crane_gains.json)
"""

import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

from bsmc_jax import BSMC, Limits, Scenario, load_gains_file, simulate  # noqa: E402

path = sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent.parent / "docs/crane_gains.json"
spec = load_gains_file(path)  # validated; a bad file raises GainsFileError naming the field
ctrl = BSMC(
    gains=spec.gains,
    epsilon=spec.epsilon,
    system=spec.plant,
    variant=spec.variant,
    switching=spec.switching,
)
scenario = Scenario.default_for(spec.plant)
traj = simulate(ctrl, scenario, T=10.0, limits=Limits(u_max=spec.u_max))
print(f"{spec.system}: gains from {path}, u_max = {spec.u_max:g} {spec.plant.input_unit}")
print("final state:", traj.x[-1].round(5), "diverged:", bool(traj.diverged))
