"""Test configuration: float64 everywhere (the library itself never changes JAX's config)."""

import os

import jax

jax.config.update("jax_enable_x64", True)

# In-process CLI calls (bsmc_jax._cli.main) must not write JAX's compilation cache into the
# user's home; subprocess tests set their own folder.
os.environ.setdefault("BSMC_CACHE_DIR", "off")


# The longest modules first (seconds on the 2-core development machine, summed per module):
# the xdist workers take whole modules (`--dist loadfile`) in collection order, so starting
# with the longest keeps one worker from running a long module alone at the end.
_MODULE_SECONDS = {
    "test_schedule.py": 176,
    "test_tuning.py": 91,
    "test_host_devices.py": 90,
    "test_systems_cli.py": 87,
    "test_tune_cli.py": 86,
    "test_newcomer.py": 79,
    "test_docs.py": 73,
    "test_generated_laws.py": 69,
    "test_systems.py": 48,
    "test_cli.py": 40,
    "test_batch.py": 35,
}


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: -_MODULE_SECONDS.get(item.path.name, 0))  # stable: order kept
