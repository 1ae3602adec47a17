"""SCoTS on antmaze: the 29-d support check, the torso quaternion, replay error in the real ant, HD's controller
per dataset, and one smoke augmentation of OGBench-protocol ant data through the CLI."""

from __future__ import annotations

import json

import numpy as np
import ogbench
import pytest
from typer.testing import CliRunner

from scots_core.agents import agent_config
from scots_core.augment import load_models
from scots_core.checkpoints import load_stitcher, save_stitcher
from scots_core.cli import app
from scots_core.config import RefineConfig, augment_spec
from scots_core.datasets import Dataset, XYSupport, save_npz
from scots_core.envs import parse_dataset_name
from scots_core.generate import default_generate_config, generate_episodes
from scots_core.hyperparams import hd_controller, hd_step_budget
from scots_core.metrics import ant_posture, replay_error
from scots_core.profiles import ANT_POSTURE_DIMS, ANT_TORSO_QUATERNION
from scots_core.refine import refine_trajectories, unit_quaternions

runner = CliRunner()


@pytest.fixture(scope="module")
def ant_stitch(ant_env):
    cfg = default_generate_config("antmaze-medium-stitch-v0", episodes=16, episode_length=120, seed=3)
    return generate_episodes(cfg, "train", 0, 16, env=ant_env)


def test_support_box_is_the_data_range_in_the_box_dims():
    rng = np.random.default_rng(0)
    states = rng.uniform(0, 1, size=(5000, 5))
    sup = XYSupport.fit(states, 0.25, box_dims=(2, 4), quantile=0.01)
    np.testing.assert_allclose(sup.box_lo, np.quantile(states[:, [2, 4]], 0.01, axis=0))
    np.testing.assert_allclose(sup.box_hi, np.quantile(states[:, [2, 4]], 0.99, axis=0))
    probe = np.array([[0.5, 0.5, 0.5, 9.0, 0.5], [0.5, 0.5, 1.5, 0.5, 0.5], [0.5, 0.5, 0.5, 0.5, -0.2]])
    # dim 3 is not in the box: only the first probe is inside
    assert sup.contains_states(probe).tolist() == [True, False, False]
    assert sup.contains_states(probe[None]).shape == (1, 3)
    assert XYSupport.fit(states, 0.25).contains_states(probe).all()  # no box: xy only
    with pytest.raises(ValueError, match="do not fit"):
        XYSupport.fit(states, 0.25, box_dims=(7,))


