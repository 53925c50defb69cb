"""The ``bsmc`` command line (see :func:`main`); :mod:`.common` holds what commands share."""

from .main import main as main
