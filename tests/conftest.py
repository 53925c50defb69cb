"""Test configuration: float64 everywhere (the library itself never changes JAX's config)."""

import os

import jax

jax.config.update("jax_enable_x64", True)

# In-process CLI calls (bsmc_jax._cli.main) must not write JAX's compilation cache into the
# user's home; subprocess tests set their own folder.
os.environ.setdefault("BSMC_CACHE_DIR", "off")
