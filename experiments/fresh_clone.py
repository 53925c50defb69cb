"""A newcomer's first minutes, measured: clone this working tree into a temporary folder,
create a fresh virtual environment, run the README's two set-up commands, report their times.

The README's first two commands are read from its first ``bash`` block, so this checks what
the README says. Uncommitted changes are not cloned (``git clone`` of the working tree's
repository takes its current commit). A script, not a test: it installs packages (from the
package index, or its cache) and takes minutes.

Usage: ``python experiments/fresh_clone.py [--keep]``
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S).group(1)
    cmds = [ln.split("  #")[0].strip() for ln in block.splitlines() if ln.strip()]
    return cmds[:2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bsmc_fresh_"))
    clone = work / "bsmc_jax"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    env = dict(os.environ)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env['PATH']}"
    env["VIRTUAL_ENV"] = str(venv)
    env.pop("PYTHONPATH", None)
    env["BSMC_CACHE_DIR"] = str(work / "jax-cache")  # an empty compilation cache
    print(f"machine: {platform.node()} ({platform.machine()}, {os.cpu_count()} cores); {work}")
    for cmd in readme_commands():
        t0 = time.perf_counter()
        res = subprocess.run(cmd, shell=True, cwd=clone, env=env, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        tail = res.stdout.strip().splitlines()[-3:] or res.stderr.strip().splitlines()[-3:]
        print(f"\n$ {cmd}\n  exit {res.returncode} after {dt:.0f} s ({dt / 60:.1f} min)")
        for line in tail:
            print(f"  | {line}")
        if res.returncode != 0:
            break
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
