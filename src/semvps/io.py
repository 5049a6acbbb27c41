"""Atomic file output: write to a temp file in the target folder, then rename over the target.

A reader never sees a half-written file, and a crash leaves the previous version intact.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` to produce the file, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are ordinary readable files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def atomic_write_json(path: str | Path, data) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=2))


def check_resume(path: str | Path, current: dict, keys, *, overwrite: bool, where: str | Path, what: str,
                 mismatch: str = "a different configuration") -> dict | None:
    """The stored JSON at ``path`` when it may be resumed (None when there is none or ``overwrite``);
    ValueError naming the keys when it was made with other values of ``keys``."""
    p = Path(path)
    if overwrite or not p.exists():
        return None
    old = json.loads(p.read_text())
    diff = [k for k in keys if old.get(k) != current.get(k)]
    if diff:
        raise ValueError(f"{where} holds {what} with {mismatch} ({', '.join(diff)}); use another folder or overwrite=True")
    return old