def test_unit_quaternions_by_hand():
    s = np.zeros((2, 3, 29), np.float32)
    s[..., 3:7] = [2.0, 0.0, 0.0, 0.0]
    s[1, 0, 3:7] = [0.6, 0.0, 0.0, 0.6]
    s[..., 0] = 7.0
    out = unit_quaternions(s.copy(), ANT_TORSO_QUATERNION)
    np.testing.assert_allclose(np.linalg.norm(out[..., 3:7], axis=-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(out[1, 0, 3:7], [2**-0.5, 0, 0, 2**-0.5], rtol=1e-6)
    np.testing.assert_array_equal(out[..., 0], 7.0)  # other dims untouched
    with pytest.raises(ValueError, match="4 non-negative dims"):
        RefineConfig(unit_quaternion=(3, 4, 5))


def test_profiles_switch_on_the_ant_checks_only_on_antmaze():
    ant = augment_spec("cpu", 0, None, "antmaze-medium-stitch-v0.npz")
    assert ant.refine.unit_quaternion == ANT_TORSO_QUATERNION
    assert ant.stitcher.support_dims == ANT_POSTURE_DIMS == (2, 7, 8, 9, 10, 11, 12, 13, 14)
    point = augment_spec("cpu", 0, None, "pointmaze-medium-stitch-v0.npz")
    assert point.refine.unit_quaternion == () and point.stitcher.support_dims == ()
    paper = augment_spec("paper", 0, None, "antmaze-large-stitch-v0.npz")
    assert paper.stitcher.steps == 1_000_000 and paper.refine.unit_quaternion == ()  # the release's values
    # junction refinement on antmaze's cpu profile only: the stitcher checkpoint is trained on 7-state windows
    assert (ant.refine.junction_horizon, ant.denoiser_config().horizon, ant.stitcher.horizon) == (7, 7, 26)
    assert point.refine.junction_horizon == 0 and paper.refine.junction_horizon == 0
    # φ trains longer on antmaze explore's random-walk data (cpu only); stitch data and pointmaze keep 3000
    explore = augment_spec("cpu", 0, None, "antmaze-large-explore-v0.npz")
    assert (explore.embed.steps, ant.embed.steps, point.embed.steps) == (10_000, 3000, 3000)
    assert explore.stitcher == ant.stitcher and explore.stitch.episode_steps == 2001  # the rest: the family's
    assert augment_spec("paper", 0, None, "antmaze-large-explore-v0").embed.steps == 1_000_000
    assert (
        augment_spec("cpu", 0, {"refine": {"unit_quaternion": []}}, "antmaze-medium-stitch-v0").refine.unit_quaternion
        == ()
    )


def test_hd_controller_and_budget_follow_the_scots_release():
    stitch = agent_config("hd", "smoke", "antmaze-medium-stitch-v0.npz")
    assert stitch.controller.agent == "crl" and (stitch.pointer_step, stitch.goal_tol) == (5, 3.0)
    assert stitch.controller.alpha == 0.1 and stitch.controller.actor_p_random == 0.5  # OGBench antmaze stitch
    explore = agent_config("hd", "smoke", "antmaze-large-explore-v0.npz")
    assert explore.controller.agent == "gciql" and (explore.pointer_step, explore.goal_tol) == (10, 1.0)
    assert explore.high.horizon == 41 and explore.controller.alpha == 0.01
    assert agent_config("hd", "smoke", "pointmaze-large-stitch-v0").controller.agent == "gciql"
    forced = agent_config("hd", "smoke", "antmaze-medium-stitch-v0", {"controller": {"agent": "gciql"}})
    assert forced.controller.agent == "gciql" and forced.pointer_step == 10
    with pytest.raises(ValueError, match="unknown HD controller"):
        agent_config("hd", "smoke", "antmaze-medium-stitch-v0", {"controller": {"agent": "qrl"}})
    budgets = {
        n: hd_step_budget(parse_dataset_name(n))
        for n in (
            "antmaze-medium-stitch-v0",
            "antmaze-large-stitch-v0",
            "antmaze-giant-stitch-v0",
            "antmaze-medium-explore-v0",
            "pointmaze-large-stitch-v0",
            "pointmaze-giant-stitch-v0",
        )
    }
    assert list(budgets.values()) == [1000, 2000, 2000, 2000, 1000, 2000]
    assert hd_controller(parse_dataset_name("antmaze-giant-stitch-v0")) == "crl"


def test_replay_error_splits_xy_and_whole_state(ant_stitch, ant_env):
    err = replay_error(ant_stitch, ant_env, samples=200)
    assert err["data/replay_xy_error_mean"] < 1e-4 and err["data/replay_error_mean"] < 1e-4
    assert ant_stitch.qpos is not None  # replay starts from the stored simulator state, not the observation
    obs = ant_stitch.observations.copy()
    obs[11, 0] += 0.05  # the successor of row 10 moved 5 cm in x: an xy error of 0.05 there
    obs[31, 2] += 0.03  # the successor of row 30 3 cm higher: whole-state error only
    moved = Dataset(obs, ant_stitch.actions, ant_stitch.terminals, qpos=ant_stitch.qpos, qvel=ant_stitch.qvel)
    bad = replay_error(moved, ant_env, samples=0)
    n = bad["data/replay_transitions"]
    assert bad["data/replay_xy_error_max"] == pytest.approx(0.05, abs=1e-4)
    assert bad["data/replay_xy_error_mean"] == pytest.approx(0.05 / n, abs=1e-5)
    assert bad["data/replay_error_mean"] == pytest.approx(0.08 / n, abs=1e-5)


def test_posture_outside_the_reference_range_is_counted(ant_stitch):
    ref = ant_stitch
    inside = ant_posture(ref, ref)
    assert inside["data/posture_outside_fraction"] == 0.0
    # OGBench's reset perturbs every qpos entry by U(-0.1, 0.1), the quaternion too; MuJoCo renormalises it in
    # the first step, so only episode starts are off unit norm
    norm_err = np.abs(np.linalg.norm(ref.observations[:, 3:7], axis=1) - 1.0)
    starts = ref.episode_starts
    assert np.delete(norm_err, starts).max() < 1e-5 and inside["data/quaternion_norm_error_max"] < 0.25
    obs = ref.observations.copy()
    obs[:10, 9] = ref.observations[:, 9].max() + 0.1  # a joint angle beyond anything in the data
    obs[10:20, 3:7] *= 1.3  # and a torso quaternion 30 % too long
    out = ant_posture(Dataset(obs, ref.actions, ref.terminals), ref)
    assert out["data/posture_outside_fraction"] == pytest.approx(10 / len(obs))
    assert out["data/quaternion_norm_error_max"] == pytest.approx(0.3, rel=1e-3)


def test_smoke_augment_on_antmaze_through_the_cli(tmp_path, ant_stitch):
    src = save_npz(tmp_path / "antmaze-medium-stitch-v0.npz", ant_stitch)
    out = tmp_path / "aug"
    args = ["augment", str(src), "--out", str(out), "--profile", "smoke", "--replay-samples", "300"]
    args += ["--set", "stitcher.steps=60", "--set", "stitch.min_xy_displacement=0.5"]
    args += ["--set", "stitcher.min_xy_displacement=0.5"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    train = out / "antmaze-medium-stitch-v0-augmented.npz"
    loaded = ogbench.load_dataset(str(train), compact_dataset=True)
    spec = augment_spec("smoke", 0, None, src.name)
    length = 26 + (spec.stitch.segments - 1) * 25
    assert loaded["observations"].shape == (spec.stitch.num_train * length, 29)
    assert loaded["actions"].shape == (spec.stitch.num_train * length, 8)
    assert np.abs(loaded["actions"]).max() <= 1.0
    # every refined state's torso quaternion has unit norm (float32 rounding); the window endpoints are data
    # states, kept as they are (an episode start's quaternion is off unit norm in OGBench's data)
    interior = np.arange(len(loaded["observations"])) % length % 25 != 0
    q = loaded["observations"][interior, 3:7]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    m = json.loads((out / "manifest.json").read_text())["metrics"]
    for key in ("original", "stitched (unrefined)", "augmented"):
        assert {"data/replay_xy_error_mean", "data/torso_height_mean", "data/posture_outside_fraction"} <= set(m[key])
    assert m["original"]["data/replay_xy_error_mean"] < 1e-4  # OGBench-protocol data replays exactly
    assert "data/junction_xy_error_mean" in m["augmented"]
    aug = m["augmented"]
    # rescued = redrawn and then inside the support; what is neither rescued nor first-draw valid stays stitched
    assert 0 <= aug["data/rescued_window_fraction"] <= aug["data/redrawn_window_fraction"] <= 1
    left = aug["data/redrawn_window_fraction"] - aug["data/rescued_window_fraction"]
    assert aug["data/unrefined_window_fraction"] == pytest.approx(left, abs=1e-9)
    # the stitcher keeps the posture box, and a window outside it is redrawn or left stitched
    model = load_models(out / "checkpoints").stitcher
    assert model.support is not None and model.support.box_dims == ANT_POSTURE_DIMS
    save_stitcher(tmp_path / "copy.pt", model, 29)
    again = load_stitcher(tmp_path / "copy.pt").support
    assert again is not None and again.box_dims == ANT_POSTURE_DIMS
    np.testing.assert_array_equal(again.box_lo, model.support.box_lo)


def test_refinement_redraws_windows_outside_the_posture_box(ant_stitch, tmp_path):
    """A stitcher whose box excludes everything: every window is redrawn R times, then left stitched."""
    from dataclasses import replace

    src = save_npz(tmp_path / "antmaze-medium-stitch-v0.npz", ant_stitch)
    out = tmp_path / "aug"
    res = runner.invoke(
        app, ["augment", str(src), "--out", str(out), "--profile", "smoke", "--replay-samples", "50",
              "--set", "stitch.min_xy_displacement=0.5", "--set", "stitcher.min_xy_displacement=0.5"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    model = load_models(out / "checkpoints").stitcher
    assert model.support is not None
    tight = replace(model.support, box_lo=np.full(9, 1e9), box_hi=np.full(9, 2e9))
    model = replace(model, support=tight)
    traj = np.load(out / "antmaze-medium-stitch-v0-augmented.npz")["observations"][: 26 + 25].reshape(1, 51, 29)
    stats: dict[str, int] = {}
    cfg = RefineConfig(batch_windows=8, resample_invalid=2, unit_quaternion=ANT_TORSO_QUATERNION)
    refined = refine_trajectories(model, traj, cfg, 0, 0, stats)
    assert stats == {"windows": 2, "redrawn": 2, "left_stitched": 2}
    np.testing.assert_array_equal(refined, traj.astype(np.float32))  # kept as given

    # clamping instead: every generated state's posture is moved into the box, nothing is redrawn for it
    lo, hi = np.full(9, -0.05), np.full(9, 0.05)
    lo[0], hi[0] = 0.5, 0.6  # torso height
    everywhere = {"origin": np.array([-1e3, -1e3]), "resolution": 1e3, "occupied": np.ones((3, 3), bool)}
    boxed = replace(model, support=replace(model.support, box_lo=lo, box_hi=hi, **everywhere))
    clamp = cfg.model_copy(update={"clamp_to_support": True})
    stats = {}
    refined = refine_trajectories(boxed, traj, clamp, 0, 0, stats)
    assert stats == {"windows": 2, "redrawn": 0, "left_stitched": 0}
    inner = np.delete(refined[0], [0, 25, 50], axis=0)[:, list(ANT_POSTURE_DIMS)]
    assert (inner >= lo - 1e-7).all() and (inner <= hi + 1e-7).all()
    np.testing.assert_array_equal(refined[0, [0, 25, 50]], traj[0, [0, 25, 50]])  # endpoints are data states


@pytest.mark.usefixtures("ray_session")
def test_antmaze_pipeline_trains_hd_on_the_original_crl(tmp_path):
    """generate -> augment -> train (CRL controller on original, HD on both) -> evaluate, on antmaze."""
    from fastapi.testclient import TestClient
    from service_helpers import AUTH, settings_for, wait_for

    from service.api.app import create_app

    spec = {
        "kind": "pipeline",
        "dataset": "antmaze-medium-stitch-v0",
        "episodes": 12,
        "augment_profile": "smoke",
        "augment_overrides": {"stitch": {"segments": 2}},
        "agents": ["hd"],
        "train_profile": "smoke",
        "eval_episodes": 1,
        "eval_tasks": [1],
        "max_steps": 30,
        "hd_max_steps": 40,
    }
    with TestClient(create_app(settings_for(tmp_path, start_dispatcher=True))) as c:
        job = c.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
        done = wait_for(c, job["id"], timeout=400)
        assert done["status"] == "SUCCEEDED", done["message"]
        children = [c.get(f"/v1/jobs/{i}").json() for i in done["children"]]
        trains = [ch for ch in children if ch["kind"] == "train"]
        assert sorted(t["spec"]["agent"] for t in trains) == ["crl", "hd", "hd"]
        ctrl = next(t for t in trains if t["spec"]["agent"] == "crl")
        for hd in (t for t in trains if t["spec"]["agent"] == "hd"):
            assert hd["spec"]["controller_id"] == ctrl["result"]["checkpoint_id"]
            assert hd["spec"]["train"]["controller"]["agent"] == "crl" and hd["spec"]["train"]["goal_tol"] == 3.0
        evals = [ch for ch in children if ch["kind"] == "evaluate"]
        assert len(evals) == 2 and all(e["spec"]["max_steps"] == 40 for e in evals)


def test_offset_clamp_is_the_training_windows_range_from_either_end():
    import torch

    from scots_core.config import StitcherConfig
    from scots_core.datasets import Normalizer
    from scots_core.diffusion import StitcherModel, build_dit, offset_bounds

    # two 4-state windows in 1-d, start frame: r = displacement from the first state
    r = torch.tensor([[[0.0], [1.0], [2.0], [3.0]], [[0.0], [-1.0], [0.0], [1.0]]])
    ob = offset_bounds(r)
    np.testing.assert_array_equal(ob[0, :, 0], [0, -1, 0, 1])  # min of r_k
    np.testing.assert_array_equal(ob[1, :, 0], [0, 1, 2, 3])  # max of r_k
    np.testing.assert_array_equal(ob[2, :, 0], [-3, -2, -1, 0])  # min of r_k - r_3
    np.testing.assert_array_equal(ob[3, :, 0], [-1, -2, -1, 0])  # max of r_k - r_3
    cfg = StitcherConfig(horizon=4, d_model=8, depth=1, heads=1, clip_denoised=True, clip_offsets=True, frame="start")
    bounds = (np.array([-5.0], np.float32), np.array([5.0], np.float32))
    model = StitcherModel(build_dit(1, cfg), Normalizer(np.zeros(1), np.ones(1)), cfg, bounds, np.ones(1), None, ob)
    lo, hi = model.clip_box(torch.tensor([[2.0], [9.0]]))
    # window ending at 2: position 1 in [max(-1, 2 - 2), min(1, 2 - 2)] = [0, 0]; position 2 in [max(0, 1), min(2, 1)]
    np.testing.assert_array_equal(lo[0, :, 0].numpy(), [0, 0, 1, 2])
    np.testing.assert_array_equal(hi[0, :, 0].numpy(), [0, 0, 1, 2])
    # ending at 9 (further than any window): the boxes do not meet, positions meet half-way, within the global box
    np.testing.assert_array_equal(lo[1, 1:, 0].numpy(), [(1 + 7) / 2, (2 + 8) / 2, 5.0])
    off = StitcherModel(model.ema, model.normalizer, cfg.model_copy(update={"clip_offsets": False}), bounds, np.ones(1))
    assert [t.shape for t in off.clip_box(torch.zeros(2, 1))] == [(1,), (1,)]  # the global box alone
