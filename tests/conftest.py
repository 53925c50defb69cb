"""Test configuration: float64 everywhere (the library itself never changes JAX's config)."""

import os

import jax

jax.config.update("jax_enable_x64", True)

# In-process CLI calls (bsmc_jax._cli.main) must not write JAX's compilation cache into the
# user's home; subprocess tests set their own folder.
os.environ.setdefault("BSMC_CACHE_DIR", "off")
# One device per test process: an in-process CLI call would otherwise ask XLA for one per
# core when it happens to be the first to start JAX's backend, and the rest of that worker
# would run (and compile) sharded programs. Subprocesses inherit it; the tests of the
# device count and of sharding set their own (tests/test_host_devices.py).
os.environ.setdefault("BSMC_HOST_DEVICES", "1")


# The longest modules first (seconds on the 2-core development machine, summed per module):
# the xdist workers take whole modules (`--dist loadfile`) in collection order, so starting
# with the longest keeps one worker from running a long module alone at the end.
_MODULE_SECONDS = {
    "test_schedule.py": 160,
    "test_systems.py": 107,
    "test_generated_laws.py": 97,
    "test_tuning.py": 92,
    "test_host_devices.py": 88,
    "test_docs.py": 86,
    "test_systems_cli.py": 81,
    "test_newcomer.py": 80,
    "test_simulate.py": 50,
    "test_tune_cli.py": 50,
    "test_baselines.py": 50,
    "test_controller.py": 44,
    "test_batch.py": 42,
    "test_cli.py": 30,
    "test_processes.py": 29,
}


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: -_MODULE_SECONDS.get(item.path.name, 0))  # stable: order kept
