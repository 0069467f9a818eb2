"""Atomic file writes: a crash or Ctrl-C never leaves a half-written file behind.

Every artefact of a run (summary, Q tables, resolved config) is written to a temporary file in the
same directory and moved into place with ``os.replace``, which is atomic on POSIX and Windows.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import torch


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Calls ``write(file)`` on a temporary file, then renames it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    """The process's umask, so that a file made by ``mkstemp`` (mode 0600) ends with the mode
    ``open()`` would give it.

    Linux reports it in ``/proc/self/status``. Elsewhere the only way to read it is to set it and
    set it back; that is safe here because the two calls are adjacent and the package creates no
    files from another thread in between.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _strict(value: Any) -> Any:
    """NaN and infinities become null, so that the file is standard JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Writes standard JSON (NaN as null), atomically."""
    payload = (json.dumps(_strict(data), indent=2, sort_keys=True, allow_nan=False) + "\n").encode()
    return atomic_write(path, lambda f: f.write(payload))


def write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda f: f.write(text.encode()))


def save_torch(path: str | os.PathLike, obj: Any) -> Path:
    return atomic_write(path, lambda f: torch.save(obj, f))


def report_dir(out: Path | None, runs: Path, quick: bool, tracked: Path) -> Path:
    """Where a study script writes its report and figures: ``out`` when given, else the
    ``tracked`` directory (the repository's ``docs/``); a ``--quick`` smoke test never writes
    over the tracked report, it writes to ``<runs>/quick_report``."""
    if out is not None:
        return out
    return runs / "quick_report" if quick else tracked


def shown_path(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` when it is inside it (as a report names its files)."""
    try:
        return Path(path).resolve().relative_to(root).as_posix()
    except ValueError:
        return str(path)
