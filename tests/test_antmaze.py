"""Antmaze: the shipped expert, OGBench-protocol antmaze data, and evaluation through the real loop."""

from __future__ import annotations

import hashlib

import numpy as np
import ogbench
import pytest

from scots_core.agents import agent_config
from scots_core.agents import train as train_agent
from scots_core.datasets import concat, load_npz, save_npz
from scots_core.envs import make_env, parse_dataset_name
from scots_core.errors import ExpertError
from scots_core.evaluate import OraclePolicy, episode_plan, run_episodes
from scots_core.expert import (
    ACTION_GRID,
    DEFAULT_EXPERT_PATH,
    AntDirectionEnv,
    AntExpert,
    ExpertTrainConfig,
    export_actor,
    gelu_tanh,
    load_expert,
    save_expert,
    train_expert,
)
from scots_core.generate import default_generate_config, generate_dataset, generate_episodes
from scots_core.metrics import MetricsConfig, dataset_metrics, replay_error


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def ant_small(ant_env):
    cfg = default_generate_config("antmaze-medium-stitch-v0", episodes=4, episode_length=60, seed=1)
    return cfg, generate_episodes(cfg, "train", 0, 4, env=ant_env)


def test_names_and_published_setups():
    assert parse_dataset_name("antmaze-large-explore-v0").env_id == "antmaze-large-v0"
    assert parse_dataset_name("antmaze-giant-stitch-v0").family == "antmaze"
    cfg = default_generate_config("antmaze-medium-stitch-v0")
    assert (cfg.episodes, cfg.episode_length, cfg.action_noise) == (5000, 201, 0.2)
    assert default_generate_config("antmaze-large-explore-v0").action_noise == 1.0
    assert default_generate_config("antmaze-large-explore-v0").episodes == 10000
    assert default_generate_config("antmaze-giant-navigate-v0").episode_length == 2001
    assert cfg.expert_sha256 == sha(DEFAULT_EXPERT_PATH)  # provenance: which expert walked the ant
    assert default_generate_config("pointmaze-medium-stitch-v0").expert_sha256 is None
    for bad, msg in (("antmaze-giant-explore-v0", "no antmaze-giant-explore"), ("antmaze-teeny-stitch-v0", "unknown")):
        with pytest.raises(ValueError, match=msg):
            parse_dataset_name(bad)


def test_gelu_is_the_tanh_approximation():
    import torch

    x = np.linspace(-4, 4, 101)
    ref = torch.nn.GELU(approximate="tanh")(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(gelu_tanh(x), ref, atol=1e-12)
    assert gelu_tanh(np.array([0.0]))[0] == 0.0


def test_shipped_expert_loads_with_its_provenance():
    expert = load_expert()
    assert [w.shape for w, _ in expert.weights] == [(256, 29), (256, 256), (8, 256)]
    assert expert.meta["steps"] > 0 and "config" in expert.meta
    a = expert.act(np.zeros((3, 29)))
    assert a.shape == (3, 8) and np.abs(a).max() <= 1.0


def test_expert_actions_do_not_depend_on_the_matmul_summation_order():
    """Another BLAS kernel sums the matmuls in another order (last-bit differences); the grid absorbs them."""
    expert = load_expert()
    obs = np.random.default_rng(3).normal(size=(4000, 29))
    obs[:, -2:] /= np.linalg.norm(obs[:, -2:], axis=1, keepdims=True)
    a = expert.act(obs)
    assert np.array_equal(a / ACTION_GRID, np.round(a / ACTION_GRID))  # multiples of the grid
    # the exact action, to within the grid: rounding moves it by at most half a step
    h = obs
    for i, (w, b) in enumerate(expert.weights):
        h = h @ w.T + b
        h = gelu_tanh(h) if i < len(expert.weights) - 1 else np.tanh(h)
    assert np.abs(a - h).max() <= ACTION_GRID / 2 + 1e-15
    # the same network with its hidden units permuted: every next-layer dot product sums in another order
    rng = np.random.default_rng(4)
    (w0, b0), (w1, b1), (w2, b2) = expert.weights
    p, q = rng.permutation(w0.shape[0]), rng.permutation(w1.shape[0])
    shuffled = AntExpert(((w0[p], b0[p]), (w1[q][:, p], b1[q]), (w2[:, q], b2)), expert.meta)
    raw = obs
    for i, (w, b) in enumerate(shuffled.weights):
        raw = raw @ w.T + b
        raw = gelu_tanh(raw) if i < len(shuffled.weights) - 1 else np.tanh(raw)
    assert 0 < np.abs(raw - h).max() < 1e-12  # the unrounded outputs do differ in their last bits...
    assert np.array_equal(shuffled.act(obs), a)  # ...the actions do not


def test_bad_expert_files_are_named(tmp_path):
    with pytest.raises(ExpertError, match="does not exist"):
        load_expert(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ExpertError, match="not an npz weights file"):
        load_expert(junk)
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, w0=np.zeros((16, 4)), b0=np.zeros(16), w1=np.zeros((8, 16)), b1=np.zeros(8))
    with pytest.raises(ExpertError, match="expected w\\(_, 29\\)"):
        load_expert(wrong)
    with pytest.raises(ExpertError, match="does not exist"):
        default_generate_config("antmaze-medium-stitch-v0", expert=str(tmp_path / "missing.npz"))


