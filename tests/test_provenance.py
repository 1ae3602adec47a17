"""Result provenance: the commit, command and date every results file carries."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import scots_core.provenance as provenance


def test_stamp_names_this_checkout_commit_and_the_command():
    head = subprocess.check_output(["git", "-C", str(provenance.ROOT), "rev-parse", "HEAD"], text=True).strip()
    s = provenance.stamp(["experiments/x.py", "--seeds", "0"])
    assert s["command"] == "python experiments/x.py --seeds 0"
    assert s["commit"].removesuffix("+dirty") == head
    assert re.fullmatch(r"\d{4}-\d{2}-\d{2}", s["date"])
    assert s["machine"] == provenance.machine()
    short = provenance.git_commit(short=True).removesuffix("+dirty")
    assert 7 <= len(short) < 40 and head.startswith(short)


def test_outside_a_checkout_the_commit_is_unknown(tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "ROOT", tmp_path)
    assert provenance.git_commit() == "unknown"


def test_uncommitted_changes_mark_the_commit_dirty(tmp_path, monkeypatch):
    def git(*args: str) -> None:
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "f.txt").write_text("a")
    git("add", "f.txt")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "one")
    monkeypatch.setattr(provenance, "ROOT", tmp_path)
    clean = provenance.git_commit()
    assert re.fullmatch(r"[0-9a-f]{40}", clean)
    (tmp_path / "bench" / "results").mkdir(parents=True)
    (tmp_path / "bench" / "results" / "r.json").write_text("{}")
    (tmp_path / "notes.md").write_text("a")
    git("add", ".")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "two")
    clean = provenance.git_commit()
    (tmp_path / "bench" / "results" / "r.json").write_text('{"cell": 1}')  # a run's own results, as it goes
    (tmp_path / "notes.md").write_text("b")
    assert provenance.git_commit() == clean
    (tmp_path / "f.txt").write_text("b")
    assert provenance.git_commit() == clean + "+dirty"


def test_run_commit_is_taken_once_per_process(monkeypatch):
    """A long run records the commit it started from, not one committed while it trains."""
    provenance.run_commit.cache_clear()
    try:
        monkeypatch.setattr(provenance, "git_commit", lambda short=False: "a" * 40)
        assert provenance.run_commit() == "a" * 40
        monkeypatch.setattr(provenance, "git_commit", lambda short=False: "b" * 40)
        assert provenance.run_commit() == "a" * 40
    finally:
        provenance.run_commit.cache_clear()


def test_machine_names_the_cpu_its_cores_and_vector_extensions():
    m = provenance.machine()
    assert isinstance(m["cpu"], str) and m["cpu"]
    assert m["cores"] == os.cpu_count()
    assert set(m["isa"]) <= set(provenance._ISA_FLAGS)
    flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    assert ("avx2" in m["isa"]) == (" avx2" in flags)  # read from the kernel's list, not guessed
    assert m["torch_cpu"] in {"DEFAULT", "VSX", "ZVECTOR", "AVX2", "AVX512", "SVE256", "SVE128"}
