"""The experiment scripts researchers run (experiments/): their tables and measures on small inputs."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from scots_core import provenance
from scots_core.cli import app
from scots_core.datasets import save_npz
from scots_core.suites import VALIDATION

VALIDATION_ARGS = {"protocol": VALIDATION, "suites": ["ogbench"]}  # reproduce.py's defaults, for run_cell


def _script(name: str) -> ModuleType:
    path = Path(__file__).parents[1] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_reproduce_table_reads_each_cells_record_only(tmp_path):
    reproduce = _script("reproduce")
    for data, seed, success in (("original", 0, 0.2), ("original", 1, 0.4), ("scots", 0, 0.5)):
        ck = tmp_path / "medium" / data / f"hiql-s{seed}"
        ck.mkdir(parents=True)
        (ck / "eval-pointmaze-medium-v0.json").write_text(json.dumps({"success": success}))
        (ck / "eval-pointmaze-medium-v0.run.json").write_text(json.dumps({"seconds": 3.0}))  # how it ran
        (ck / "eval-best8.json").write_text(json.dumps({"success": 1.0}))  # another evaluation of the cell
    text = reproduce.table(tmp_path, ["medium"], ["hiql"])
    assert "| pointmaze-medium-stitch | hiql | 30±14 | 50±0 | 2/1 |" in text
    cells = json.loads((tmp_path / "table.json").read_text())
    assert cells["medium/original/hiql"] == {"s0": 20.0, "s1": 40.0} and cells["medium/scots/hiql"] == {"s0": 50.0}


def test_reproduce_export_records_each_cell_with_its_config_and_the_command(tmp_path):
    reproduce = _script("reproduce")
    for seed, success in ((0, 0.2), (1, 0.4)):
        ck = tmp_path / "medium" / "original" / f"hiql-s{seed}"
        ck.mkdir(parents=True)
        ev = {"success": success, "episodes": 50, "seed": 1000 + seed, "max_steps": 1000, "planning": None}
        ev["tasks"] = {"1": {"success": success, "episodes": 10}}
        (ck / "eval-pointmaze-medium-v0.json").write_text(json.dumps(ev))
        (ck / "eval-pointmaze-medium-v0.run.json").write_text(json.dumps({"seconds": 3.0}))
        meta = {"config_hash": f"h{seed}", "config": {"agent": "hiql", "steps": 5}, "train_seconds": 7.5}
        meta["dataset_sha256"] = [f"d{seed}"]
        meta["machine"] = {"cpu": f"cpu{seed}"}
        (ck / "config.json").write_text(json.dumps(meta))
    (tmp_path / "medium" / "augmented").mkdir(parents=True)
    (tmp_path / "medium" / "augmented" / "manifest.json").write_text(json.dumps({"config_hash": "a", "spec": {}}))
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    (data_dir / "pointmaze-medium-stitch-v0.npz").write_bytes(b"rows")
    out = tmp_path / "export.json"
    reproduce.main(
        ["--table-only", "--datasets", "medium", "--agents", "hiql", "--out", str(tmp_path), "--export", str(out),
         "--data-dir", str(data_dir)]
    )  # fmt: skip
    res = json.loads(out.read_text())
    assert res["command"].endswith(f"--data-dir {data_dir}") and res["commit"] and res["date"]
    digest = hashlib.sha256(b"rows").hexdigest()  # the original file's bytes, as found when exporting
    assert res["data"] == {"medium": {"original": {"file": "pointmaze-medium-stitch-v0.npz", "sha256": digest}}}
    assert res["augmentations"] == {"medium/augmented": {"config_hash": "a", "spec": {}}}
    cell = res["cells"]["medium/original/hiql"]
    assert cell["mean"] == 30.0 and abs(cell["std"] - 14.142) < 1e-3
    s1 = cell["seeds"]["s1"]
    assert s1["success"] == 40.0 and s1["per_task"] == {"1": 40.0} and s1["eval"]["seed"] == 1001
    assert (s1["config_hash"], s1["train_seconds"], s1["eval_seconds"], s1["config"]["steps"]) == ("h1", 7.5, 3.0, 5)
    assert s1["dataset_sha256"] == ["d1"] and s1["machine"] == {"cpu": "cpu1"}
    assert res["machine"] == provenance.machine()  # the CPU whose data digests these are
    assert "medium/scots/hiql" not in res["cells"]  # no finished cell, no entry


def test_task_windows_counts_each_tasks_routes_and_prints_the_planners_success(tmp_path, stitch_small, medium_env):
    from scots_core.metrics import dataset_metrics, task_windows, trajectory_cells
    from scots_core.suites import task_distances

    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    record = tmp_path / "eval.json"
    record.write_text(json.dumps({"tasks": {str(k): {"success": k / 10} for k in range(1, 6)}}))
    script = _script("task_windows")
    out = tmp_path / "windows.json"
    args = ["--env", "pointmaze-medium-v0", "--rows", "50", "--success", str(record), "--out", str(out)]
    script.main([str(data), *args])
    got = json.loads(out.read_text())
    assert got["rows"] == 50 and got["task_bfs"] == task_distances(medium_env.geometry)
    entry = got["datasets"][data.name]
    assert entry["sha256"] == provenance.sha256_file(data) and entry["trajectories"] == ds.num_episodes
    want = task_windows(ds, medium_env.geometry, trajectory_cells(ds, medium_env.geometry), 50)
    m = dataset_metrics(ds, medium_env, replay=False)
    for k in range(1, 6):
        row = entry["tasks"][str(k)]
        assert row["through_start"] == want[f"data/task{k}_through_start"]
        assert row["windows"] == want[f"data/task{k}_windows"] <= row["reach_later"]
        assert row["reach_later"] == m[f"data/task{k}_trajectories"]
        assert row["success"] == k / 10
    with pytest.raises(SystemExit) as bad:  # more records than datasets: refused before anything is read
        script.main([str(data), "--env", "pointmaze-medium-v0", "--success", str(record), "--success", str(record)])
    assert bad.value.code == 2


def test_hd_plans_judges_and_evaluates_each_planning_setting(tmp_path, stitch_small, monkeypatch):
    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    ck = tmp_path / "hd"
    res = CliRunner().invoke(app, ["train", "hd", "--dataset", str(data), "--out", str(ck), "--profile", "smoke"])
    assert res.exit_code == 0, res.output
    hd_plans = _script("hd_plans")
    out = tmp_path / "plans.json"
    hd_plans.main(
        [str(ck), "--env", "pointmaze-medium-v0", "--plans", "2", "--planning", "plan_samples=1",
         "--planning", "plan_samples=3,replan_every=20", "--episodes", "1", "--max-steps", "20", "--out", str(out),
         "--data-dir", str(tmp_path)]
    )  # fmt: skip
    rows = json.loads(out.read_text())["checkpoints"]
    assert list(rows) == [f"{ck} [plan_samples=1]", f"{ck} [plan_samples=3,replan_every=20]"]
    for row, n in zip(rows.values(), (1, 3), strict=True):
        assert row["plan_samples"] == n and row["eval"]["seed"] == 1000 and 0 <= row["success"] <= 1
        assert 0 <= row["plans"]["plan/wall_point_fraction"] <= 1 and set(row["per_task_success"]) == set("12345")
        assert row["data"]["plan/valid_fraction"] == 1.0  # real windows of the training data are wall-free
    assert json.loads(out.read_text())["meta"]["complete"] is True
    # a run stopped part-way leaves the settings it finished, marked incomplete
    evaluate, calls = hd_plans.evaluate_checkpoint, []

    def stops_at_the_second(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*a, **kw)

    monkeypatch.setattr(hd_plans, "evaluate_checkpoint", stops_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        hd_plans.main(
            [str(ck), "--env", "pointmaze-medium-v0", "--plans", "2", "--planning", "replan_every=10",
             "--planning", "replan_every=20", "--episodes", "1", "--max-steps", "20", "--out", str(out)]
        )  # fmt: skip
    part = json.loads(out.read_text())
    assert part["meta"]["complete"] is False and list(part["checkpoints"]) == [f"{ck} [replan_every=10]"]
    assert 0 <= part["checkpoints"][f"{ck} [replan_every=10]"]["success"] <= 1


def test_hd_ceiling_sends_the_cells_own_controller_along_the_mazes_shortest_path(tmp_path, stitch_small, monkeypatch):
    from scots_core.agents.checkpoint import load_trained
    from scots_core.envs import make_env, maze_geometry
    from scots_core.metrics import path_metrics

    hd_ceiling = _script("hd_ceiling")
    geo = maze_geometry("pointmaze-medium-v0")
    for task in geo.tasks:
        start = geo.ij_to_xy(np.array(task.init_ij, float))
        goal = geo.ij_to_xy(np.array(task.goal_ij, float)) + 0.3  # a goal off its cell's centre, as OGBench's
        path = hd_ceiling.bfs_plan(geo, start, goal, 0.2)
        assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
        assert np.linalg.norm(np.diff(path, axis=0), axis=-1).max() <= 0.2 + 1e-9
        m = path_metrics(path[None], geo)
        assert m["plan/wall_point_fraction"] == 0 and m["plan/valid_fraction"] == 1
        cells = geo.xy_to_cell(path)
        visited = [int(c) for i, c in enumerate(cells) if i == 0 or c != cells[i - 1]]
        assert len(visited) == len(set(visited)) == geo.distances[cells[0], cells[-1]] + 1  # a shortest path
    off = hd_ceiling.bfs_plan(geo, np.array([-100.0, -100.0]), start, 0.2)  # off the map: straight to the goal
    assert np.allclose(off[-1], start) and np.allclose(np.diff(off, axis=0).std(0), 0, atol=1e-9)

    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    ck = tmp_path / "hd"
    res = CliRunner().invoke(app, ["train", "hd", "--dataset", str(data), "--out", str(ck), "--profile", "smoke"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "ceiling.json"
    hd_ceiling.main(
        [str(ck), "--env", "pointmaze-medium-v0", "--episodes", "1", "--max-steps", "30", "--out", str(out)]
    )
    r = json.loads(out.read_text())["results"][str(ck)]
    assert r["controller"] == "gciql" and r["own_plans"] is None  # the cell was never evaluated
    assert r["eval"] == {"episodes": 1, "seed": 1000, "max_steps": 30, "spacing": 0.2}
    assert set(r["bfs_plans"]["per_task"]) == set("12345") and 0 <= r["bfs_plans"]["success"] <= 1
    assert r["execution"] == {"pointer_step": 10, "goal_tol": 1.0, "replan_every": 50}
    # the policy is HD's execution with the BFS path as its plan
    env = make_env("pointmaze-medium-v0")
    hd = load_trained(ck, "cpu").policy()
    policy = hd_ceiling.BFSPlanHD(hd.high, hd.low, hd.controller, hd.cfg, env.geometry, 0.2)
    obs, goal = env.reset_task(2, 0)
    policy.reset(goal, np.random.default_rng(0))
    assert policy.act(obs).shape == (2,)
    assert np.allclose(policy.plan_xy, hd_ceiling.bfs_plan(env.geometry, obs[:2], goal[:2], 0.2))
    assert policy.pointer == 10
    env.close()

    # a controller's budget curve: its snapshots follow the BFS plans without any HD checkpoint
    ctrl = tmp_path / "gciql"
    args = ["train", "gciql", "--dataset", str(data), "--out", str(ctrl), "--profile", "smoke", "--seed", "1"]
    res = CliRunner().invoke(app, [*args, "--snapshot-steps", "10"])
    assert res.exit_code == 0, res.output
    curve = tmp_path / "curve.json"
    argv = ["--controllers", str(ctrl / "step-10"), str(ctrl), "--env", "pointmaze-medium-v0", "--episodes", "1"]
    hd_ceiling.main([*argv, "--max-steps", "30", "--out", str(curve)])
    saved = json.loads(curve.read_text())
    assert saved["complete"] is True
    steps = {k: r["controller_steps"] for k, r in saved["results"].items()}
    assert steps == {str(ctrl / "step-10"): 10, str(ctrl): 20}
    for r in saved["results"].values():
        assert r["controller"] == "gciql" and r["eval"]["seed"] == 1001 and r["eval"]["protocol"] == "validation"
        assert r["execution"] == {"pointer_step": 10, "goal_tol": 1.0, "replan_every": 50}
        assert r["measured"]["commit"] == saved["commit"]
    # resumed with the same --out: what was measured with equal settings is kept, the rest is evaluated
    runs: list[int] = []
    follow = hd_ceiling.follow_bfs
    monkeypatch.setattr(hd_ceiling, "follow_bfs", lambda *a: runs.append(a[3]) or follow(*a))
    hd_ceiling.main([*argv, "--max-steps", "30", "--out", str(curve)])
    assert runs == [] and json.loads(curve.read_text())["results"] == saved["results"]
    hd_ceiling.main([*argv, "--max-steps", "20", "--out", str(curve)])  # another budget: measured again
    again = json.loads(curve.read_text())["results"]
    assert len(runs) == 2 and all(r["eval"]["max_steps"] == 20 for r in again.values())
    hd_ceiling.main([*argv, "--max-steps", "20", "--out", str(curve), "--redo"])
    assert len(runs) == 4


def test_hd_levels_walks_subgoal_polylines_and_judges_each_variant(tmp_path, stitch_small):
    hd_levels = _script("hd_levels")
    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    out = tmp_path / "levels.json"
    argv = [str(data), "--env", "pointmaze-medium-v0", "--plans", "8", "--work", str(tmp_path / "work"),
            "--variant", "dit=steps=3,d_model=16,depth=1,heads=2",
            "--variant", "mlp=denoiser=mlp,d_model=16,depth=1,steps=3",
            "--sampling", "", "--sampling", "temperature=1.0", "--best-of", "3", "4", "--out", str(out)]  # fmt: skip
    hd_levels.main(argv)
    res = json.loads(out.read_text())
    assert list(res["variants"]) == ["dit", "dit (temperature=1.0)", "mlp", "mlp (temperature=1.0)"]
    for r in res["variants"].values():
        assert r["subgoals"]["plan/paths"] == 40 and 0 <= r["walk/valid_fraction"] <= 1
        assert 0 <= r["best_of_8"]["outside_support"] <= r["outside_support"] <= 1  # the best of 8 is no worse
        assert list(r["best_of"]) == ["4", "8"]  # --best-of 3 does not divide 8 plans per task: left out
        assert r["best_of"]["8"]["outside_support"] <= r["best_of"]["4"]["outside_support"]  # best of more draws
    assert res["variants"]["mlp (temperature=1.0)"]["sampling"] == {"temperature": 1.0}
    # medium's tasks are 10, 10, 6, 10 and 8 BFS cells long; HD's 9 subgoals fitted to 201-row episodes span 201 rows
    span = res["data_span"]
    assert span["rows"] == 201 and {k: v["bfs"] for k, v in span["per_task"].items()} == {
        "1": 10,
        "2": 10,
        "3": 6,
        "4": 10,
        "5": 8,
    }
    assert all(0 <= v["windows_at_least"] <= 1 for v in span["per_task"].values())
    assert span["per_task"]["3"]["windows_at_least"] >= span["per_task"]["1"]["windows_at_least"]  # shorter task
    for r in res["variants"].values():
        assert set(r["per_task"]) == {"1", "2", "3", "4", "5"}
        walls = [v["subgoal_wall_fraction"] for v in r["per_task"].values()]
        assert np.isclose(np.mean(walls), r["subgoal_wall_fraction"])  # 8 plans per task: the mean of the tasks
    first = res["variants"]["mlp"]["train_seconds"]
    hd_levels.main(argv)  # the trained models are reused, not retrained
    assert json.loads(out.read_text())["variants"]["mlp"]["train_seconds"] == first
    # --snapshots: the EMA model at earlier steps of the same run, judged as NAME@STEP before the whole run
    curve = [str(data), "--env", "pointmaze-medium-v0", "--plans", "8", "--work", str(tmp_path / "work"),
             "--variant", "mlp=denoiser=mlp,d_model=16,depth=1,steps=3", "--snapshots", "1", "2", "9",
             "--sampling", "", "--sampling", "project=true", "--out", str(out)]  # fmt: skip
    hd_levels.main(curve)
    res = json.loads(out.read_text())
    # 9 is past the run's 3 steps: left out
    assert [k for k in res["variants"] if "project" not in k] == ["mlp@1", "mlp@2", "mlp"]
    assert res["variants"]["mlp (project=true)"]["sampling"] == {"project": True}
    assert [r["steps_trained"] for r in res["variants"].values()] == [1, 1, 2, 2, 3, 3]
    secs = [r["train_seconds"] for r in res["variants"].values()]
    assert secs == sorted(secs) and res["variants"]["mlp"]["train_seconds"] != first  # retrained for its snapshots
    meta = json.loads((tmp_path / "work" / "mlp" / "high.json").read_text())
    assert [row[0] for row in meta["log"]][-1] == 3 and set(meta["snapshot_seconds"]) == {"1", "2"}
    hd_levels.main(curve)  # snapshots kept: nothing retrained
    assert [r["train_seconds"] for r in json.loads(out.read_text())["variants"].values()] == secs
    assert not list((tmp_path / "work" / "mlp").glob("resume-*"))  # a finished training leaves no loop state


def test_hd_levels_training_killed_at_a_snapshot_resumes_to_the_same_models(
    tmp_path, stitch_small, monkeypatch, capsys
):
    """A high-level curve stopped on the way (here: right after its first snapshot) and run again resumes
    from the loop state it kept: the same snapshots and final model, byte for byte, as one uninterrupted run."""
    from scots_core.checkpoints import load_stitcher

    hd_levels = _script("hd_levels")
    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)

    def argv(work: Path) -> list[str]:
        return [str(data), "--env", "pointmaze-medium-v0", "--plans", "2", "--work", str(work),
                "--variant", "mlp=denoiser=mlp,d_model=16,depth=1,steps=6", "--snapshots", "2", "4",
                "--out", str(work / "out.json")]  # fmt: skip

    hd_levels.main(argv(tmp_path / "whole"))
    monkeypatch.setattr(hd_levels, "RESUME_EVERY_STEPS", 1)  # the loop state written at every step
    save = hd_levels.save_stitcher

    def stop_after_first_snapshot(path, model, *a):
        save(path, model, *a)
        if path.name == "high@2.pt":
            raise KeyboardInterrupt

    monkeypatch.setattr(hd_levels, "save_stitcher", stop_after_first_snapshot)
    with pytest.raises(KeyboardInterrupt):
        hd_levels.main(argv(tmp_path / "cut"))
    assert list((tmp_path / "cut" / "mlp").glob("resume-*/hd_high.pt"))
    monkeypatch.setattr(hd_levels, "save_stitcher", save)
    capsys.readouterr()
    hd_levels.main(argv(tmp_path / "cut"))
    assert "mlp: resuming after step" in capsys.readouterr().out
    for name in ("high@2.pt", "high@4.pt", "high.pt"):
        a, b = (load_stitcher(tmp_path / w / "mlp" / name) for w in ("whole", "cut"))
        sa, sb = a.ema.state_dict(), b.ema.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa), name
    meta = json.loads((tmp_path / "cut" / "mlp" / "high.json").read_text())
    assert set(meta["snapshot_seconds"]) == {"2", "4"}
    assert not list((tmp_path / "cut" / "mlp").glob("resume-*"))


def reproduce_hash(spec):
    from scots_core.config import config_hash

    return config_hash(spec)


def _fake_augmented(out_dir, original, spec):
    """What an augmentation leaves for the runner to find: the augmented file and its manifest's spec."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{Path(original).stem}-augmented.npz").write_bytes(b"")
    manifest = {"spec": spec.model_dump(mode="json"), "config_hash": reproduce_hash(spec)}
    (out_dir / "manifest.json").write_text(json.dumps(manifest))


