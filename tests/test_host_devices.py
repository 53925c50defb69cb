"""Every core: the CLI asks XLA for one CPU device per core before JAX starts, the batch
shards its scenarios over them, and the results equal the one-device run (the tuner's:
tests/test_tuning.py::test_tuner_sharded_over_two_devices_equals_one)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap

import pytest

from bsmc_jax.cli import main
from bsmc_jax.cli.common import (
    LOOP_BYTES,
    BadInput,
    configure_cpu_loops,
    configure_cpu_vector_width,
    configure_host_devices,
    configure_host_memory,
)

FLAG = "--xla_force_host_platform_device_count"


def test_count_follows_the_cores_unless_set(monkeypatch):
    # (set before deleted, so that monkeypatch restores them as they were even when unset:
    # a deleted unset variable is not recorded, and the flag set below would outlive the test)
    for name in ("XLA_FLAGS", "BSMC_HOST_DEVICES"):
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    cores = len(os.sched_getaffinity(0))
    got = configure_host_devices()
    if cores > 1:
        assert got == cores and os.environ["XLA_FLAGS"] == f"{FLAG}={cores}"
    monkeypatch.setenv("XLA_FLAGS", f"{FLAG}=3 --xla_cpu_foo")
    assert configure_host_devices() is None and os.environ["XLA_FLAGS"] == f"{FLAG}=3 --xla_cpu_foo"
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("BSMC_HOST_DEVICES", "1")
    assert configure_host_devices() is None and os.environ["XLA_FLAGS"] == ""
    monkeypatch.setenv("BSMC_HOST_DEVICES", "4")
    assert configure_host_devices() == 4 and os.environ["XLA_FLAGS"] == f"{FLAG}=4"
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("XLA_FLAGS", "")
        monkeypatch.setenv("BSMC_HOST_DEVICES", bad)
        with pytest.raises(BadInput, match="BSMC_HOST_DEVICES must be a positive integer"):
            configure_host_devices()


def test_vector_width_512_only_on_avx512_and_only_if_unset(monkeypatch, tmp_path):
    with_avx512 = tmp_path / "a"
    with_avx512.write_text("flags\t\t: fpu sse2 avx2 avx512f avx512dq\n")
    without = tmp_path / "b"
    without.write_text("flags\t\t: fpu sse2 avx2 avx512_fake\n")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_foo")
    assert configure_cpu_vector_width(str(without)) is None
    assert configure_cpu_vector_width(str(tmp_path / "missing")) is None
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_foo"
    assert configure_cpu_vector_width(str(with_avx512)) == 512
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_foo --xla_cpu_prefer_vector_width=512"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
    assert configure_cpu_vector_width(str(with_avx512)) is None
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_prefer_vector_width=256"


def test_only_the_batch_command_asks_for_wide_vectors(monkeypatch, tmp_path, capsys):
    import importlib

    cli_main = importlib.import_module("bsmc_jax.cli.main")
    calls = []
    monkeypatch.setattr(cli_main, "configure_cpu_vector_width", lambda: calls.append(1))
    # The choice is made before the options are read: a refused option (status 2, before
    # anything is simulated) shows it as well as a run would.
    assert main(["simulate", "--T", "0"]) == 2
    assert calls == []
    assert main(["batch", "--n", "0"]) == 2
    assert calls == [1]
    assert main(["tune", "--steps", "0"]) == 2
    assert calls == [1]
    capsys.readouterr()


def test_bad_device_count_is_one_line_status_2(monkeypatch, capsys):
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("BSMC_HOST_DEVICES", "many")
    assert main(["simulate", "--T", "1", "--dt", "0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["bsmc: error: $BSMC_HOST_DEVICES must be a positive integer, got 'many'"]


_FAULTS = """
import resource, sys
from bsmc_jax.cli.common import configure_host_memory
kept = configure_host_memory()
import numpy as np

def touch():  # 128 MB allocated, written and freed, as a compiled program's buffers are
    a = np.empty(2**24)
    a[:] = 1.0
    del a