def test_training_resumes_and_the_numpy_actor_is_the_sb3_actor(tmp_path):
    from stable_baselines3 import SAC

    cfg = ExpertTrainConfig(steps=300, learning_starts=100, checkpoint_every=150, batch_size=32)
    train_expert(ExpertTrainConfig(**{**cfg.__dict__, "steps": 150}), tmp_path)
    assert load_expert(tmp_path / "ant_expert.npz").meta["steps"] == 150
    path = train_expert(cfg, tmp_path)  # resumes at 150 from the checkpoint
    expert = load_expert(path)
    assert expert.meta["steps"] == 300
    model = SAC.load(tmp_path / "checkpoint" / "model.zip", device="cpu")
    assert model.num_timesteps == 300
    obs = np.random.default_rng(0).normal(size=(6, 29)).astype(np.float32)
    np.testing.assert_allclose(expert.act(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    assert (tmp_path / "learning_curve.json").is_file()
    # export -> save -> load round trip is exact in float32
    round_trip = load_expert(save_expert(tmp_path / "rt.npz", export_actor(model, {"steps": 300})))
    np.testing.assert_allclose(round_trip.act(obs), expert.act(obs), atol=1e-6)


def test_direction_env_rewards_displacement_along_z():
    env = AntDirectionEnv(redraw_every=3, max_episode_steps=10)
    obs, _ = env.reset(seed=4)
    z0 = obs[-2:].copy()
    assert obs.shape == (29,) and abs(np.linalg.norm(z0) - 1) < 1e-6
    before = env._u.data.qpos[:2].copy()
    _, r, *_ = env.step(np.full(8, 0.5, np.float32))
    assert r == pytest.approx(float((env._u.data.qpos[:2] - before) @ z0))
    for _ in range(2):
        obs, *_ = env.step(np.zeros(8, np.float32))
    assert not np.allclose(obs[-2:], z0)  # redrawn after 3 steps
    env.close()


def test_antmaze_data_has_ogbench_format_and_replays(ant_small, ant_env):
    _cfg, ds = ant_small
    assert ds.observations.shape == (240, 29) and ds.actions.shape == (240, 8)
    assert ds.qpos.shape == (240, 15) and ds.qvel.shape == (240, 14)
    np.testing.assert_array_equal(ds.observations, np.concatenate([ds.qpos, ds.qvel], axis=1))
    assert np.abs(ds.actions).max() <= 1.0
    err = replay_error(ds, ant_env, samples=100)
    assert err["data/replay_error_max"] < 1e-4  # float32 storage floor; a wrong action or state would be ~1e-1
    # a wrong action breaks the replay: the check is sensitive
    bad = ds.__class__(**{**ds.__dict__, "actions": np.roll(ds.actions, 1, axis=0)})
    assert replay_error(bad, ant_env, samples=100)["data/replay_error_mean"] > 1e-3
    m = dataset_metrics(ds, ant_env, MetricsConfig(replay_samples=50))
    assert m["data/trajectories"] == 4 and m["data/off_map_fraction"] == 0.0


def test_antmaze_chunks_concatenate_to_the_same_bytes(tmp_path, ant_env):
    cfg = default_generate_config("antmaze-medium-stitch-v0", episodes=3, episode_length=40, seed=7)
    whole = generate_episodes(cfg, "train", 0, 3, env=ant_env)
    parts = [generate_episodes(cfg, "train", 2, 1), generate_episodes(cfg, "train", 0, 2, env=ant_env)]
    assert sha(save_npz(tmp_path / "a.npz", whole)) == sha(save_npz(tmp_path / "b.npz", concat(parts[::-1])))
    train_a, _ = generate_dataset(cfg, tmp_path / "x", chunk_episodes=1)
    assert sha(train_a) == sha(save_npz(tmp_path / "c.npz", concat([whole])))
    ref = ogbench.load_dataset(str(train_a))
    assert ref["observations"].shape == (3 * 39, 29)


def test_expert_with_another_digest_is_refused(tmp_path, ant_env):
    cfg = default_generate_config("antmaze-medium-stitch-v0", episodes=1, episode_length=5)
    other = tmp_path / "other.npz"
    e = load_expert()
    save_expert(other, e.__class__(tuple((w * 0.5, b) for w, b in e.weights), {}))
    with pytest.raises(ExpertError, match="does not match"):
        generate_episodes(cfg.model_copy(update={"expert": str(other)}), "train", 0, 1, env=ant_env)


def test_oracle_with_the_shipped_expert_solves_antmaze_medium():
    """Evaluation is real: OGBench's collection policy reaches the goals through the agents' own loop."""
    env = make_env("antmaze-medium-v0", max_episode_steps=1000, terminate_at_goal=True)
    results = run_episodes(OraclePolicy(env, expert=load_expert()), env, episode_plan([1, 2, 3, 4, 5], 1), 0, 1000)
    env.close()
    assert sum(r.success for r in results) >= 4
    assert all(r.length < 1000 for r in results if r.success)


@pytest.mark.parametrize("agent", ["gcbc", "gciql", "hiql", "crl", "qrl"])
def test_agents_train_and_evaluate_on_antmaze(agent, ant_small, tmp_path):
    _cfg, ds = ant_small
    path = save_npz(tmp_path / "antmaze-medium-stitch-v0.npz", ds)
    acfg = agent_config(agent, "smoke", path)
    expected = {"gciql": 0.3, "crl": 0.1, "qrl": 0.003, "hiql": 3.0}
    if agent in expected:
        assert acfg.alpha == expected[agent]  # OGBench's antmaze values (§11f)
    assert (acfg.actor_p_traj, acfg.actor_p_random) == (0.5, 0.5)
    trained = train_agent(acfg, [load_npz(path)], seed=0)
    env = make_env("antmaze-medium-v0", max_episode_steps=15, terminate_at_goal=True)
    res = run_episodes(trained.policy(), env, episode_plan([1], 1), 0, 15)
    env.close()
    assert res[0].length == 15 and len(res[0].path) == 16


def test_antmaze_explore_hyperparameters():
    cfg = agent_config("gciql", "smoke", "antmaze-large-explore-v0.npz")
    assert (cfg.alpha, cfg.actor_p_random) == (0.01, 1.0)
    assert agent_config("hiql", "smoke", "antmaze-large-explore-v0-augmented.npz").alpha == 10.0
    assert agent_config("hd", "smoke", "antmaze-large-explore-v0.npz").high.horizon == 41
    assert agent_config("gciql", "smoke", "antmaze-giant-stitch-v0.npz").discount == 0.995


def test_worker_processes_write_the_same_bytes(tmp_path):
    cfg = default_generate_config("antmaze-medium-navigate-v0", episodes=4, episode_length=30, seed=3)
    one, one_val = generate_dataset(cfg, tmp_path / "one", chunk_episodes=4)
    two, two_val = generate_dataset(cfg, tmp_path / "two", chunk_episodes=1, workers=2)
    assert sha(one) == sha(two) and sha(one_val) == sha(two_val)


def test_cli_names_bad_antmaze_input(tmp_path):
    from typer.testing import CliRunner

    from service.entry import app

    runner = CliRunner()

    def said(res) -> str:
        return " ".join(res.output.split())  # rich wraps long lines

    res = runner.invoke(app, ["generate", "antmaze-giant-explore-v0", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "OGBench publishes no antmaze-giant-explore" in said(res)
    junk = tmp_path / "junk.npz"
    junk.write_text("hello")
    res = runner.invoke(app, ["generate", "antmaze-medium-stitch-v0", "--out", str(tmp_path), "--expert", str(junk)])
    assert res.exit_code == 2 and "not an npz weights file" in said(res)
    assert not list(tmp_path.glob("antmaze*"))  # nothing written
    res = runner.invoke(app, ["expert", "evaluate", "ant", str(junk)])
    assert res.exit_code == 2 and "not an npz weights file" in said(res)
    res = runner.invoke(app, ["expert", "train", "dog", "--out", str(tmp_path / "e")])
    assert res.exit_code == 2 and "unknown robot 'dog'" in said(res)


def test_ant_posture_by_hand():
    from scots_core.datasets import Dataset
    from scots_core.metrics import ant_posture

    obs = np.zeros((4, 29), np.float32)
    obs[:, 2] = [0.5, 0.7, 0.3, 0.2]  # torso height
    obs[:, 3] = [1.0, 1.0, 0.0, np.cos(np.pi / 8)]  # w
    obs[2, 4] = 1.0  # 180° about x: on its back
    obs[3, 4] = np.sin(np.pi / 8)  # 45° about x: tilted, still upright
    ds = Dataset(observations=obs, actions=np.zeros((4, 8), np.float32), terminals=np.array([0, 1, 0, 1], bool))
    m = ant_posture(ds)
    assert m["data/flipped_fraction"] == 0.25
    assert m["data/torso_height_min"] == pytest.approx(0.2)
    assert m["data/torso_height_mean"] == pytest.approx(0.425)


def test_augmentation_defaults_follow_the_dataset():
    from scots_core.config import augment_spec

    assert augment_spec("smoke", 0, None, "antmaze-large-explore-v0").stitch.episode_steps == 2001  # N = 80
    assert augment_spec("smoke", 0, None, "antmaze-medium-stitch-v0").stitch.episode_steps == 1001
    giant = augment_spec("smoke", 0, {"embed": {"discount": 0.98}}, "data/antmaze-giant-stitch-v0.npz")
    assert giant.stitch.episode_steps == 2001 and giant.embed.discount == 0.98  # overrides win


def test_explore_data_follows_random_directions_with_the_explore_noise(ant_env):
    cfg = default_generate_config("antmaze-medium-explore-v0", episodes=2, episode_length=31, seed=2)
    assert cfg.action_noise == 1.0 and cfg.explore_redraw_every == 10
    ds = generate_episodes(cfg, "train", 0, 2, env=ant_env)
    assert ds.observations.shape == (62, 29)
    # σ = 1 on top of a tanh action: the clip at ±1 binds far more often than with σ = 0.2
    assert np.mean(np.abs(ds.actions) == 1.0) > 0.25