def test_reproduce_augments_with_the_runs_thread_count(tmp_path, monkeypatch, stitch_small):
    """`--threads 1` (a run pinned to one core) reaches the augmentation too: two torch threads time-sharing one
    core ran the cpu augmentation several times slower."""
    reproduce = _script("reproduce")
    _, ds = stitch_small
    save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    specs = []

    def fake_augment(original, out_dir, spec, checkpoints=None):  # records the spec the runner asks for
        specs.append(spec)
        _fake_augmented(out_dir, original, spec)

    monkeypatch.setattr(reproduce, "augment", fake_augment)
    files = reproduce.dataset_files(
        "medium", tmp_path, tmp_path / "out", "smoke", ["original", "scots", "scots-norefine"], 1
    )
    assert [s.threads for s in specs] == [1, 1] and [s.refine.enabled for s in specs] == [True, False]
    assert files["scots"].name == "pointmaze-medium-stitch-v0-augmented.npz"


def test_reproduce_refuses_an_augmented_folder_made_with_another_spec(tmp_path, monkeypatch, stitch_small):
    """An existing augmented file is reused only when its manifest's spec is the one the run resolves to (threads
    aside): a folder made with another profile, or copied in from an experiment, would mislabel every cell."""
    reproduce = _script("reproduce")
    save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    calls = []
    monkeypatch.setattr(reproduce, "augment", lambda original, out_dir, spec, checkpoints=None: calls.append(spec))
    aug = tmp_path / "out" / "augmented"
    spec = reproduce.augment_spec("smoke", 0, {"threads": 3}, "pointmaze-medium-stitch-v0.npz")
    _fake_augmented(aug, tmp_path / "pointmaze-medium-stitch-v0.npz", spec)
    files = reproduce.dataset_files("medium", tmp_path, tmp_path / "out", "smoke", ["original", "scots"], 1)
    assert files["scots"].exists() and calls == []  # made on 3 threads, asked on 1: the same data, reused

    gated = reproduce.augment_spec("smoke", 0, {"stitch": {"max_junction_gap": 0.5}}, "pointmaze-medium-stitch-v0.npz")
    _fake_augmented(aug, tmp_path / "pointmaze-medium-stitch-v0.npz", gated)
    with pytest.raises(SystemExit, match=r"stitch\.max_junction_gap"):
        reproduce.dataset_files("medium", tmp_path, tmp_path / "out", "smoke", ["original", "scots"], 1)
    (aug / "manifest.json").unlink()
    with pytest.raises(SystemExit, match=r"without manifest\.json"):
        reproduce.dataset_files("medium", tmp_path, tmp_path / "out", "smoke", ["original", "scots"], 1)
    assert calls == []  # nothing was augmented over the folder


