"""Where the ``bsmc`` command starts (the console script and ``python -m bsmc_jax``): it loads
:mod:`bsmc_jax.cli` only when called, so a Ctrl-C while those modules load is reported like
one later — one line, status 130 — not as a traceback."""

import sys

#: What the ``bsmc`` command prints when a Ctrl-C stops it before it has written anything.
EARLY_INTERRUPT = "bsmc: interrupted before any result; nothing was written"


def main(argv: list[str] | None = None) -> int:
    """Run the ``bsmc`` command (:func:`bsmc_jax.cli.main.main`) on ``argv``.

    After a Ctrl-C (status 130) the process ends at once, its streams flushed: every output
    is already whole on disk or absent, and an interpreter shutdown after an early interrupt
    now and then ended the process by the signal itself (status -2 instead of 130: once in
    140 interrupts at random times on a loaded machine, and in 2 of 8 test-suite runs)."""
    rc = _run(argv)
    if rc == 130 and argv is None:  # the command itself, not a call from Python code
        import os

        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(130)
    return rc


def _run(argv: list[str] | None) -> int:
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
