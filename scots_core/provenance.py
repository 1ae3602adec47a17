"""Where a result came from: the commit of the tree that computed it, the command, the date.

Every results file an experiment or benchmark writes carries these (`stamp`), so a number in the docs can be
traced to the code and the invocation that made it. Outside a git checkout the commit reads "unknown"; a tree
with uncommitted changes to its code is marked `+dirty`, so a result is never attributed to a commit it did not
run."""

from __future__ import annotations

import functools
import hashlib
import os
import platform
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


# the vector extensions that change which float kernels numpy (OpenBLAS), torch and MuJoCo's compiler pick
_ISA_FLAGS = ("avx512f", "avx512_bf16", "amx_bf16", "avx2", "fma")


@functools.cache
def machine() -> dict[str, Any]:
    """The CPU a result was computed on: its model, core count, vector extensions and torch's kernel level.

    Float results (a generated dataset's bytes, a trained network) are deterministic on one machine but can
    differ across CPUs whose kernels round differently, so results files record it beside the commit."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:  # not Linux
        pass
    out: dict[str, Any] = {"cpu": model, "cores": os.cpu_count(), "isa": [f for f in _ISA_FLAGS if f in flags]}
    try:
        import torch

        out["torch_cpu"] = torch.backends.cpu.get_cpu_capability()
    except ImportError:
        pass
    return out


def stamp(argv: list[str] | None = None) -> dict[str, Any]:
    """{"commit", "command", "date", "machine"} for a results file; `argv` defaults to this process's command
    line."""
    args = sys.argv if argv is None else argv
    return {
        "commit": git_commit(),
        "command": "python " + " ".join(args),
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine(),
    }
