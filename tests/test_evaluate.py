"""Evaluation on OGBench's tasks with real MuJoCo rollouts; agents through `scots train` / `scots evaluate`."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from scots_core import provenance
from scots_core.cli import app
from scots_core.envs import make_env
from scots_core.evaluate import OraclePolicy, episode_plan, evaluate_checkpoint, parse_tasks, run_episodes, summarize

runner = CliRunner()


@pytest.fixture(scope="module")
def eval_env():
    env = make_env("pointmaze-medium-v0", max_episode_steps=1000, terminate_at_goal=True)
    yield env
    env.close()


def test_parse_tasks():
    assert parse_tasks("1-5") == [1, 2, 3, 4, 5]
    assert parse_tasks("2") == [2]
    assert parse_tasks("1-2,5") == [1, 2, 5]
    for bad in ("0-3", "6", "a", "3-1"):
        with pytest.raises(ValueError, match="tasks"):
            parse_tasks(bad)


def test_oracle_solves_every_task_and_the_episode_stops_at_success(eval_env):
    results = run_episodes(OraclePolicy(eval_env), eval_env, episode_plan([1, 2, 3, 4, 5], 2), seed=0, max_steps=1000)
    assert all(r.success for r in results)
    summary = summarize(results)
    assert summary["success"] == 1.0 and summary["episodes"] == 10
    # task 3 is 2 cells from start to goal, task 1 crosses the maze: the lengths say so
    assert summary["tasks"]["3"]["length_mean"] < summary["tasks"]["1"]["length_mean"] < 400
    path = np.asarray(results[0].path)
    goal_dist = np.linalg.norm(path[-1] - path[0])
    assert len(path) == results[0].length + 1 and goal_dist > 10


class _Still:
    def reset(self, goal, rng):
        pass

    def act(self, obs):
        return np.zeros(2)


def test_a_policy_that_never_moves_fails_with_full_length(eval_env):
    results = run_episodes(_Still(), eval_env, episode_plan([1], 2), seed=0, max_steps=50)
    assert [r.success for r in results] == [False, False] and [r.length for r in results] == [50, 50]


def test_evaluation_is_reproducible_and_identical_across_worker_counts(tmp_path, stitch_small):
    from scots_core.datasets import save_npz

    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    ck = tmp_path / "hd"
    res = runner.invoke(app, ["train", "hd", "--dataset", str(data), "--out", str(ck), "--profile", "smoke"])
    assert res.exit_code == 0, res.output
    # one episode at a time, all four in lockstep, and two workers of two: the same episodes, bit for bit
    _one, r1 = evaluate_checkpoint(ck, "pointmaze-medium-v0", 2, [1, 3], seed=5, max_steps=60, workers=1, batch=1)
    lock, r0 = evaluate_checkpoint(ck, "pointmaze-medium-v0", 2, [1, 3], seed=5, max_steps=60, workers=1)
    _two, r2 = evaluate_checkpoint(ck, "pointmaze-medium-v0", 2, [1, 3], seed=5, max_steps=60, workers=2)
    assert lock["batch"] == 32 and _one["batch"] == 1
    for other in (r0, r2):
        assert [(r.task_id, r.index, r.success, r.length, r.path) for r in r1] == [
            (r.task_id, r.index, r.success, r.length, r.path) for r in other
        ]
    _other, r3 = evaluate_checkpoint(ck, "pointmaze-medium-v0", 2, [1, 3], seed=6, max_steps=60, workers=1)
    assert [r.path for r in r3] != [r.path for r in r1]  # the seed matters
    # planning-time settings reach every worker process: best-of-3 plans, same episodes on 1 and 2 workers
    best = {"plan_samples": 3}
    b1, r4 = evaluate_checkpoint(ck, "pointmaze-medium-v0", 2, [1, 3], seed=5, max_steps=60, workers=1, planning=best)
    _b2, r5 = evaluate_checkpoint(ck, "pointmaze-medium-v0", 2, [1, 3], seed=5, max_steps=60, workers=2, planning=best)
    _b3, r6 = evaluate_checkpoint(
        ck, "pointmaze-medium-v0", 2, [1, 3], seed=5, max_steps=60, workers=1, planning=best, batch=1
    )
    assert [(r.task_id, r.path) for r in r4] == [(r.task_id, r.path) for r in r5] == [(r.task_id, r.path) for r in r6]
    assert [r.path for r in r4] != [r.path for r in r1] and b1["planning"] == best


@pytest.mark.parametrize("agent", ["gcbc", "gciql", "hiql", "crl", "qrl", "hd"])
def test_every_agent_trains_and_evaluates_through_the_cli(tmp_path, stitch_small, agent):
    from scots_core.datasets import save_npz

    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    ck = tmp_path / agent
    res = runner.invoke(
        app,
        [
            "train",
            agent,
            "--dataset",
            str(data),
            "--dataset",
            str(data),
            "--out",
            str(ck),
            "--profile",
            "smoke",
            "--seed",
            "1",
        ],
    )
    assert res.exit_code == 0, res.output
    config = json.loads((ck / "config.json").read_text())
    assert config["agent"] == agent and config["seed"] == 1 and len(config["datasets"]) == 2
    assert config["commit"] == provenance.run_commit() != "unknown"  # the code that trained it
    digest = hashlib.sha256(data.read_bytes()).hexdigest()
    assert config["dataset_sha256"] == [digest, digest]  # the bytes it trained on
    assert config["machine"] == provenance.machine()  # and the CPU that trained it
    history = json.loads((ck / "train_metrics.json").read_text())
    assert history and all(np.isfinite(v) for row in history for v in row.values() if isinstance(v, float))
    # its episodes in lockstep, 3 at a time (a slot refilled as one ends: forwards of 3 rows, padded) and 10 at
    # a time (forwards above the row floor), are its episodes alone, bit for bit
    kw = {"seed": 3, "max_steps": 25, "keep_paths": 5}
    _, alone = evaluate_checkpoint(ck, "pointmaze-medium-v0", 5, [1, 2], batch=1, **kw)
    for batch in (3, 10):
        _, together = evaluate_checkpoint(ck, "pointmaze-medium-v0", 5, [1, 2], batch=batch, **kw)
        assert [r.path for r in alone] == [r.path for r in together]
    assert len({str(r.path) for r in alone}) == 10
    res = runner.invoke(
        app,
        ["evaluate", str(ck), "--env", "pointmaze-medium-v0", "--episodes", "1", "--tasks", "2", "--max-steps", "30"],
    )
    assert res.exit_code == 0, res.output
    out = json.loads((ck / "eval-pointmaze-medium-v0.json").read_text())
    assert out["episodes"] == 1 and set(out["tasks"]) == {"2"} and 0.0 <= out["success"] <= 1.0
    assert out["episodes_detail"][0]["length"] <= 30
    assert (ck / "eval-pointmaze-medium-v0.png").stat().st_size > 5_000
    # --protocol: evaluated as the table's cell is (scots_core.experiment.cell_evaluation), into its record
    short = ["evaluate", str(ck), "--env", "pointmaze-medium-v0", "--tasks", "2", "--max-steps", "20"]
    res = runner.invoke(app, [*short, "--protocol", "test", "--episodes", "1"])
    assert (
        res.exit_code == 2 and "50 episodes" in _said(res) and not (ck / "eval-pointmaze-medium-v0-test.json").exists()
    )
    res = runner.invoke(app, [*short, "--protocol", "test", "--seed", "3"])
    assert res.exit_code == 2 and "sets the seeds" in _said(res)
    res = runner.invoke(app, [*short, "--protocol", "validation", "--episodes", "1"])
    assert res.exit_code == 0, res.output
    out = json.loads((ck / "eval-pointmaze-medium-v0.json").read_text())
    assert out["seed"] == 1001 and out["fingerprint"]["fields"]["eval_seed_offset"] == 1000  # trained with seed 1
    # planning-time settings: an HD checkpoint takes them (recorded in the JSON), any other agent refuses them
    base = ["evaluate", str(ck), "--env", "pointmaze-medium-v0", "--episodes", "1", "--tasks", "2", "--max-steps", "20"]
    best = tmp_path / "best4.json"
    res = runner.invoke(app, [*base, "--set", "plan_samples=4", "--json", str(best)])
    if agent != "hd":
        assert res.exit_code == 2 and "HD checkpoints only" in _said(res) and not best.exists()
        return
    assert res.exit_code == 0, res.output
    assert json.loads(best.read_text())["planning"] == {"plan_samples": 4}
    for bad, said in (("high.horizon=3", "not a planning setting"), ("plan_samples=0", "plan_samples")):
        res = runner.invoke(app, [*base, "--set", bad, "--json", str(tmp_path / "bad.json")])
        assert res.exit_code == 2 and said in _said(res), res.output
    assert not (tmp_path / "bad.json").exists()


def _said(res) -> str:
    return " ".join(res.output.split())  # rich wraps long messages


def test_train_and_evaluate_errors_name_the_problem(tmp_path):
    res = runner.invoke(app, ["train", "sac", "--dataset", "x.npz", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "unknown agent 'sac'" in _said(res)
    res = runner.invoke(
        app, ["train", "gciql", "--dataset", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 2 and "no such file" in _said(res)
    res = runner.invoke(app, ["train", "gciql", "--dataset", "x.npz", "--out", str(tmp_path / "o"), "--set", "nope=1"])
    assert res.exit_code == 2 and "nope" in _said(res)
    res = runner.invoke(app, ["evaluate", str(tmp_path), "--env", "pointmaze-medium-v0"])
    assert res.exit_code == 2 and "not a checkpoint directory" in _said(res)
    res = runner.invoke(app, ["evaluate", str(tmp_path), "--env", "pointmaze-medium-v0", "--tasks", "7"])
    assert res.exit_code == 2 and "outside 1..5" in _said(res)
    assert not (tmp_path / "o").exists()


def test_hd_evaluates_with_another_controller_and_refuses_one_that_cannot_drive_it(tmp_path, stitch_small):
    """`scots evaluate HD --controller GCRL`: the trained plans followed by another GCIQL/CRL checkpoint (does the
    planner or the controller limit HD?), recorded in the JSON and written beside the HD's own record."""
    import torch

    from scots_core.agents.checkpoint import load_trained
    from scots_core.datasets import save_npz

    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    hd, low = tmp_path / "hd", tmp_path / "other" / "gciql-s3"
    for agent, out, seed in (("hd", hd, "0"), ("gciql", low, "3")):
        cmd = ["train", agent, "--dataset", str(data), "--out", str(out), "--profile", "smoke", "--seed", seed]
        res = runner.invoke(app, cmd)
        assert res.exit_code == 0, res.output
    swapped = load_trained(hd, "cpu", controller=low)
    own, theirs = load_trained(hd, "cpu").hd[2].state_dict(), load_trained(low, "cpu").agent.state_dict()
    got = swapped.hd[2].state_dict()
    assert all(torch.equal(got[k], theirs[k]) for k in theirs) and not all(torch.equal(got[k], own[k]) for k in own)
    assert swapped.cfg.controller.agent == "gciql"

    base = ["evaluate", str(hd), "--env", "pointmaze-medium-v0", "--episodes", "1", "--tasks", "2", "--max-steps", "20"]
    res = runner.invoke(app, [*base, "--controller", str(low)])
    assert res.exit_code == 0, res.output
    record = json.loads((hd / "eval-pointmaze-medium-v0-controller-other-gciql-s3.json").read_text())
    assert record["controller"]["path"] == str(low) and record["controller"]["agent"] == "gciql"
    assert record["controller"]["seed"] == 3 and not (hd / "eval-pointmaze-medium-v0.json").exists()

    moved = tmp_path / "wide"
    moved.mkdir()
    (moved / "config.json").write_text((low / "config.json").read_text())
    ck = torch.load(low / "agent.pt", weights_only=True)
    torch.save({**ck, "dims": [29, 8]}, moved / "agent.pt")  # an antmaze-sized agent
    for bad, said in (
        (hd, "not GCIQL or CRL"),
        (moved, "sizes (29, 8)"),
        (tmp_path / "nowhere", "no agent.pt"),
    ):
        res = runner.invoke(app, [*base, "--controller", str(bad), "--json", str(tmp_path / "bad.json")])
        assert res.exit_code == 2 and said in _said(res), res.output
    res = runner.invoke(app, ["evaluate", str(low), "--env", "pointmaze-medium-v0", "--controller", str(low)])
    assert res.exit_code == 2 and "only HD has a controller" in _said(res)
    res = runner.invoke(app, ["evaluate", "oracle", "--env", "pointmaze-medium-v0", "--controller", str(low)])
    assert res.exit_code == 2 and "oracle has no controller" in _said(res)
    assert not (tmp_path / "bad.json").exists()
