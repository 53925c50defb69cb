"""Test configuration: float64 everywhere (the library itself never changes JAX's config)."""

import os

import jax

from bsmc_jax.cli.common import configure_cpu_loops

jax.config.update("jax_enable_x64", True)

# The tests run the loops as the CLI compiles them (one function per loop); set before JAX
# starts its backend. Subprocess tests inherit it unless they set $XLA_FLAGS themselves.
configure_cpu_loops()

# In-process CLI calls (bsmc_jax._cli.main) must not write JAX's compilation cache into the
# user's home; subprocess tests set their own folder.
os.environ.setdefault("BSMC_CACHE_DIR", "off")
