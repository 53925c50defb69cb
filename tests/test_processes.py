"""`bsmc batch` across processes (jax.distributed, gloo collectives on the CPU): two local
processes on 127.0.0.1 write the same metrics as one process; bad process settings are one
line and status 2."""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

ARGS = ["batch", "--n", "6", "--T", "1", "--dt", "0.01", "--chunk", "6"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return env | {"BSMC_HOST_DEVICES": "1", "BSMC_CACHE_DIR": "off", "MPLBACKEND": "Agg"}


def _bsmc(args, cwd, env, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "bsmc_jax", *args],
        cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw,
    )  # fmt: skip


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_two_processes_write_what_one_process_writes(tmp_path):
    from bsmc_jax.cli import main

    env = _env(tmp_path)
    one = tmp_path / "one"
    one.mkdir()
    assert main([*ARGS, "--out", str(one / "m.csv")]) == 0  # one process: this one
    port = _free_port()
    dirs = [tmp_path / f"p{i}" for i in range(2)]
    procs = []
    for i, d in enumerate(dirs):
        d.mkdir()
        procs.append(
            _bsmc(
                [
                    *ARGS,
                    "--out",
                    "m.csv",
                    "--coordinator",
                    f"127.0.0.1:{port}",
                    "--num-processes",
                    "2",
                    "--process-id",
                    str(i),
                ],
                d,
                env,
            )  # fmt: skip
        )
    results = [p.communicate(timeout=300) for p in procs]
    for p, (_, e) in zip(procs, results, strict=True):
        assert p.returncode == 0, e[-3000:]
    assert "process 1 of 2" in results[1][0]
    assert not (dirs[1] / "m.csv").exists()  # only process 0 writes
    a, b = _rows(one / "m.csv"), _rows(dirs[0] / "m.csv")
    assert len(a) == len(b) == 6 and list(a[0]) == list(b[0])
    for ra, rb in zip(a, b, strict=True):
        for k in ra:
            x, y = float(ra[k]), float(rb[k])
            assert (np.isnan(x) and np.isnan(y)) or x == pytest.approx(y, rel=1e-9, abs=1e-12), k


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--num-processes", "2", "--process-id", "2", "--coordinator", "127.0.0.1:1234"],
         "--process-id 2 is out of range for --num-processes 2"),
        (["--num-processes", "2", "--process-id", "0"], "--coordinator is needed"),
        (["--num-processes", "2", "--process-id", "0", "--coordinator", "nowhere"],
         "expected HOST:PORT"),
    ],
)  # fmt: skip
def test_bad_process_settings_are_one_line_status_2(tmp_path, capsys, extra, match):
    from bsmc_jax.cli import main

    assert main([*ARGS, "--out", str(tmp_path / "m.csv"), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert not (tmp_path / "m.csv").exists()


def test_unreachable_coordinator_is_one_line_status_2(tmp_path):
    port = _free_port()  # nobody listens there
    t0 = time.monotonic()
    p = _bsmc([*ARGS, "--out", "m.csv", "--coordinator", f"127.0.0.1:{port}",
               "--num-processes", "2", "--process-id", "1", "--join-timeout", "2"],
              tmp_path, _env(tmp_path))  # fmt: skip
    out, err = p.communicate(timeout=120)
    assert p.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "no process 0 answered within 2 s" in lines[0], err
    assert time.monotonic() - t0 < 60
    assert not (tmp_path / "m.csv").exists()
