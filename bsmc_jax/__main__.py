"""``python -m bsmc_jax`` is the ``bsmc`` command."""

import sys

from .cli import main

sys.exit(main())
