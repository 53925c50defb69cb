"""``python -m bsmc_jax`` is the ``bsmc`` command."""

import sys

from ._cli import main

sys.exit(main())
