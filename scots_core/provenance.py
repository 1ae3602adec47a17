"""Where a result came from: the commit of the tree that computed it, the command, the date.

Every results file an experiment or benchmark writes carries these (`stamp`), so a number in the docs can be
traced to the code and the invocation that made it. Outside a git checkout the commit reads "unknown"; a tree
with uncommitted changes to its code is marked `+dirty`, so a result is never attributed to a commit it did not
run."""

from __future__ import annotations

import functools
import hashlib
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# results and prose: an uncommitted results file (a run's own export, written as it goes) is not other code
NOT_CODE = (":(exclude)bench/results", ":(exclude)docs", ":(exclude)*.md")


def git_commit(short: bool = False) -> str:
    """HEAD of the checkout this package runs from (`+dirty` when tracked files other than results and docs,
    `NOT_CODE`, differ from it)."""
    try:
        args = ["git", "-C", str(ROOT), "rev-parse", *(["--short"] if short else []), "HEAD"]
        head = subprocess.check_output(args, text=True, stderr=subprocess.DEVNULL).strip()
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "diff", "--quiet", "HEAD", "--", ".", *NOT_CODE], stderr=subprocess.DEVNULL
        ).returncode
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty == 1 else "")


@functools.cache
def run_commit() -> str:
    """The commit of the tree this process runs: `git_commit()` at the first call, which a long run makes when it
    starts, so a commit made while it trains is not recorded as the code it ran."""
    return git_commit()


def stamp(argv: list[str] | None = None) -> dict[str, Any]:
    """{"commit", "command", "date"} for a results file; `argv` defaults to this process's command line."""
    args = sys.argv if argv is None else argv
    return {"commit": git_commit(), "command": "python " + " ".join(args), "date": time.strftime("%Y-%m-%d")}
