"""Where the ``bsmc`` command starts (the console script and ``python -m bsmc_jax``): it loads
:mod:`bsmc_jax.cli` only when called, so a Ctrl-C while those modules load is reported like
one later — one line, status 130 — not as a traceback."""

import sys

#: What the ``bsmc`` command prints when a Ctrl-C stops it before it has written anything.
EARLY_INTERRUPT = "bsmc: interrupted before any result; nothing was written"


def main(argv: list[str] | None = None) -> int:
    """Run the ``bsmc`` command (:func:`bsmc_jax.cli.main.main`) on ``argv``."""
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
        from .cli.main import main as run
    except (KeyboardInterrupt, ImportError):
        # An extension module interrupted while it initialises raises ImportError instead.
        if not seen:
            raise
        print(EARLY_INTERRUPT, file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return run(argv)
