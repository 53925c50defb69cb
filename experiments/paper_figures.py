"""The paper's Figs 2–5 and Table 2 for BSMC (Table 1 and tuned gains), LQR and SMC.

The same as ``bsmc reproduce``: ``python experiments/paper_figures.py --outdir DIR
[--gains FILE] [--T 40] [--dt 0.001]``. Without ``--gains`` it first tunes with the defaults
of ``bsmc tune`` (about two minutes on the 2-core CPU) and writes ``DIR/tuned_gains.json``.
"""

from __future__ import annotations

import sys

from bsmc_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["reproduce", *sys.argv[1:]]))
