"""Whole-or-nothing writes (scots_core.atomic): what every artefact and record writer relies on."""

from __future__ import annotations

import json
import stat

import numpy as np
import pytest

from scots_core.atomic import atomic_write, atomic_write_json


def test_a_write_replaces_the_file_whole_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "sub" / "record.json"  # the folder is created
    atomic_write_json(path, {"a": 1}, indent=2)
    atomic_write_json(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 2}
    assert [p.name for p in path.parent.iterdir()] == ["record.json"]
    assert stat.S_IMODE(path.stat().st_mode) == 0o644  # readable by the service, not mkstemp's 0600


def test_a_failed_write_keeps_the_old_file_and_removes_its_temp_file(tmp_path):
    path = tmp_path / "record.json"
    atomic_write_json(path, {"old": True})

    def half(p):
        p.write_text('{"new": tr')  # half a record, then the writer dies
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, half)
    assert json.loads(path.read_text()) == {"old": True}
    assert [p.name for p in tmp_path.iterdir()] == ["record.json"]


def test_the_suffix_lets_writers_that_pick_a_format_by_extension_write_the_temp_file_itself(tmp_path):
    # np.savez appends ".npz" to a name without it, np.save ".npy": the temp name must already end so
    path = atomic_write(tmp_path / "w.npz", lambda p: np.savez(p, x=np.arange(3)), suffix=".npz", fsync=True)
    with np.load(path) as f:
        np.testing.assert_array_equal(f["x"], [0, 1, 2])
    atomic_write(tmp_path / "a.npy", lambda p: np.save(p, np.ones(2)), suffix=".npy")
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), [1, 1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "w.npz"]


def test_two_writers_of_one_path_never_share_a_temp_file(tmp_path):
    path = tmp_path / "x.json"
    seen = []

    def outer(p):
        seen.append(p)
        atomic_write_json(path, "inner")  # a second writer while the first is mid-write
        seen.append(next(q for q in tmp_path.iterdir() if q.name.startswith(".x.json.")))
        p.write_text(json.dumps("outer"))

    atomic_write(path, outer)
    assert seen[0] == seen[1] and json.loads(path.read_text()) == "outer"  # the last rename wins, whole


def test_a_checkpoint_saved_twice_is_the_same_bytes(tmp_path):
    """torch.save names its zip's folder after the file it writes: through the atomic writer's random temp name
    the same weights gave other agent.pt bytes on every save, and the service's rerun checks failed."""
    import hashlib

    import torch

    from scots_core.agents import agent_config
    from scots_core.agents.checkpoint import save_checkpoint
    from scots_core.agents.registry import build_agent
    from scots_core.agents.trained import Trained

    cfg = agent_config("gciql", "smoke", None, {})
    torch.manual_seed(0)
    trained = Trained(cfg, (4, 2), agent=build_agent(cfg, 4, 2))
    digests = set()
    for name in ("a", "b"):
        save_checkpoint(tmp_path / name, trained)
        digests.add(hashlib.sha256((tmp_path / name / "agent.pt").read_bytes()).hexdigest())
    assert len(digests) == 1
