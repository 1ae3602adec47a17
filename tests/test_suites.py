"""Goal suites, protocols and fingerprints: held-out pairs are fixed by (maze, seed), never a task, far enough;
an evaluation record says what it was measured under, and a change of protocol changes its fingerprint."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scots_core.envs import maze_geometry
from scots_core.evaluate import ORACLE, Episode, OraclePolicy, evaluate_checkpoint, evaluation_plan, run_episodes
from scots_core.fingerprint import FINGERPRINT_FIELDS, differing_fields, fingerprint_hash
from scots_core.suites import PROTOCOLS, TEST, VALIDATION, heldout_pairs, task_distances, tuning_protocol

# the first pairs of suite seed 1, written down once: a change of numpy's streams or of the draw shows here
PINNED = {
    "pointmaze-large-v0": [((5, 8), (7, 1)), ((7, 2), (1, 10)), ((7, 1), (5, 4))],
    "pointmaze-giant-v0": [((9, 14), (3, 3)), ((4, 12), (5, 3)), ((4, 1), (8, 14))],
    "pointmaze-medium-v0": [((6, 6), (1, 1)), ((4, 1), (6, 5)), ((5, 1), (6, 6))],
}


@pytest.mark.parametrize("env", sorted(PINNED))
def test_heldout_pairs_are_a_function_of_maze_and_seed(env):
    geo = maze_geometry(env)
    pairs = heldout_pairs(geo, 50, 1)
    assert pairs[:3] == PINNED[env]
    assert heldout_pairs(geo, 50, 1) == pairs  # the same on every call
    assert heldout_pairs(geo, 50, 2) != pairs  # another suite seed, another suite
    ant = maze_geometry(env.replace("pointmaze", "antmaze")) if "giant" not in env else geo
    assert heldout_pairs(ant, 50, 1) == pairs  # the ant in the same maze gets the same pairs


@pytest.mark.parametrize("env", ["pointmaze-medium-v0", "pointmaze-large-v0", "pointmaze-giant-v0"])
def test_no_heldout_pair_is_a_task_and_each_is_as_far_as_the_median_task(env):
    geo = maze_geometry(env)
    tasks = {(t.init_ij, t.goal_ij) for t in geo.tasks}
    median = np.median(task_distances(geo))
    idx = geo.cell_index
    for start, goal in heldout_pairs(geo, 50, VALIDATION.suite_seed) + heldout_pairs(geo, 50, TEST.suite_seed):
        assert (start, goal) not in tasks
        assert geo.maze_map[start] == 0 and geo.maze_map[goal] == 0
        assert geo.distances[idx[start], idx[goal]] >= median


def test_a_small_maze_repeats_its_few_pairs_evenly():
    geo = maze_geometry("pointmaze-medium-v0")
    pairs = heldout_pairs(geo, 50, 1)
    counts = {p: pairs.count(p) for p in set(pairs)}
    assert len(counts) == 17  # every pair at >= the median distance (10 cells) besides the tasks
    assert set(counts.values()) <= {2, 3}  # 50 = 2 passes of 17 + 16 of a third
    with pytest.raises(ValueError, match=">= 1"):
        heldout_pairs(geo, 0, 1)


def test_the_protocols_name_distinct_seeds_and_tuning_takes_validation_only():
    assert VALIDATION.eval_seed(0) != TEST.eval_seed(0)
    assert {p.eval_seed(s) for p in PROTOCOLS.values() for s in range(3)} == {1000, 1001, 1002, 7000, 7001, 7002}
    assert VALIDATION.suite_seed != TEST.suite_seed
    assert TEST.episodes == 50  # OGBench's episodes per task
    assert tuning_protocol() is VALIDATION
    with pytest.raises(ValueError, match="validation protocol only"):
        tuning_protocol("test")


def test_a_heldout_episode_resets_to_its_pair_with_ogbench_noise(medium_env):
    geo = medium_env.geometry
    start, goal = heldout_pairs(geo, 1, 5)[0]
    obs, goal_obs = medium_env.reset_pair(start, goal, 11)
    unit = geo.cell_size
    assert np.abs(obs[:2] - geo.ij_to_xy(np.array(start))).max() <= unit / 4 + 1e-9  # OGBench's start noise
    assert np.abs(goal_obs[:2] - geo.ij_to_xy(np.array(goal))).max() <= unit / 4 + 1e-9
    assert not np.allclose(obs[:2], geo.ij_to_xy(np.array(start)))
    again, _ = medium_env.reset_pair(start, goal, 11)
    np.testing.assert_array_equal(obs, again)  # the seed decides the noise
    oracle = OraclePolicy(medium_env)
    (res,) = run_episodes(oracle, medium_env, [Episode(1, 0, (start, goal))], 3, 400)
    assert res.success  # the oracle reaches a held-out goal, judged by OGBench's own success check


def test_records_carry_the_suite_and_a_fingerprint_that_changes_with_the_protocol():
    summary, _ = evaluate_checkpoint(
        ORACLE, "pointmaze-medium-v0", 1, suite="heldout", pairs=3, suite_seed=4, max_steps=300
    )
    assert summary["suite"]["name"] == "heldout" and summary["suite"]["suite_seed"] == 4
    assert summary["suite"]["pairs"] == [
        [list(a), list(b)] for a, b in heldout_pairs(maze_geometry("pointmaze-medium-v0"), 3, 4)
    ]
    assert summary["episodes"] == 3 and summary["success"] == 1.0
    fp = summary["fingerprint"]
    assert set(fp["fields"]) == set(FINGERPRINT_FIELDS) and fp["hash"] == fingerprint_hash(fp["fields"])
    assert fp["fields"]["suite"] == "heldout" and fp["fields"]["ogbench"]
    base = evaluation_plan(None, "pointmaze-medium-v0", 1000, 1000, episodes=10).fingerprint
    for change in ({"episodes": 50}, {"seed": 7000}, {"max_steps": 2000}, {"suite": "heldout"}):
        kw = {"seed": 1000, "max_steps": 1000, "episodes": 10, **change}
        seed, steps = kw.pop("seed"), kw.pop("max_steps")
        other = evaluation_plan(None, "pointmaze-medium-v0", seed, steps, **kw).fingerprint
        assert other["hash"] != base["hash"], change
        assert differing_fields([base["fields"], other["fields"]]), change
    same = evaluation_plan(None, "pointmaze-medium-v0", 1000, 1000, episodes=10).fingerprint
    assert same == base and json.dumps(same) == json.dumps(base)


def test_the_seeds_of_one_cell_share_a_fingerprint_and_per_seed_augmentations_share_their_recipe(tmp_path):
    """A cell's seeds are averaged in one table row only if their fingerprints are equal: the evaluation seed
    counts as its offset from the training seed, augmented data as the data it augmented and the spec without
    its seed."""
    from scots_core.experiment import augmentation_of

    fps = {}
    for seed in (0, 1, 2):
        folder = tmp_path / f"aug-s{seed}"
        folder.mkdir()
        spec = {"seed": seed, "threads": 1, "stitch": {"beta": 2.0}}
        files = {"d-augmented.npz": {}}
        manifest = {
            "kind": "augment",
            "spec": spec,
            "config_hash": f"h{seed}",
            "files": files,
            "input": {"sha256": "o"},
        }
        (folder / "manifest.json").write_text(json.dumps(manifest))
        aug = augmentation_of(folder / "d-augmented.npz")
        assert aug is not None and aug["config_hash"] == f"h{seed}" and aug["input_sha256"] == "o"
        ck = tmp_path / f"ck-s{seed}"
        ck.mkdir()
        saved = {"agent": "gciql", "seed": seed, "dataset_sha256": [f"aug{seed}"], "augmentation": [aug]}
        (ck / "config.json").write_text(json.dumps(saved))
        fps[seed] = evaluation_plan(ck, "pointmaze-medium-v0", VALIDATION.eval_seed(seed), 1000, 10).fingerprint
    assert fps[0] == fps[1] == fps[2]
    assert fps[0]["fields"]["eval_seed_offset"] == 1000 and fps[0]["fields"]["dataset_sha256"] == ["o"]
    test = evaluation_plan(tmp_path / "ck-s1", "pointmaze-medium-v0", TEST.eval_seed(1), 1000, 10).fingerprint
    assert differing_fields([fps[1]["fields"], test["fields"]]) == ["eval_seed_offset"]
    other = tmp_path / "aug-s0" / "manifest.json"
    spec = json.loads(other.read_text())
    spec["spec"]["stitch"]["beta"] = 4.0  # another recipe
    other.write_text(json.dumps(spec))
    assert (
        augmentation_of(tmp_path / "aug-s0" / "d-augmented.npz")["recipe_hash"]
        != augmentation_of(tmp_path / "aug-s1" / "d-augmented.npz")["recipe_hash"]
    )
    assert augmentation_of(tmp_path / "nothing.npz") is None


def test_scots_evaluate_defaults_to_the_cells_step_budget(tmp_path):
    """`scots evaluate` without --max-steps gives HD the budget the reproduction and the pipeline give it."""
    from scots_core.experiment import checkpoint_step_budget

    for agent, data, budget in (
        ("hd", "pointmaze-giant-stitch-v0-augmented.npz", 2000),
        ("hd", "antmaze-large-stitch-v0.npz", 2000),
        ("hd", "pointmaze-large-stitch-v0.npz", 1000),
        ("crl", "antmaze-large-stitch-v0.npz", 1000),
    ):
        ck = tmp_path / f"{agent}-{data}"
        ck.mkdir()
        (ck / "config.json").write_text(json.dumps({"agent": agent, "datasets": [data]}))
        assert checkpoint_step_budget(ck) == budget, (agent, data)
