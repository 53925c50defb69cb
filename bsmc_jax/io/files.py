"""File helpers shared by the gains file, the ranges file and the CLI outputs."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def _reject_constant(name: str) -> None:
    raise ValueError(f"non-finite number {name}")


def read_json(path: str | os.PathLike, source: str, error: type[Exception]) -> Any:
    """Decode a JSON file; NaN and Infinity are rejected. Failures raise ``error`` with one
    line starting with ``source``."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else type(e).__name__
        raise error(f"{source}: cannot read ({reason})") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ValueError as e:
        raise error(f"{source}: invalid JSON ({e})") from None


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename,
    so an interrupted write never leaves a partial file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates the file as 0600; give it the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
