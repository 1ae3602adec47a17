"""Whole-or-nothing file writes: every artefact, checkpoint and record this project writes goes through here.

A file is written to a temporary name in its own folder (unique per writer, so two processes writing the same
path never share a temp file), optionally flushed to the disk, then renamed over the target. A reader sees the
old file or the new one, never half of one. A writer that fails leaves no temp file behind; one killed outright
may leave a hidden `.NAME.*` temp file, which nothing reads.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def fsync_path(path: str | os.PathLike[str]) -> None:
    """Flush a file's (or a folder's entries') data to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[Path], object], suffix: str = ".tmp", fsync: bool = False
) -> Path:
    """`write(tmp)` writes the content to `tmp`, which is then renamed to `path` (its folder is created).
    `suffix` ends the temp name, for writers that pick a format by extension (".png", ".npz"); `fsync`
    flushes the file and then the folder's entry to the disk (for artefacts other processes pick up)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; artefacts are read by the service and other users
        if fsync:
            fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if fsync:
        fsync_path(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str, fsync: bool = False) -> Path:
    return atomic_write(path, lambda p: p.write_text(text), fsync=fsync)


def atomic_write_json(path: str | os.PathLike[str], obj: Any, fsync: bool = False, **dumps: Any) -> Path:
    """`obj` as JSON (`dumps`: json.dumps' arguments, e.g. indent), written whole or not at all."""
    return atomic_write_text(path, json.dumps(obj, **dumps), fsync=fsync)
