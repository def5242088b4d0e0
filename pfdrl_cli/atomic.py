"""Atomic file replacement: write a temp file beside the target, fsync, os.replace.

A reader (or a crash) sees either the old file or the new one, never half of either.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from pfdrl_cli.errors import RunFailure


def atomic_write(path: Path, data: bytes | str, what: str = "") -> Path:
    """Replace `path` with `data`; one-line RunFailure naming the file on any OS error."""
    return atomic_write_parts(path, [data.encode("utf-8") if isinstance(data, str) else data], what)


def atomic_write_parts(path: Path, parts: Iterable[bytes | memoryview], what: str = "") -> Path:
    """`atomic_write` of the concatenation of `parts`, written one by one (never joined in memory)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            for part in parts:
                f.write(part)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise RunFailure(f"cannot write {path}: {e.strerror or e}{what}") from None
    except BaseException:  # Ctrl-C during a large write: no temp file left beside the target
        tmp.unlink(missing_ok=True)
        raise
    return path