def test_reproduce_augment_set_changes_the_profile_for_both_variants_and_rejects_a_bad_field(
    tmp_path, monkeypatch, stitch_small, capsys
):
    reproduce = _script("reproduce")
    save_npz(tmp_path / "data" / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    specs = []

    def fake_augment(original, out_dir, spec, checkpoints=None):
        specs.append(spec)
        _fake_augmented(out_dir, original, spec)

    monkeypatch.setattr(reproduce, "augment", fake_augment)
    base = ["--datasets", "medium", "--prepare-only", "--out", str(tmp_path / "out"), "--data-dir"]
    base += [str(tmp_path / "data"), "--data", "scots", "scots-norefine", "--augment-profile", "smoke"]
    reproduce.main([*base, "--augment-set", "stitch.max_junction_gap=0.5", "--augment-set", "refine.bf16=false"])
    assert [s.stitch.max_junction_gap for s in specs] == [0.5, 0.5]
    assert [(s.refine.enabled, s.refine.bf16) for s in specs] == [(True, False), (False, False)]
    for bad in ("stitch.no_such_field=1", "stitch.max_junction_gap=-1", "nodot"):
        with pytest.raises(SystemExit) as e:
            reproduce.main([*base, "--augment-set", bad])
        assert e.value.code == 2 and "--augment-set" in capsys.readouterr().err
    assert len(specs) == 2  # the bad runs made nothing


def test_reproduce_prepare_only_makes_the_data_and_trains_no_cell(tmp_path, monkeypatch, stitch_small, capsys):
    reproduce = _script("reproduce")
    save_npz(tmp_path / "data" / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    made = []

    def fake_augment(original, out_dir, spec, checkpoints=None):
        made.append(out_dir.name)
        _fake_augmented(out_dir, original, spec)

    def no_cell(*a, **k):
        raise AssertionError("--prepare-only trained a cell")

    monkeypatch.setattr(reproduce, "augment", fake_augment)
    monkeypatch.setattr(reproduce, "run_cell", no_cell)
    out = tmp_path / "out"
    data_dir = str(tmp_path / "data")
    reproduce.main(
        [
            "--datasets",
            "medium",
            "--data",
            "original",
            "scots",
            "--prepare-only",
            "--out",
            str(out),
            "--data-dir",
            data_dir,
        ]
    )
    assert made == ["augmented"] and (out / "medium/augmented/pointmaze-medium-stitch-v0-augmented.npz").exists()
    assert not list(out.glob("medium/original/*")) and "data ready" in capsys.readouterr().out


def test_reproduce_resumes_a_cell_whose_config_lacks_a_field_added_since_and_refuses_another(tmp_path, stitch_small):
    import argparse

    import pytest

    from scots_core.agents import agent_config

    reproduce = _script("reproduce")
    args = argparse.Namespace(threads=1, profile="smoke", max_steps=None, episodes=1, workers=1, **VALIDATION_ARGS)
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    ck = tmp_path / "medium" / "original" / "hd-s0"
    ck.mkdir(parents=True)
    over = {"threads": 1, "controller": {"threads": 1}}
    cfg = agent_config("hd", "smoke", data, over).model_dump(mode="json")
    # training records the high horizon it fitted to the 201-row episodes: (201 - 1) // 25 + 1 subgoals, not 21
    assert cfg["high"]["horizon"] == 21 and set(stitch_small[1].episode_lengths) == {201}
    cfg["high"]["horizon"] = 9
    record = {"success": 0.5}
    (ck / "eval-pointmaze-medium-v0.json").write_text(json.dumps(record))

    def resume(saved: dict) -> dict:
        (ck / "config.json").write_text(json.dumps({"config": saved}))
        return reproduce.run_cell(ck, "hd", data, "pointmaze-medium-v0", args, 0, None)

    older = {k: v for k, v in cfg.items() if k not in ("skip_outside", "high_strides", "low_strides")}
    assert resume(older) == record  # written before those fields existed: their defaults, the same cell
    with pytest.raises(SystemExit, match="another config"):  # (a planning setting alone: the test below)
        resume({**cfg, "subgoal_stride": 5})
    with pytest.raises(SystemExit, match="cannot read"):
        resume({**cfg, "no_such_field": 1})


def test_reproduce_evaluates_an_hd_cell_again_when_only_its_planning_settings_changed(
    tmp_path, monkeypatch, stitch_small
):
    """A profile whose HD planning settings changed (e.g. project_support adopted) makes a trained HD cell the
    new cell without training it: config.json gets the new settings and a `replanned` entry, the records made
    with the old settings move to replanned/<old settings>/, and the weights are evaluated again; a cell
    imported without weights cannot be, and one differing in anything learnt is still another cell."""
    import argparse

    import pytest

    from scots_core.agents import agent_config

    reproduce = _script("reproduce")
    env = "pointmaze-medium-v0"
    args = argparse.Namespace(threads=1, profile="smoke", max_steps=None, episodes=1, workers=1, **VALIDATION_ARGS)
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    ck = tmp_path / "medium" / "scots" / "hd-s0"
    ck.mkdir(parents=True)
    cfg = reproduce.cell_config("hd", data, args, None)
    assert cfg == reproduce.fitted_config(
        agent_config("hd", "smoke", data, {"threads": 1, "controller": {"threads": 1}}), 201
    )
    saved = {**cfg.model_dump(mode="json"), "plan_samples": 3, "threads": 2}
    (ck / "config.json").write_text(json.dumps({"agent": "hd", "config": saved, "seed": 0}))
    (ck / f"eval-{env}.json").write_text(json.dumps({"success": 0.1}))
    (ck / f"eval-{env}.png").write_bytes(b"png")
    (ck / f"eval-{env}-controller-scots-gciql-s0.json").write_text(json.dumps({"success": 0.2}))

    calls = []

    def fake_train(cfg, datasets, seed, out, controller=None, **kw):
        calls.append("train")
        (out / "agent.pt").write_bytes(b"weights")
        (out / "config.json").write_text(json.dumps({"agent": "hd", "config": cfg.model_dump(mode="json")}))
        return argparse.Namespace(seconds=1.0)

    def fake_eval(path, env_id, episodes, seed, max_steps, workers, **kw):
        calls.append(json.loads((path / "config.json").read_text())["config"]["plan_samples"])
        return {"success": 0.9, "env": env_id, "seconds": 1.0}, []

    monkeypatch.setattr(reproduce, "train_checkpoint", fake_train)
    monkeypatch.setattr(reproduce, "evaluate_checkpoint", fake_eval)
    monkeypatch.setattr(reproduce, "write_eval", lambda s, r, out, png, title: out.write_text(json.dumps(s)))
    # imported without weights: nothing to plan with, so its records (and config) move aside and it is trained,
    # its controller made ready first (and only then)
    imported = tmp_path / "medium" / "scots" / "hd-s1"
    imported.mkdir()
    (imported / "config.json").write_text(json.dumps({"agent": "hd", "config": saved, "imported": {"file": "x"}}))
    (imported / f"eval-{env}.json").write_text(json.dumps({"success": 0.3}))
    assert reproduce.run_cell(
        imported, "hd", data, env, args, 1, None, before_training=lambda: calls.append("controller")
    )["success"] == 0.9  # fmt: skip
    assert calls == ["controller", "train", 1]
    kept = imported / "replanned" / "plan_samples=3"
    assert json.loads((kept / "config.json").read_text())["imported"] == {"file": "x"}
    assert json.loads((kept / f"eval-{env}.json").read_text()) == {"success": 0.3}
    calls.clear()

    (ck / "agent.pt").write_bytes(b"weights")
    assert reproduce.run_cell(
        ck, "hd", data, env, args, 0, None, before_training=lambda: calls.append("controller")
    )["success"] == 0.9  # fmt: skip
    assert calls == [1]  # evaluated once, with the profile's planning; nothing trained
    config = json.loads((ck / "config.json").read_text())
    assert config["config"] == {**saved, "plan_samples": 1}  # only the planning changed (threads as trained)
    assert config["seed"] == 0 and (ck / "agent.pt").read_bytes() == b"weights"
    (entry,) = config["replanned"]
    assert entry["from"] == {"plan_samples": 3} and entry["to"] == {"plan_samples": 1}
    assert entry["records"] == "replanned/plan_samples=3"
    moved = ck / "replanned" / "plan_samples=3"
    assert sorted(f.name for f in moved.iterdir()) == sorted(
        [f"eval-{env}.json", f"eval-{env}.png", f"eval-{env}-controller-scots-gciql-s0.json"]
    )
    assert json.loads((moved / f"eval-{env}.json").read_text()) == {"success": 0.1}
    assert not (ck / f"eval-{env}-controller-scots-gciql-s0.json").exists()  # to be run again with the new plans
    assert reproduce.run_cell(ck, "hd", data, env, args, 0, None)["success"] == 0.9 and calls == [1]  # done

    # planned with 3 samples again, then back: the second move keeps the first one's records
    (ck / "config.json").write_text(json.dumps({**config, "config": saved}))
    assert reproduce.run_cell(ck, "hd", data, env, args, 0, None)["success"] == 0.9 and calls == [1, 1]
    again = json.loads((ck / "config.json").read_text())["replanned"]
    assert [e["records"] for e in again] == ["replanned/plan_samples=3", "replanned/plan_samples=3~2"]
    assert json.loads((moved / f"eval-{env}.json").read_text()) == {"success": 0.1}

    learnt = {**saved, "high": {**saved["high"], "steps": saved["high"]["steps"] + 1}}
    (ck / "config.json").write_text(json.dumps({**config, "config": learnt}))
    with pytest.raises(SystemExit, match="another config"):
        reproduce.run_cell(ck, "hd", data, env, args, 0, None)
    assert calls == [1, 1]


def test_reproduce_imports_matching_cells_of_an_export_and_retrains_a_controller_imported_without_weights(
    tmp_path, monkeypatch
):
    """`--import-cells`: when runs/ is lost, an earlier export's cells count as done, but only those whose config
    and augmentation are this run's; an imported HD controller (no weights) is trained and evaluated anew."""
    import argparse

    from scots_core.agents import agent_config

    reproduce = _script("reproduce")
    env = "pointmaze-medium-v0"
    data = tmp_path / "pointmaze-medium-stitch-v0.npz"
    old = tmp_path / "old"
    for variant, agent, seed, success, steps in (
        ("original", "gciql", 0, 0.2, None),
        ("original", "gciql", 1, 0.4, 7),  # trained with another config: left out
        ("scots", "gciql", 0, 0.6, None),
        ("scots-norefine", "gciql", 0, 0.1, None),  # its augmentation differs from this run's: left out
    ):
        ck = old / "medium" / variant / f"{agent}-s{seed}"
        ck.mkdir(parents=True)
        cfg = agent_config(agent, "smoke", data, {"threads": 2}).model_dump(mode="json")
        if steps is not None:
            cfg["steps"] = steps
        ev = {"success": success, "episodes": 5, "tasks": {"1": {"success": success, "episodes": 5}}, "env": env}
        (ck / f"eval-{env}.json").write_text(json.dumps({**ev, "seed": 1000 + seed, "max_steps": 1000}))
        (ck / "config.json").write_text(json.dumps({"agent": agent, "config": cfg, "config_hash": "h", "seed": seed}))
    spec = reproduce.augment_spec("smoke", 0, {"threads": 2}).model_dump(mode="json")
    older = {**spec, "stitch": {k: v for k, v in spec["stitch"].items() if k != "max_junction_gap"}}
    norefine = {**spec, "refine": {**spec["refine"], "enabled": False}}
    for variant, h, sp in (("augmented", "a", older), ("augmented-norefine", "b", norefine)):
        (old / "medium" / variant).mkdir()
        (old / "medium" / variant / "manifest.json").write_text(json.dumps({"config_hash": h, "spec": sp}))
    data_dir = tmp_path / "data-then"
    data_dir.mkdir()
    (data_dir / data.name).write_bytes(b"drawn on another machine")
    exported = reproduce.export(
        old, ["medium"], ["gciql"], reproduce.VARIANTS, "python experiments/reproduce.py", data_dir=data_dir
    )
    theirs_sha = hashlib.sha256(b"drawn on another machine").hexdigest()
    assert exported["data"]["medium"]["original"]["sha256"] == theirs_sha
    (tmp_path / "export.json").write_text(json.dumps(exported))
    data.write_bytes(b"drawn here")  # the same dataset regenerated with other bytes: its cells still count

    new = tmp_path / "new"
    # made since on one thread (another hash), by code with a field whose default is the old behaviour: the
    # same augmentation; the no-refinement data here was stitched with another beta: not the export's
    ours = {**spec, "threads": 1}
    other = {**norefine, "stitch": {**norefine["stitch"], "beta": 4.0}}
    for variant, h, sp in (("augmented", "c", ours), ("augmented-norefine", "b", other)):
        (new / "medium" / variant).mkdir(parents=True)
        (new / "medium" / variant / "manifest.json").write_text(json.dumps({"config_hash": h, "spec": sp}))
    args = argparse.Namespace(
        threads=1, profile="smoke", max_steps=None, episodes=1, workers=1, data=list(reproduce.VARIANTS),
        agents=["gciql"], seeds=[0, 1], **VALIDATION_ARGS,
    )  # fmt: skip
    files = {v: data for v in reproduce.VARIANTS}
    done = reproduce.import_cells([tmp_path / "export.json"], new, "medium", files, args)
    assert done == ["original/gciql-s0", "scots/gciql-s0"]
    assert reproduce.import_cells([tmp_path / "export.json"], new, "medium", files, args) == []  # done: kept
    again = reproduce.export(new, ["medium"], ["gciql"], reproduce.VARIANTS, "again")["cells"]
    assert set(again) == {"medium/original/gciql", "medium/scots/gciql"}
    s0 = again["medium/scots/gciql"]["seeds"]["s0"]
    assert s0["success"] == 60.0 and s0["per_task"] == {"1": 60.0} and s0["eval"]["seed"] == 1000
    assert s0["imported"]["commit"] == exported["commit"] and s0["record"]["episodes"] == 5
    assert s0["imported"]["original_sha256"] == theirs_sha  # the bytes its run had, not the ones here
    row = reproduce.table(new, ["medium"], ["gciql"]).splitlines()[2]
    assert row.startswith("| pointmaze-medium-stitch | gciql | 20±0 | 60±0 | 1 |")

    calls = []

    def fake_train(cfg, datasets, seed, out, controller=None, **kw):
        calls.append(("train", out.name))
        out.mkdir(parents=True, exist_ok=True)
        (out / "agent.pt").write_bytes(b"w")
        (out / "config.json").write_text(json.dumps({"agent": "gciql", "config": cfg.model_dump(mode="json")}))
        return argparse.Namespace(seconds=1.0)

    def fake_eval(ck, env_id, episodes, seed, max_steps, workers, **kw):
        calls.append(("eval", ck.name))
        return {"success": 0.3, "env": env_id, "seconds": 1.0}, []

    monkeypatch.setattr(reproduce, "train_checkpoint", fake_train)
    monkeypatch.setattr(reproduce, "evaluate_checkpoint", fake_eval)
    monkeypatch.setattr(reproduce, "write_eval", lambda s, r, out, png, title: out.write_text(json.dumps(s)))
    ck = new / "medium" / "original" / "gciql-s0"
    assert reproduce.run_cell(ck, "gciql", data, env, args, 0, None)["success"] == 0.2  # a record: kept
    assert calls == []
    assert reproduce.run_cell(ck, "gciql", data, env, args, 0, None, need_weights=True)["success"] == 0.3
    assert calls == [("train", "gciql-s0"), ("eval", "gciql-s0")]


def test_reproduce_hd_controllers_follows_each_hd_cells_plans_with_the_controller_trained_on_other_data(
    tmp_path, monkeypatch, stitch_small, capsys
):
    """`--hd-controllers scots`: each HD cell (whose own record keeps the original-data controller) is evaluated
    again with the same seed's controller trained on SCoTS data, trained here when missing; the runs are written
    beside the cell, exported under it, tabled as a row of their own, resumed and imported."""
    import argparse

    reproduce = _script("reproduce")
    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    env = "pointmaze-medium-v0"
    monkeypatch.setattr(reproduce, "dataset_files", lambda *a, **k: {"original": data, "scots": data})
    calls = []
    success = {"original/hd-s0": 0.2, "scots/hd-s0": 0.4, "original/hd-s0+scots": 0.5, "scots/hd-s0+scots": 0.9}

    def name(ck):
        return f"{ck.parent.name}/{ck.name}"

    def fake_train(cfg, datasets, seed, out, controller=None, **kw):
        calls.append(("train", name(out), controller and name(controller)))
        out.mkdir(parents=True, exist_ok=True)
        (out / "agent.pt").write_bytes(b"w")
        meta = {"agent": cfg.agent, "config": cfg.model_dump(mode="json"), "seed": seed}
        (out / "config.json").write_text(json.dumps(meta))
        return argparse.Namespace(seconds=1.0)

    def fake_eval(ck, env_id, episodes, seed, max_steps, workers, controller=None, **kw):
        key = name(ck) + (f"+{controller.parent.name}" if controller is not None else "")
        calls.append(("eval", key, seed, max_steps, controller and name(controller)))
        s = success.get(key, 0.1)
        return {"success": s, "env": env_id, "seconds": 1.0, "tasks": {"1": {"success": s}}}, []

    monkeypatch.setattr(reproduce, "train_checkpoint", fake_train)
    monkeypatch.setattr(reproduce, "evaluate_checkpoint", fake_eval)
    monkeypatch.setattr(reproduce, "write_eval", lambda s, r, out, png, title: out.write_text(json.dumps(s)))
    out, export = tmp_path / "runs", tmp_path / "export.json"
    spec = json.dumps({"config_hash": "a", "spec": reproduce.augment_spec("smoke", 0, {}).model_dump(mode="json")})
    for root in (out, tmp_path / "new"):  # the SCoTS data both runs have (made with the same spec)
        (root / "medium" / "augmented").mkdir(parents=True)
        (root / "medium" / "augmented" / "manifest.json").write_text(spec)
    argv = ["--profile", "smoke", "--datasets", "medium", "--agents", "hd", "--data", "original", "scots",
            "--seeds", "0", "--episodes", "1", "--out", str(out), "--export", str(export)]  # fmt: skip
    reproduce.main([*argv, "--hd-controllers", "scots"])
    assert calls == [
        ("train", "original/gciql-s0", None),  # the cell's own controller (pointmaze HD: GCIQL)
        ("eval", "original/gciql-s0", 1000, 1000, None),
        ("train", "original/hd-s0", "original/gciql-s0"),
        ("eval", "original/hd-s0", 1000, 1000, None),
        ("train", "scots/gciql-s0", None),  # the other controller, on SCoTS data, same seed
        ("eval", "scots/gciql-s0", 1000, 1000, None),
        ("eval", "original/hd-s0+scots", 1000, 1000, "scots/gciql-s0"),  # the same seed, episodes and budget
        ("train", "scots/hd-s0", "original/gciql-s0"),
        ("eval", "scots/hd-s0", 1000, 1000, None),
        ("eval", "scots/hd-s0+scots", 1000, 1000, "scots/gciql-s0"),
    ]
    hd_ck = out / "medium" / "scots" / "hd-s0"
    assert json.loads((hd_ck / f"eval-{env}.json").read_text())["success"] == 0.4  # the cell's record: unchanged
    assert json.loads((hd_ck / f"eval-{env}-controller-scots-gciql-s0.json").read_text())["success"] == 0.9
    cells = json.loads(export.read_text())["cells"]
    assert cells["medium/scots/hd"]["mean"] == 40.0
    swap = cells["medium/scots/hd"]["seeds"]["s0"]["controllers"]["scots/gciql"]
    assert swap["success"] == 90.0 and swap["per_task"] == {"1": 90.0} and swap["record"]["success"] == 0.9
    assert cells["medium/original/hd"]["seeds"]["s0"]["controllers"]["scots/gciql"]["success"] == 50.0
    rows = reproduce.table(out, ["medium"], ["hd"]).splitlines()
    assert rows[2].startswith("| pointmaze-medium-stitch | hd | 20±0 | 40±0 | 1 |")
    assert rows[3].startswith("| pointmaze-medium-stitch | hd, scots gciql controller | 50±0 | 90±0 | 1/1 |")

    calls.clear()
    reproduce.main([*argv, "--hd-controllers", "scots"])  # resumed: every run is done
    assert calls == []
    new = tmp_path / "new"  # runs/ lost: the export's HD cells come back with their controller runs
    args = argparse.Namespace(
        threads=1, profile="smoke", max_steps=None, episodes=1, workers=1, data=["original", "scots"],
        agents=["hd"], seeds=[0], **VALIDATION_ARGS,
    )  # fmt: skip
    files = {"original": data, "scots": data}
    assert reproduce.import_cells([export], new, "medium", files, args) == ["original/hd-s0", "scots/hd-s0"]
    imported = json.loads(
        (new / "medium" / "scots" / "hd-s0" / f"eval-{env}-controller-scots-gciql-s0.json").read_text()
    )
    assert imported["success"] == 0.9 and imported["imported"]["file"] == str(export)
    assert reproduce.table(new, ["medium"], ["hd"]).splitlines()[3] == rows[3]
    (new / "medium" / "original" / "hd-s0" / f"eval-{env}-controller-scots-gciql-s0.json").unlink()
    calls.clear()
    reproduce.main([*argv[:-4], "--out", str(new), "--hd-controllers", "scots"])
    assert calls == []  # an HD imported without weights cannot plan: nothing trained or run for it
    assert "imported without weights: no evaluation with the scots controller" in capsys.readouterr().out
    assert argv[6:9] == ["--data", "original", "scots"]
    capsys.readouterr()
    with pytest.raises(SystemExit):  # its controller trains on SCoTS data: that data must be asked for
        reproduce.main([*argv[:8], *argv[9:], "--hd-controllers", "scots"])
    assert "--hd-controllers scots: also pass it to --data" in capsys.readouterr().err


def test_reproduce_export_rewritten_by_a_run_over_other_seeds_keeps_the_cells_it_does_not_hold(tmp_path):
    """A run over seed 2 rewriting the export it had imported seed 1 from (not imported there: other seeds) keeps
    seed 1's cells: cells the run does not hold are carried over."""
    reproduce = _script("reproduce")
    env = "pointmaze-medium-v0"

    def cell(root, agent, seed, success):
        ck = root / "medium" / "original" / f"{agent}-s{seed}"
        ck.mkdir(parents=True)
        (ck / f"eval-{env}.json").write_text(json.dumps({"success": success, "tasks": {}}))
        (ck / "config.json").write_text(json.dumps({"config_hash": f"h{seed}", "config": {"agent": agent}}))

    first, second, out = tmp_path / "first", tmp_path / "second", tmp_path / "export.json"
    cell(first, "hiql", 1, 0.5)
    cell(first, "crl", 1, 0.3)
    base = ["--table-only", "--datasets", "medium", "--export", str(out), "--data-dir", str(tmp_path)]
    reproduce.main([*base, "--agents", "hiql", "crl", "--out", str(first)])
    cell(second, "hiql", 2, 0.1)
    cell(second, "hiql", 1, 0.7)  # this run's seed 1 is the one exported: what it holds wins
    reproduce.main([*base, "--agents", "hiql", "--out", str(second)])
    res = json.loads(out.read_text())
    hiql = res["cells"]["medium/original/hiql"]
    assert {s: c["success"] for s, c in hiql["seeds"].items()} == {"s1": 70.0, "s2": 10.0}
    assert "carried" not in hiql["seeds"]["s1"] and hiql["mean"] == 40.0
    crl = res["cells"]["medium/original/crl"]["seeds"]["s1"]  # not this run's agent, nor in its --out: kept
    assert crl["success"] == 30.0 and crl["carried"]["command"].endswith(f"--out {first}")
    reproduce.main([*base, "--agents", "hiql", "--out", str(tmp_path / "empty")])  # carried again: same source
    again = json.loads(out.read_text())["cells"]
    assert again["medium/original/crl"]["seeds"]["s1"]["carried"] == crl["carried"]
    assert {s: c["success"] for s, c in again["medium/original/hiql"]["seeds"].items()} == {"s1": 70.0, "s2": 10.0}


def test_reproduce_agent_set_changes_every_cell_of_that_agent_and_rejects_a_bad_field(
    tmp_path, monkeypatch, stitch_small, capsys
):
    """`--agent-set gciql.actor_geom=true`: the GCIQL cells, HD's GCIQL controller among them, train with the
    changed config and HD's config records it; other agents keep the profile's; a bad field or an agent the run
    does not train is refused before any work; a cell trained without the change is not resumed as this one."""
    import argparse

    reproduce = _script("reproduce")
    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    monkeypatch.setattr(reproduce, "dataset_files", lambda *a, **k: {"original": data})
    trained = {}

    def fake_train(cfg, datasets, seed, out, controller=None, **kw):
        trained[f"{out.parent.name}/{out.name}"] = cfg
        out.mkdir(parents=True, exist_ok=True)
        (out / "agent.pt").write_bytes(b"w")
        (out / "config.json").write_text(json.dumps({"agent": cfg.agent, "config": cfg.model_dump(mode="json")}))
        return argparse.Namespace(seconds=1.0)

    def fake_eval(ck, env_id, episodes, seed, max_steps, workers, controller=None, **kw):
        return {"success": 0.1, "env": env_id, "seconds": 1.0, "tasks": {"1": {"success": 0.1}}}, []

    monkeypatch.setattr(reproduce, "train_checkpoint", fake_train)
    monkeypatch.setattr(reproduce, "evaluate_checkpoint", fake_eval)
    monkeypatch.setattr(reproduce, "write_eval", lambda s, r, out, png, title: out.write_text(json.dumps(s)))
    out = tmp_path / "runs"
    argv = ["--profile", "smoke", "--datasets", "medium", "--agents", "hd", "crl", "--data", "original",
            "--seeds", "0", "--episodes", "1", "--out", str(out)]  # fmt: skip
    for bad, field in [
        ("gciql.actor_geom=maybe", "actor_geom"),
        ("gciql.no_such_field=1", "no_such_field"),
        ("hiql.alpha=1", "hiql"),  # not an agent of this run
        ("gciql=1", "gciql"),
    ]:
        with pytest.raises(SystemExit):
            reproduce.main([*argv, "--agent-set", bad])
        assert field in capsys.readouterr().err
    assert trained == {} and not out.exists()

    reproduce.main([*argv, "--agent-set", "gciql.actor_geom=true", "--agent-set", "gciql.alpha=0.1"])
    assert set(trained) == {"original/gciql-s0", "original/hd-s0", "original/crl-s0"}
    gciql = trained["original/gciql-s0"]
    assert gciql.actor_geom is True and gciql.alpha == 0.1
    assert trained["original/hd-s0"].controller.actor_geom is True  # HD records what drives it
    assert trained["original/hd-s0"].controller.alpha == 0.1
    default = reproduce.agent_config("crl", "smoke", data)
    assert trained["original/crl-s0"].actor_geom == default.actor_geom  # another agent: the profile's
    with pytest.raises(SystemExit, match="another config"):  # the same --out without the change
        reproduce.main([*argv, "--agents", "gciql"])


def test_relabel_actions_labels_every_episode_as_the_augmentation_does_and_reports_the_label_error(
    tmp_path, stitch_small
):
    """Episodes of different lengths, each labelled as one trajectory (`label_actions`: a state with its successor,
    the last with itself); states and boundaries kept; the error figures are those of the rows inside episodes;
    the source file is never overwritten."""
    from scots_core.checkpoints import save_invdyn
    from scots_core.config import InvDynConfig
    from scots_core.datasets import Dataset, Normalizer, load_npz
    from scots_core.invdyn import label_actions, train_inverse_dynamics

    relabel = _script("relabel_actions")
    _, ds = stitch_small
    cut = [ds.episode(k)[: 40 + 15 * k] for k in range(4)]  # 40, 55, 70, 85 rows
    acts = [ds.actions[ds.episode_starts[k] : ds.episode_starts[k] + len(c)] for k, c in enumerate(cut)]
    terminals = np.concatenate([np.eye(len(c))[-1] for c in cut]).astype(bool)
    small = Dataset.from_arrays(
        {"observations": np.concatenate(cut), "actions": np.concatenate(acts), "terminals": terminals}
    )
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", small)
    norm = Normalizer.fit(ds.observations)
    cfg = InvDynConfig(hidden=32, steps=50, batch_windows=8, log_every=50)
    model = train_inverse_dynamics(ds, norm, cfg, seed=0).model
    ck = tmp_path / "invdyn.pt"
    save_invdyn(ck, model, cfg, norm, (ds.obs_dim, ds.act_dim))
    out, js = tmp_path / "relabel" / data.name, tmp_path / "label.json"
    relabel.main([str(data), "--invdyn", str(ck), "--out", str(out), "--json", str(js)])

    got = load_npz(out)
    np.testing.assert_array_equal(got.observations, small.observations)
    np.testing.assert_array_equal(got.terminals, small.terminals)
    for k, c in enumerate(cut):
        rows = slice(small.episode_starts[k], small.episode_ends[k] + 1)
        np.testing.assert_allclose(got.actions[rows], label_actions(model, norm, c[None])[0], atol=1e-6)
    inside = np.ones(len(small.actions), bool)
    inside[small.episode_ends] = False
    diff = small.actions[inside].astype(np.float64) - got.actions[inside]
    err = json.loads(js.read_text())
    assert err["label_error"]["transitions"] == sum(len(c) - 1 for c in cut) == 246
    assert err["label_error"]["mse"] == pytest.approx((diff**2).mean(), rel=1e-6)
    assert err["label_error"]["mae"] == pytest.approx(np.abs(diff).mean(), rel=1e-6)
    assert err["data_sha256"] == hashlib.sha256(data.read_bytes()).hexdigest()
    with pytest.raises(SystemExit):
        relabel.main([str(data), "--invdyn", str(ck), "--out", str(data)])
    assert load_npz(data).actions.tobytes() == small.actions.tobytes()


def test_value_probe_ranks_scores_against_bfs_and_measures_the_actors_goal_sensitivity(tmp_path, stitch_small):
    """The rank statistics and the sensitivity ratio checked against their definitions, then the whole probe on
    trained smoke checkpoints of the three agents it reads (a score per pair, the same pairs for each)."""
    from scots_core.agents import agent_config
    from scots_core.experiment import train_checkpoint

    vp = _script("value_probe")
    bfs = np.array([0, 1, 1, 2, 3, 5, 6, 8, 9, 12])
    exact = vp.probe(-bfs.astype(float), bfs, near=4)
    assert exact["spearman"] == pytest.approx(1.0) and exact["spearman_near"] == pytest.approx(1.0)
    assert vp.probe(bfs.astype(float), bfs, near=4)["spearman"] == pytest.approx(-1.0)
    assert exact["score_by_bfs"][1] == -1.0 and exact["pairs_by_bfs"][1] == 2

    class Linear:  # a = s + 2 g: the goal moves the action twice as far as the state does
        name = "gciql"

        def act(self, s, g):
            return s + 2 * g

    rng = np.random.default_rng(0)
    s, g = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    sens = vp.actor_goal_sensitivity(Linear(), s, g, seed=1)
    perm = np.random.default_rng(1).permutation(500)
    by_goal = np.linalg.norm(2 * (g - g[perm]), axis=1).mean()
    by_state = np.linalg.norm(s - s[perm], axis=1).mean()
    assert sens["action_change_by_goal"] == pytest.approx(by_goal, rel=1e-5)
    assert sens["actor_goal_sensitivity"] == pytest.approx(by_goal / by_state, rel=1e-5)

    _, ds = stitch_small
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    cks = []
    for agent in ("gciql", "hiql", "crl"):
        ck = tmp_path / agent
        train_checkpoint(agent_config(agent, "smoke", data, {"threads": 1}), [data], 0, ck)
        cks.append(str(ck))
    out = tmp_path / "probe.json"
    vp.main([*cks, "--data", str(data), "--env", "pointmaze-medium-v0", "--pairs", "300", "--out", str(out)])
    rec = json.loads(out.read_text())
    assert [r["agent"] for r in rec["checkpoints"].values()] == ["gciql", "hiql", "crl"]
    assert 0 < rec["pairs"] <= 300 and rec["env"] == "pointmaze-medium-v0"
    for r in rec["checkpoints"].values():
        assert -1 <= r["spearman"] <= 1 and r["actor_goal_sensitivity"] >= 0
        assert sum(r["pairs_by_bfs"].values()) == rec["pairs"]


def test_reproduce_table_only_with_import_cells_merges_slice_exports_into_one_and_trains_nothing(tmp_path, monkeypatch):
    """Slices run in parallel each export to their own file; `--table-only --import-cells A B --export C` puts
    both slices' cells into one file (each with its source) without training anything, once the data exists."""
    from scots_core.agents import agent_config

    reproduce = _script("reproduce")
    env = "pointmaze-medium-v0"
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    data = data_dir / "pointmaze-medium-stitch-v0.npz"
    data.write_bytes(b"the dataset")
    for name, agent, seed, success in (("a", "gciql", 0, 0.2), ("b", "gciql", 1, 0.4), ("b", "crl", 1, 0.1)):
        ck = tmp_path / f"slice-{name}" / "medium" / "original" / f"{agent}-s{seed}"
        ck.mkdir(parents=True)
        cfg = agent_config(agent, "smoke", data, {"threads": 1}).model_dump(mode="json")
        ev = {"success": success, "episodes": 5, "tasks": {"1": {"success": success}}, "env": env, "seed": 1000}
        (ck / f"eval-{env}.json").write_text(json.dumps(ev))
        (ck / "config.json").write_text(json.dumps({"agent": agent, "config": cfg, "config_hash": "h", "seed": seed}))
    slices = [tmp_path / "slice-a.json", tmp_path / "slice-b.json"]
    for name, exp in zip("ab", slices, strict=True):
        root = tmp_path / f"slice-{name}"
        exp.write_text(
            json.dumps(reproduce.export(root, ["medium"], ["gciql", "crl"], reproduce.VARIANTS, f"slice {name}"))
        )

    def no_training(*a, **k):
        raise AssertionError("--table-only trains nothing")

    monkeypatch.setattr(reproduce, "train_checkpoint", no_training)
    monkeypatch.setattr(reproduce, "evaluate_checkpoint", no_training)
    merged, new = tmp_path / "merged.json", tmp_path / "new"
    base = ["--table-only", "--profile", "smoke", "--datasets", "medium", "--data", "original", "--out", str(new)]
    imp = ["--import-cells", str(slices[0]), str(slices[1]), "--agents", "gciql", "crl", "--seeds", "0", "1"]
    reproduce.main([*base, *imp, "--data-dir", str(tmp_path / "nothing"), "--export", str(merged)])
    assert json.loads(merged.read_text())["cells"] == {}  # without the data no config resolves: nothing imported
    reproduce.main([*base, *imp, "--data-dir", str(data_dir), "--export", str(merged)])
    cells = json.loads(merged.read_text())["cells"]
    gciql = cells["medium/original/gciql"]["seeds"]
    assert {s: c["success"] for s, c in gciql.items()} == {"s0": 20.0, "s1": 40.0}
    assert cells["medium/original/gciql"]["mean"] == 30.0
    assert gciql["s0"]["imported"]["command"] == "slice a" and gciql["s1"]["imported"]["command"] == "slice b"
    assert cells["medium/original/crl"]["seeds"]["s1"]["success"] == 10.0


def test_reproduce_export_does_not_carry_cells_made_on_another_augmentation_than_this_runs(tmp_path):
    """A SCoTS cell made on another augmentation (φ 3000 data under a φ 10 000 augmentation's record) is not
    carried: a carried SCoTS cell whose augmentation this run made again with another spec is left out; one
    made with the same spec (thread counts aside) and the original-data cells are carried."""
    reproduce = _script("reproduce")
    env = "pointmaze-medium-v0"

    def cell(root, data, seed, success):
        ck = root / "medium" / data / f"hiql-s{seed}"
        ck.mkdir(parents=True)
        (ck / f"eval-{env}.json").write_text(json.dumps({"success": success, "tasks": {}}))
        (ck / "config.json").write_text(json.dumps({"config_hash": f"h{seed}", "config": {"agent": "hiql"}}))

    def augmentation(root, spec, h):
        (root / "medium" / "augmented").mkdir(parents=True, exist_ok=True)
        (root / "medium" / "augmented" / "manifest.json").write_text(json.dumps({"config_hash": h, "spec": spec}))

    spec = reproduce.augment_spec("smoke", 0, {"threads": 1}).model_dump(mode="json")
    longer_phi = {**spec, "embed": {**spec["embed"], "steps": spec["embed"]["steps"] + 1}}
    first, out = tmp_path / "first", tmp_path / "export.json"
    augmentation(first, spec, "a")
    cell(first, "original", 0, 0.1)
    cell(first, "scots", 0, 0.2)
    base = ["--table-only", "--datasets", "medium", "--agents", "hiql", "--export", str(out)]
    reproduce.main([*base, "--out", str(first), "--data-dir", str(tmp_path)])
    same = tmp_path / "same"  # the same spec, made on two threads: its cells and the first run's are one table
    augmentation(same, {**spec, "threads": 2}, "b")
    cell(same, "scots", 1, 0.4)
    reproduce.main([*base, "--out", str(same), "--data-dir", str(tmp_path)])
    cells = json.loads(out.read_text())["cells"]
    assert set(cells["medium/scots/hiql"]["seeds"]) == {"s0", "s1"} and "medium/original/hiql" in cells
    other = tmp_path / "other"  # the profile changed: the SCoTS cells so far belong to the old data
    augmentation(other, longer_phi, "c")
    cell(other, "scots", 2, 0.6)
    reproduce.main([*base, "--out", str(other), "--data-dir", str(tmp_path)])
    res = json.loads(out.read_text())
    assert {s: c["success"] for s, c in res["cells"]["medium/scots/hiql"]["seeds"].items()} == {"s2": 60.0}
    assert res["cells"]["medium/original/hiql"]["seeds"]["s0"]["success"] == 10.0  # original data: carried
    assert res["augmentations"]["medium/augmented"]["config_hash"] == "c"


def test_reproduce_test_protocol_evaluates_fresh_seeds_on_the_tasks_and_the_heldout_suite(
    tmp_path, monkeypatch, stitch_small, capsys
):
    """`--protocol test`: every cell gets a test record on OGBench's tasks (seed 7000 + s, 50 episodes) and one on
    the test held-out suite, beside its validation record; the export and the tables read the test records."""
    import argparse

    reproduce = _script("reproduce")
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    env = "pointmaze-medium-v0"
    monkeypatch.setattr(reproduce, "dataset_files", lambda *a, **k: {"original": data})
    calls = []

    def fake_train(cfg, datasets, seed, out, controller=None, **kw):
        calls.append(("train", out.name))
        out.mkdir(parents=True, exist_ok=True)
        (out / "agent.pt").write_bytes(b"w")
        (out / "config.json").write_text(json.dumps({"agent": cfg.agent, "config": cfg.model_dump(mode="json")}))
        return argparse.Namespace(seconds=1.0)

    def fake_eval(ck, env_id, episodes, seed, max_steps, workers, suite="ogbench", pairs=50, suite_seed=0, **kw):
        calls.append(("eval", ck.name, suite, seed, episodes, pairs, suite_seed))
        s = 0.3 if suite == "ogbench" else 0.6
        fp = {"hash": f"{suite}-{seed}", "fields": {}}
        return {"success": s, "env": env_id, "seconds": 1.0, "tasks": {"1": {"success": s}}, "fingerprint": fp}, []

    monkeypatch.setattr(reproduce, "train_checkpoint", fake_train)
    monkeypatch.setattr(reproduce, "evaluate_checkpoint", fake_eval)
    monkeypatch.setattr(reproduce, "write_eval", lambda s, r, out, png, title: out.write_text(json.dumps(s)))
    out, export = tmp_path / "runs", tmp_path / "export.json"
    argv = ["--profile", "smoke", "--datasets", "medium", "--agents", "gciql", "--data", "original",
            "--seeds", "1", "--out", str(out), "--export", str(export)]  # fmt: skip
    reproduce.main(argv)  # the validation protocol first: the record settings are chosen on
    assert calls == [("train", "gciql-s1"), ("eval", "gciql-s1", "ogbench", 1001, 10, 50, 1)]
    calls.clear()
    reproduce.main([*argv, "--protocol", "test"])  # the trained cell, evaluated again on the test protocol
    assert calls == [("eval", "gciql-s1", "ogbench", 7001, 50, 50, 2), ("eval", "gciql-s1", "heldout", 7001, 50, 50, 2)]
    ck = out / "medium" / "original" / "gciql-s1"
    assert {p.name for p in ck.glob("eval-*.json")} == {
        f"eval-{env}.json",
        f"eval-{env}-test.json",
        f"eval-{env}-test-heldout.json",
    }
    saved = json.loads(export.read_text())
    assert saved["protocol"] == "test"
    seed = saved["cells"]["medium/original/gciql"]["seeds"]["s1"]
    assert seed["success"] == 30.0 and seed["fingerprint"] == "ogbench-7001"
    assert seed["heldout"]["success"] == 60.0 and seed["heldout"]["fingerprint"] == "heldout-7001"
    printed = capsys.readouterr().out
    assert "test protocol, ogbench suite" in printed and "test protocol, heldout suite" in printed
    assert "| pointmaze-medium-stitch | gciql | 60±0 |" in printed
    calls.clear()
    reproduce.main([*argv, "--protocol", "test"])  # resumed: both records are there
    assert calls == []
    with pytest.raises(SystemExit):
        reproduce.main([*argv, "--protocol", "test", "--episodes", "10"])  # the test protocol fixes 50
    assert "50 episodes per task" in capsys.readouterr().err


def test_reproduce_augment_per_seed_trains_each_seeds_scots_cells_on_its_own_augmentation(
    tmp_path, monkeypatch, stitch_small
):
    """`--augment-per-seed`: seed s's SCoTS cells train on an augmentation made with seed s (seed 0's folder is
    the usual `augmented`, seed k's `augmented-sK`); the original-data cells are unchanged."""
    import argparse

    reproduce = _script("reproduce")
    save_npz(tmp_path / "data" / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    made, trained = [], []

    def fake_augment(original, out_dir, spec, checkpoints=None):
        made.append((out_dir.name, spec.seed))
        _fake_augmented(out_dir, original, spec)

    def fake_train(cfg, datasets, seed, out, controller=None, **kw):
        trained.append((out.parent.name, seed, datasets[0].parent.name))
        out.mkdir(parents=True, exist_ok=True)
        (out / "agent.pt").write_bytes(b"w")
        (out / "config.json").write_text(json.dumps({"agent": cfg.agent, "config": cfg.model_dump(mode="json")}))
        return argparse.Namespace(seconds=1.0)

    def fake_eval(ck, env_id, episodes, seed, max_steps, workers, **kw):
        return {"success": 0.5, "env": env_id, "seconds": 1.0, "tasks": {}}, []

    monkeypatch.setattr(reproduce, "augment", fake_augment)
    monkeypatch.setattr(reproduce, "train_checkpoint", fake_train)
    monkeypatch.setattr(reproduce, "evaluate_checkpoint", fake_eval)
    monkeypatch.setattr(reproduce, "write_eval", lambda s, r, out, png, title: out.write_text(json.dumps(s)))
    out = tmp_path / "out"
    argv = ["--profile", "smoke", "--augment-profile", "smoke", "--datasets", "medium", "--agents", "gciql",
            "--data", "original", "scots", "--seeds", "0", "2", "--out", str(out),
            "--data-dir", str(tmp_path / "data"), "--augment-per-seed"]  # fmt: skip
    reproduce.main(argv)
    assert made == [("augmented", 0), ("augmented-s2", 2)]
    assert trained == [("original", 0, "data"), ("scots", 0, "augmented"), ("original", 2, "data"),
                       ("scots", 2, "augmented-s2")]  # fmt: skip
    exported = reproduce.export(out, ["medium"], ["gciql"], ("original", "scots"), "cmd")
    assert set(exported["augmentations"]) == {"medium/augmented", "medium/augmented-s2"}
