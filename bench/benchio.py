"""The tail every benchmark shares: write its result to bench/results/ as indented JSON and say where.

A dict result is stamped with the commit, the command, the date and the machine (CPU) it was measured on, unless
it carries them already. Imported by the scripts in this folder (run as `python bench/NAME.py`, so this folder is
on sys.path)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from scots_core.atomic import atomic_write_text
from scots_core.provenance import git_commit, machine

ROOT = Path(__file__).resolve().parent.parent


def commit() -> str:
    """The short commit of the tree the benchmark ran from (`+dirty` with uncommitted changes)."""
    return git_commit(short=True)


def save(out: Path, result: Any) -> None:
    if isinstance(result, dict):
        stamp = {
            "commit": commit(),
            "command": " ".join(sys.argv),
            "date": time.strftime("%Y-%m-%d"),
            "machine": machine(),
        }
        result = {**{k: v for k, v in stamp.items() if k not in result}, **result}
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
