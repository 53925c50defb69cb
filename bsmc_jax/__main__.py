"""``python -m bsmc_jax`` is the ``bsmc`` command."""

import sys

from ._entry import main

sys.exit(main())
