"""Tune the eight gains by gradient descent on a small batch and save a gains file.

A short run (a few seconds of tuning); ``bsmc tune`` does the same with larger defaults.

Run: python examples/tune_gains.py [OUT.json]
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)

from bsmc_jax import GainsFile, get_system, save_gains_file  # noqa: E402
from tuning.tuner import TuneConfig, tune  # noqa: E402

cfg = TuneConfig.for_system(
    "cart-pole", n_train=8, n_val=16, T=4.0, dt=1e-2, steps=6, val_every=3, lr=0.05
)
result = tune(cfg)
print(f"validation objective {result.history.val_cost[0]:.3f} -> {result.best_val_cost:.3f}")
print("tuned eta:", result.gains.eta.round(3), "gamma:", result.gains.gamma.round(4))

out = sys.argv[1] if len(sys.argv) > 1 else "example_gains.json"
save_gains_file(out, GainsFile.for_system(get_system("cart-pole"), gains=result.gains, u_max=30.0))
print("wrote", out)
