from __future__ import annotations

import hashlib

import numpy as np
import ogbench
import pytest

from scots_core.datasets import concat, load_npz, save_npz
from scots_core.envs import maze_geometry
from scots_core.generate import default_generate_config, generate_dataset, generate_episodes
from scots_core.metrics import replay_error


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_published_defaults():
    cfg = default_generate_config("pointmaze-medium-stitch-v0")
    assert (cfg.episodes, cfg.episode_length, cfg.action_noise, cfg.val_episodes) == (5000, 201, 0.5, 500)
    assert default_generate_config("pointmaze-giant-navigate-v0").episodes == 500
    assert default_generate_config("pointmaze-giant-navigate-v0").episode_length == 2001
    assert default_generate_config("pointmaze-large-navigate-v0").episode_length == 1001
    assert default_generate_config("pointmaze-medium-explore-v0").episode_length == 501
    with pytest.raises(ValueError, match="OGBench publishes no antmaze-giant-explore"):
        default_generate_config("antmaze-giant-explore-v0")
    with pytest.raises(ValueError, match="unknown dataset name 'antmaze-huge-stitch-v0'"):
        default_generate_config("antmaze-huge-stitch-v0")


def test_stitch_protocol(stitch_small):
    _, ds = stitch_small
    geo = maze_geometry("pointmaze-medium-v0")
    assert ds.num_episodes == 12 and (ds.episode_lengths == 201).all()
    cells = geo.xy_to_cell(ds.observations)
    start, end = cells[ds.episode_starts], cells[ds.episode_ends]
    # goal is exactly 4 BFS cells away and is reached (then the agent hovers there)
    assert (geo.distances[start, end] == 4).mean() >= 0.9
    step = np.linalg.norm(np.diff(ds.observations, axis=0), axis=1)[~ds.terminals[:-1]]
    assert 0.17 < step.mean() < 0.21  # 0.2 * E|clip(d + N(0, .25))|, measured 0.193 in OGBench's data
    np.testing.assert_array_equal(ds.qpos, ds.observations)  # the pointmaze observation is qpos
    assert np.abs(ds.actions).max() <= 1.0


def test_chunks_concatenate_to_the_same_bytes(tmp_path, medium_env):
    cfg = default_generate_config("pointmaze-medium-stitch-v0", episodes=6, seed=11)
    whole = generate_episodes(cfg, "train", 0, 6, env=medium_env)
    parts = [generate_episodes(cfg, "train", 4, 2, env=medium_env), generate_episodes(cfg, "train", 0, 4)]
    chunked = concat([parts[1], parts[0]])  # generated out of order, in a separate env, then concatenated
    assert sha(save_npz(tmp_path / "a.npz", whole)) == sha(save_npz(tmp_path / "b.npz", chunked))


def test_files_are_byte_identical_and_load_with_ogbench(tmp_path):
    cfg = default_generate_config("pointmaze-medium-stitch-v0", episodes=10, seed=5)
    train_a, val_a = generate_dataset(cfg, tmp_path / "a", chunk_episodes=3)
    train_b, val_b = generate_dataset(cfg, tmp_path / "b", chunk_episodes=10)
    assert train_a.name == "pointmaze-medium-stitch-v0.npz" and val_a.name == "pointmaze-medium-stitch-v0-val.npz"
    assert sha(train_a) == sha(train_b) and sha(val_a) == sha(val_b)
    ref = ogbench.load_dataset(str(train_a))
    assert ref["observations"].shape == (10 * 200, 2)
    assert load_npz(val_a).num_episodes == 1  # 10 % extra episodes
    other = generate_dataset(cfg.model_copy(update={"seed": 6}), tmp_path / "c")[0]
    assert sha(other) != sha(train_a)


def test_global_numpy_random_state_is_left_alone(medium_env):
    np.random.seed(123)
    expected = np.random.random()
    np.random.seed(123)
    cfg = default_generate_config("pointmaze-medium-stitch-v0", episodes=1)
    generate_episodes(cfg, "train", 0, 1, env=medium_env)
    assert np.random.random() == expected


def test_navigate_redraws_goals_and_explore_wanders():
    nav = default_generate_config("pointmaze-medium-navigate-v0", episodes=2, episode_length=400)
    ds = generate_episodes(nav, "train", 0, 2)
    geo = maze_geometry("pointmaze-medium-v0")
    cells = geo.xy_to_cell(ds.observations)
    assert len(np.unique(cells[: ds.episode_ends[0] + 1])) > 8  # several goals visited in one episode
    exp = default_generate_config("pointmaze-medium-explore-v0", episodes=2, episode_length=100)
    ds = generate_episodes(exp, "train", 0, 2)
    assert ds.episode_lengths.tolist() == [100, 100]


def test_gymnasium_robotics_backend_same_format(tmp_path):
    cfg = default_generate_config("PointMaze_Medium-v3-stitch", episodes=3, episode_length=120)
    train, _ = generate_dataset(cfg, tmp_path)
    ref = ogbench.load_dataset(str(train), add_info=True)
    assert ref["observations"].shape == (3 * 119, 4)  # x, y, vx, vy
    assert ref["qpos"].shape[1] == 2 and ref["qvel"].shape[1] == 2
    from scots_core.envs import make_env

    env = make_env("PointMaze_Medium-v3")
    err = replay_error(load_npz(train), env, samples=0)
    assert err["data/replay_error_max"] < 1e-5
    env.close()
