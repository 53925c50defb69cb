"""The ``bsmc`` command line (see :func:`main`); :mod:`.common` holds what commands share."""

import sys


def main(argv: list[str] | None = None) -> int:
    """The ``bsmc`` command (:func:`bsmc_jax.cli.main.main`), loaded on call: a Ctrl-C while
    its modules load is reported like one later — one line, status 130 — not as a traceback
    (an extension module interrupted while it initialises raises ``ImportError`` instead)."""
    import signal

    seen = []

    def handler(signum, frame):
        seen.append(signum)
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread
        previous = None
    try:
        from .main import main as run
    except (KeyboardInterrupt, ImportError):
        if not seen:
            raise
        print("bsmc: interrupted before any result; nothing was written", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return run(argv)