touch()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
touch()
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_freed_memory_is_kept_for_the_next_call_unless_turned_off(monkeypatch, capsys):
    monkeypatch.setenv("BSMC_KEEP_MEMORY", "0")
    assert not configure_host_memory()
    monkeypatch.setenv("BSMC_KEEP_MEMORY", "yes")
    with pytest.raises(BadInput, match=r"\$BSMC_KEEP_MEMORY must be 0 or 1, got 'yes'"):
        configure_host_memory()
    assert main(["simulate", "--T", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["bsmc: error: $BSMC_KEEP_MEMORY must be 0 or 1, got 'yes'"]
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("the allocator is configured only with glibc's")
    # The kernel's count of page faults for the second block, in fresh processes: mapped
    # again from the kernel (at least one fault per 2 MB page) unless the first one is kept.
    faults = {}
    for keep in ("0", "1"):
        env = dict(os.environ, BSMC_KEEP_MEMORY=keep)
        out = subprocess.run(
            [sys.executable, "-c", _FAULTS], capture_output=True, text=True, env=env, check=True
        ).stdout.split()
        assert out[0] == str(keep == "1"), out
        faults[keep] = int(out[1])
    assert faults["1"] <= 8 and faults["0"] >= 64, faults


LOOP_OPTION = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold"


def test_loop_option_is_on_unless_turned_off_or_backend_options_are_given(monkeypatch, capsys):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_foo")
    monkeypatch.setenv("BSMC_CPU_LOOPS", "0")
    assert not configure_cpu_loops() and os.environ["XLA_FLAGS"] == "--xla_cpu_foo"
    monkeypatch.delenv("BSMC_CPU_LOOPS")
    assert configure_cpu_loops()
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_foo {LOOP_OPTION}={LOOP_BYTES}"
    assert not configure_cpu_loops()
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_foo {LOOP_OPTION}={LOOP_BYTES}"
    monkeypatch.setenv("XLA_FLAGS", f"{LOOP_OPTION}=1024")
    monkeypatch.setenv("BSMC_CPU_LOOPS", "1")
    assert not configure_cpu_loops() and os.environ["XLA_FLAGS"] == f"{LOOP_OPTION}=1024"
    monkeypatch.setenv("BSMC_CPU_LOOPS", "yes")
    assert main(["simulate", "--T", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["bsmc: error: $BSMC_CPU_LOOPS must be 0 or 1, got 'yes'"]


def _assert_same_metrics(got: dict, want: dict) -> None:
    for key, st in want["metrics"].items():
        for k, v in st.items():
            if v is None:
                assert got["metrics"][key][k] is None
            else:
                assert got["metrics"][key][k] == pytest.approx(v, rel=1e-12, abs=1e-15), key


def _batch(tmp_path, name, devices=None):
    """``bsmc batch`` on ``devices`` host devices in a subprocess, or (``None``) in this
    process, which has one device."""
    out, summary = tmp_path / f"{name}.csv", tmp_path / f"{name}.json"
    args = ["batch", "--n", "7", "--T", "1", "--dt", "0.01", "--chunk", "4",
            "--out", str(out), "--summary", str(summary)]  # fmt: skip
    if devices is None:
        assert main(args) == 0
        return out.read_text(), json.loads(summary.read_text())
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "BSMC_CPU_LOOPS")}
    env |= {"BSMC_HOST_DEVICES": str(devices), "BSMC_CACHE_DIR": "off"}
    res = subprocess.run([sys.executable, "-m", "bsmc_jax", *args], capture_output=True,
                         text=True, env=env, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr
    return out.read_text(), json.loads(summary.read_text())


@pytest.mark.slow
def test_cli_batch_on_two_host_devices_equals_one_and_the_loop_option_acts(tmp_path):
    csv2, s2 = _batch(tmp_path, "two", 2)
    csv1, s1 = _batch(tmp_path, "one")  # this process: one device
    assert len(s2["settings"]["devices"]) == 2 and len(s1["settings"]["devices"]) == 1
    assert csv2 == csv1  # written to 10 significant digits
    # The two programs are compiled for other per-device shapes, so the last bits may differ.
    _assert_same_metrics(s2, s1)
    # Each loop compiled as one function is the default (the program holds the loop as one
    # small call) and $BSMC_CPU_LOOPS=0 keeps XLA's default. (Every other test runs with the
    # option on, as the CLI does; a whole batch with XLA's default loops, compared here until
    # this release, gave the same metrics and cost the suite 15 s.)
    code = textwrap.dedent(
        """
        import jax, jax.numpy as jnp
        from bsmc_jax.cli.common import configure_cpu_loops
        configure_cpu_loops()
        f = jax.jit(lambda x: jax.lax.fori_loop(0, 5, lambda i, y: jnp.sin(y) * y + 1.0, x))
        print("xla_cpu_small_call" in f.lower(jnp.ones(1000)).compile().as_text())
        """
    )
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "BSMC_CPU_LOOPS")}
    for env, want in ((base, "True"), (base | {"BSMC_CPU_LOOPS": "0"}, "False")):
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=env, timeout=300)  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        assert res.stdout.strip() == want


@pytest.mark.slow
def test_the_tuning_loops_compile_as_one_function():
    # A matrix product inside the loop (as the schedule's interpolation once was) keeps XLA
    # from compiling the loop as one function and made the 16-knot step 1.6x slower. The
    # interpolation is in the simulation's loop, which the evaluation compiles alone (the
    # step also compiles its reverse pass: three times the compilation for the same loop).
    code = textwrap.dedent(
        """
        from bsmc_jax.cli.common import configure_cpu_loops
        assert configure_cpu_loops()
        import jax, jax.numpy as jnp
        jax.config.update("jax_enable_x64", True)
        from tuning.tuner import TuneConfig, Tuner
        cfg = TuneConfig(knots=16, n_train=4, n_val=4, T=0.1, dt=0.01)
        tuner = Tuner(cfg)
        args = (tuner.place(tuner.init_state().z), tuner.train)
        print(tuner._jitted["evaluate"].lower(*args).compile().as_text().count("xla_cpu_small_call"))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"BSMC_CPU_LOOPS": "1"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert int(res.stdout.strip()) >= 1, res.stdout  # constant gains have no interpolation
