"""Test configuration: float64 everywhere (the library itself never changes JAX's config)."""

import os
import tempfile

import jax

jax.config.update("jax_enable_x64", True)

# In-process CLI calls (bsmc_jax._cli.main) must not write JAX's compilation cache into the
# user's home; subprocess tests set their own folder.
os.environ.setdefault("BSMC_CACHE_DIR", "off")

# Many tests compile the same programs (the tuner's step for one configuration, a simulation
# of one scenario shape): one compilation cache for the session's in-process JAX, in a
# temporary folder that both xdist workers share, so each program compiles once. Compiled
# results are identical with or without it.
_run = os.environ.get("PYTEST_XDIST_TESTRUNUID", str(os.getpid()))  # shared by the workers
_cache = os.path.join(tempfile.gettempdir(), f"bsmc_jax_test_cache_{_run}")
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
