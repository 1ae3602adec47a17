"""The long runs' lane script and its helper: `experiments/campaign.sh` lists its steps in order and honours
their markers; `experiments/shared_cells.sh` shares exactly the seed-0 cells and the data folders."""

from __future__ import annotations

import fcntl
import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(args: list[str], root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SCOTS_RUNS": str(root)}
    return subprocess.run(["bash", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


def test_campaign_lists_its_steps_and_honours_markers(tmp_path: Path) -> None:
    out = _run(["experiments/campaign.sh", "antmaze", "--list"], tmp_path)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines()]
    names = [r[1] for r in rows]
    assert {r[0] for r in rows} == {"todo"}  # nothing done yet
    # large-stitch first: its augmentation (the models, then the paper's count), the high-level curve, seed 0's
    # row, the other seeds' controllers, the rows, HIQL's ablation
    assert names[:8] == [
        "ls-augment-models-s0",
        "ls-augment-s0",
        "ls-hd-levels-scots-s0",
        "ls-rows-s0",
        "ls-controller-crl-s1",
        "ls-controller-crl-s2",
        "ls-rows",
        "ls-hiql-ablation",
    ]
    # then the paper's order, each maze's controllers (the paper's agent for its data) before its rows
    mazes = [("giant-stitch", "crl"), ("large-explore", "gciql"), ("medium-explore", "gciql"), ("medium-stitch", "crl")]
    assert names[8:] == [
        f"antmaze-{maze}-controller-{agent}-s{s}" if s != "rows" else f"antmaze-{maze}-rows"
        for maze, agent in mazes
        for s in (0, 1, 2, "rows")
    ]
    state = tmp_path / "campaign" / "antmaze"
    for name in ("ls-augment-models-s0", "ls-hd-levels-scots-s0", "ls-rows-s0"):
        (state / f"{name}.done").write_text("2026-12-25T00:00:00Z, 1 s, commit abc\ncommand\n")
    out = _run(["experiments/campaign.sh", "antmaze", "--list"], tmp_path)
    rows = [line.split() for line in out.stdout.splitlines()]
    assert [r[0] for r in rows[:5]] == ["done", "todo", "done", "done", "todo"]
    assert rows[0][2] == "(2026-12-25T00:00:00Z,"  # the marker's first line: when, how long, which commit

    pm = _run(["experiments/campaign.sh", "pointmaze", "--list"], tmp_path)
    assert [line.split()[1] for line in pm.stdout.splitlines()] == [
        "pm-test-per-seed",
        "pm-test-shared",
        "pm-test-shared-run",
        "pm-test-giant",
    ]
    bad = _run(["experiments/campaign.sh", "lunar", "0"], tmp_path)
    assert bad.returncode == 2 and "unknown lane lunar" in bad.stderr
    assert not (tmp_path / "campaign" / "lunar").exists()


def test_campaign_runs_one_process_per_lane_and_lists_the_running_step(tmp_path: Path) -> None:
    state = tmp_path / "campaign" / "antmaze"
    state.mkdir(parents=True)
    (state / "ls-augment-models-s0.running").write_text("2026-12-25T00:00:00Z, commit abc\n")
    lock = tmp_path / "campaign" / "antmaze.lock"
    with open(lock, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a lane (or the step it started) holds the lock
        second = _run(["experiments/campaign.sh", "antmaze", "0"], tmp_path)
        assert second.returncode == 3, second.stderr
        assert "lane antmaze is already running" in second.stderr and str(lock) in second.stderr
        assert not (tmp_path / "campaign" / "antmaze.log").exists()  # it started nothing, logged nothing
        listed = _run(["experiments/campaign.sh", "antmaze", "--list"], tmp_path).stdout.splitlines()
        assert listed[0].split()[:2] == ["run", "ls-augment-models-s0"]
        assert "since 2026-12-25T00:00:00Z" in listed[0]
        assert listed[1].split()[0] == "todo"
    # the lock is free again: the step stopped half-way, and the next lane run resumes it
    stopped = _run(["experiments/campaign.sh", "antmaze", "--list"], tmp_path).stdout.splitlines()[0]
    assert stopped.startswith("todo  ls-augment-models-s0  (stopped half-way, started 2026-12-25T00:00:00Z")


def test_shared_cells_links_the_data_and_seed_0_only(tmp_path: Path) -> None:
    src, dst = tmp_path / "per-seed", tmp_path / "shared"
    for d in ("original/hd-s0", "original/hd-s1", "augmented", "augmented-s1", "scots/hd-s0", "scots/hd-s1"):
        (src / "medium" / d).mkdir(parents=True)
    missing = _run(["experiments/shared_cells.sh", str(src), str(dst), "medium", "large"], tmp_path)
    assert missing.returncode == 1 and "large: no original or augmented folder" in missing.stderr
    for _ in range(2):  # idempotent
        done = _run(["experiments/shared_cells.sh", str(src), str(dst), "medium"], tmp_path)
        assert done.returncode == 0, done.stderr
    links = {str(p.relative_to(dst)): os.readlink(p) for p in dst.rglob("*") if p.is_symlink()}
    assert links == {
        "medium/original": str(src / "medium" / "original"),
        "medium/augmented": str(src / "medium" / "augmented"),
        "medium/scots/hd-s0": str(src / "medium" / "scots" / "hd-s0"),
    }
