"""Which high-level diffuser learns the maze? HD's high level alone, trained under several configs, judged on the grid.

    python experiments/hd_levels.py runs/repro-pm/medium/augmented/pointmaze-medium-stitch-v0-augmented.npz \
        --env pointmaze-medium-v0 --variant cpu= \
        --variant mlp512=denoiser=mlp,d_model=512,depth=3,batch_size=256,steps=20000,lr=1e-3 \
        --sampling "" --sampling temperature=1.0 --out bench/results/hd/hd_levels_medium_scots.json

HD's plans cross walls because of its high level (docs/results/hd-plans.md): the low level only fills in the
25 steps between two consecutive subgoals. Training a whole HD cell (controller, both levels, MuJoCo
evaluation) per candidate costs most of an hour on one core, so this script trains only the high level of the
`cpu` profile's HD (`agent_config("hd", "cpu", DATA)`; each `--variant NAME=KEY=V,...` overrides fields of
`high`) on the dataset's xy with subgoals 25 rows apart, exactly as `train_hd_diffusers` does, and samples
`--plans` subgoal plans per OGBench task from the start cell's centre to the goal cell's centre. Each
`--sampling KEY=V,...` re-samples the same trained model with other sampling fields (temperature,
sample_steps, clip_denoised; `project=true` is HD's `project_support`: x̂0 projected onto the data's xy support
at every DDIM step). `--snapshots STEP...` also judges each variant's EMA model at those steps of its run.
The plans are judged on the maze grid:

- subgoals in walls (the points the controller is sent to);
- the subgoal polyline walked every 0.1 units: its points in walls, its moves between cells that are not
  neighbours, and the plans free of both (`valid`), i.e. whether straight segments between subgoals could be
  followed at all;
- the step between subgoals (mean / max; the data's own 25-row steps are printed as the reference);
- the plan's share outside the data's xy support (`XYSupport.path_outside_fraction`, 0.25-unit grid; what
  `plan_samples` selects on), and the same for the best of 8 draws.

Trained models are saved under `--work/NAME/high.pt`, so a rerun judges them again without training; a training
killed on the way resumes from `--work/NAME/resume-HASH` (written every 5 minutes) with the same draws.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from scots_core.agents.hd import HDConfig, fitted_high_horizon, xy_dataset
from scots_core.agents.registry import agent_config
from scots_core.atomic import atomic_write_json
from scots_core.checkpoints import load_stitcher, save_stitcher
from scots_core.config import StitcherConfig, canonical_hash, parse_overrides
from scots_core.datasets import Dataset, Normalizer, load_npz
from scots_core.diffusion import StitcherModel, train_stitcher
from scots_core.envs import maze_geometry
from scots_core.mazes import MazeGeometry
from scots_core.metrics import densify, path_metrics
from scots_core.provenance import stamp
from scots_core.resume import Resume


def walk_metrics(paths: np.ndarray, geo: MazeGeometry) -> list[dict[str, float]]:
    """Per path: `path_metrics` of its subgoal polyline walked every 0.1 units."""
    return [path_metrics(densify(p)[None], geo) for p in np.asarray(paths)]


def polyline_metrics(per: list[dict[str, float]]) -> dict[str, float]:
    """Wall points, jumps and valid plans of walked polylines (`walk_metrics`), averaged over the paths."""
    return {
        f"walk/{k}": float(np.mean([m[f"plan/{k}"] for m in per]))
        for k in ("wall_point_fraction", "jump_fraction", "valid_fraction")
    }


def task_bfs(geo: MazeGeometry) -> dict[str, int]:
    """Each OGBench task's BFS distance in cells, start cell to goal cell."""
    d = geo.distances
    return {str(t.task_id): int(d[geo.cell_index[t.init_ij], geo.cell_index[t.goal_ij]]) for t in geo.tasks}


def data_span(ds: Dataset, geo: MazeGeometry, rows: int, n: int, seed: int) -> dict[str, Any]:
    """How far the high level's training windows (`rows` rows of one episode) reach: the BFS distance in cells
    from each of `n` windows' first state to its last, as percentiles, and per task the share of windows that
    span at least the task's distance (what a plan from its start to its goal must cover)."""
    pick = np.random.default_rng(seed).choice(ds.window_starts(rows), n)
    a, b = geo.xy_to_cell(ds.observations[pick, :2]), geo.xy_to_cell(ds.observations[pick + rows - 1, :2])
    ok = (a >= 0) & (b >= 0)  # an end state rounded into a wall cell has no BFS distance
    d = geo.distances[a[ok], b[ok]]
    return {
        "rows": rows,
        "windows": int(ok.sum()),
        "bfs": {f"p{q}": float(np.percentile(d, q)) for q in (50, 90, 99)} | {"max": int(d.max())},
        "per_task": {k: {"bfs": v, "windows_at_least": float((d >= v).mean())} for k, v in task_bfs(geo).items()},
    }


def judge_high(
    model: StitcherModel,
    geo: MazeGeometry,
    plans_per_task: int,
    seed: int,
    best_of: tuple[int, ...] = (8,),
    project: bool = False,
) -> dict[str, Any]:
    """Subgoal plans [5·plans_per_task, H, 2] from each task's start cell centre to its goal cell centre; for each
    N of `best_of` that divides `plans_per_task`, the plans `plan_samples = N` would follow (the least outside
    the data's support of each group of N draws of one task). `project`: HD's `project_support` (x̂0 projected
    onto the data's xy support at every DDIM step)."""
    rng = np.random.default_rng(seed)
    plans = []
    with torch.inference_mode():
        for task in geo.tasks:
            s = np.repeat(geo.ij_to_xy(np.array(task.init_ij))[None], plans_per_task, 0).astype(np.float32)
            g = np.repeat(geo.ij_to_xy(np.array(task.goal_ij))[None], plans_per_task, 0).astype(np.float32)
            plans.append(model.sample(s, g, rng, project=project))
    sub = np.concatenate(plans)
    walks = walk_metrics(sub, geo)  # task-major, plans_per_task each
    out: dict[str, Any] = {"subgoals": path_metrics(sub, geo), **polyline_metrics(walks)}
    out["subgoal_wall_fraction"] = out["subgoals"]["plan/wall_point_fraction"]
    if model.support is not None:
        outside = model.support.path_outside_fraction(sub)
        out["outside_support"] = float(outside.mean())
        out["best_of"] = {}
        for n in sorted({8, *best_of}):
            if plans_per_task % n:
                continue  # a group must hold draws of one task only
            groups = outside.reshape(-1, n)  # task-major: plans_per_task / n groups per task
            best = sub.reshape(-1, n, *sub.shape[1:])[np.arange(len(groups)), groups.argmin(1)]
            out["best_of"][str(n)] = {
                "outside_support": float(groups.min(1).mean()),
                "subgoal_wall_fraction": path_metrics(best, geo)["plan/wall_point_fraction"],
                **polyline_metrics(walk_metrics(best, geo)),
            }
        if "8" in out["best_of"]:
            out["best_of_8"] = out["best_of"]["8"]  # the key earlier results files carry
    n = plans_per_task
    out["per_task_walk_valid"] = {
        str(t.task_id): polyline_metrics(walks[k * n : (k + 1) * n])["walk/valid_fraction"]
        for k, t in enumerate(geo.tasks)
    }
    out["per_task"] = {  # whether the plans fail where the task is longer than the training windows reach
        str(t.task_id): {
            "subgoal_wall_fraction": path_metrics(sub[k * n : (k + 1) * n], geo)["plan/wall_point_fraction"],
            **polyline_metrics(walks[k * n : (k + 1) * n]),
        }
        for k, t in enumerate(geo.tasks)
    }
    return out


RESUME_EVERY_STEPS: int | None = None  # also write the loop state every that many steps (tests)


def train_high(
    ds: Dataset,
    norm: Normalizer,
    cfg: StitcherConfig,
    seed: int,
    strides: Any,
    snapshots: dict[int, Path],
    name: str,
    work: Path | None = None,
) -> tuple[StitcherModel, float, dict[int, float], list[Any]]:
    """Train one variant's high level as `train_hd_diffusers` does, saving its EMA model at each step of
    `snapshots` to that path: (model, seconds, seconds to reach each snapshot, the loss log). With `work`, the
    training is resumable: its loop state is kept under `work/resume-HASH` (HASH: the config, strides and
    seed), so a killed run picks up there with the same draws. The seconds of the processes before are read
    back from the progress written at every log row and snapshot: wall time spent, so the steps a resumed run
    repeats (those after the last loop-state write, at most 5 minutes' worth) are counted twice."""
    resume, progress_path, before = None, None, 0.0
    reached: dict[int, float] = {}
    if work is not None:
        tag = canonical_hash({"cfg": cfg.model_dump(mode="json"), "strides": strides, "seed": seed})[:12]
        resume = Resume(work / f"resume-{tag}", every_steps=RESUME_EVERY_STEPS)
        progress_path = resume.dir / "progress.json"
        if progress_path.exists():
            progress = json.loads(progress_path.read_text())
            before = float(progress["seconds"])
            reached = {int(k): float(v) for k, v in progress["snapshot_seconds"].items()}
            print(f"{name}: resuming after step {progress['step']} ({before:.0f} s so far)", flush=True)
    t0 = time.perf_counter()

    def elapsed() -> float:
        return before + time.perf_counter() - t0

    def note(step: int) -> None:  # at every log row and snapshot, in step order
        if progress_path is not None:
            progress_path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_json(
                progress_path,
                {"step": step, "seconds": elapsed(), "snapshot_seconds": {str(k): v for k, v in reached.items()}},
            )

    def keep(step: int, snapshot: StitcherModel) -> None:
        reached[step] = elapsed()  # the time to reach it (earlier snapshots' saving included)
        note(step)
        save_stitcher(snapshots[step], snapshot, 2)
        print(f"{name}: snapshot at step {step} ({reached[step]:.0f} s)", flush=True)

    result = train_stitcher(
        ds,
        norm,
        cfg,
        seed,
        lambda step, _info: note(step),
        stride=strides,
        prefix="hd_high",
        snapshot_steps=tuple(snapshots),
        on_snapshot=keep,
        resume=resume,
    )
    seconds = elapsed()
    if resume is not None:  # done: the loop state is no longer needed
        shutil.rmtree(resume.dir, ignore_errors=True)
    return result.model, seconds, reached, result.history


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", type=Path, help="training npz (HD trains on its xy)")
    p.add_argument("--env", default="pointmaze-medium-v0")
    p.add_argument(
        "--variant",
        action="append",
        default=None,
        help="NAME=KEY=V,KEY=V: overrides of the cpu profile's HD high level (repeatable; 'cpu=' = the profile)",
    )
    p.add_argument("--sampling", action="append", default=None, help="KEY=V,...: sampling fields (repeatable)")
    p.add_argument("--plans", type=int, default=16, help="plans per task")
    p.add_argument(
        "--best-of",
        type=int,
        nargs="+",
        default=[8],
        help="judge the plans plan_samples = N would follow, for each N dividing --plans",
    )
    p.add_argument(
        "--snapshots",
        type=int,
        nargs="+",
        default=[],
        metavar="STEP",
        help="also judge each variant's EMA model at these training steps (judged as NAME@STEP; one run, so the "
        "learning-rate schedule is the variant's own: a learning curve, not shorter runs)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work", type=Path, default=Path("runs/hd-levels"))
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    geo = maze_geometry(args.env)
    ds = xy_dataset(load_npz(args.data))
    norm = Normalizer.fit(ds.observations)
    base = agent_config("hd", "cpu", args.data)
    assert isinstance(base, HDConfig)
    results: dict[str, Any] = {
        **stamp(),
        "data": args.data.name,
        "env": args.env,
        "plans_per_task": args.plans,
        "variants": {},
    }
    samplings = []  # (spec, fields of `high`, HD's project_support), parsed before any training
    for samp in args.sampling or [""]:
        fields = parse_overrides([x for x in samp.split(",") if x.strip()])
        samplings.append((samp, fields, bool(fields.pop("project", False))))
    horizon = fitted_high_horizon(ds, base)
    span = (horizon - 1) * base.subgoal_stride + 1
    pick = np.random.default_rng(args.seed).choice(ds.window_starts(span), 2000)
    data_steps = ds.windows(span, starts=pick)[:, :: base.subgoal_stride]
    step = np.linalg.norm(np.diff(data_steps, axis=1), axis=-1)
    results["data_subgoal_step"] = {"mean": float(step.mean()), "max": float(step.max())}
    results["data_span"] = data_span(ds, geo, span, 5000, args.seed)
    for spec in args.variant or ["cpu="]:
        name, _, text = spec.partition("=")
        over = parse_overrides([x for x in re.split(r",(?![^\[]*\])", text) if x.strip()])  # not inside [..]
        strides = over.pop("high_strides", None) or base.subgoal_stride  # an HD field, not one of `high`
        cfg = StitcherConfig.model_validate({**base.high.model_dump(), "horizon": horizon, **over})
        path = args.work / name / "high.pt"
        meta_path = path.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if path.exists() and meta_path.exists() else {}
        snaps = sorted(s for s in set(args.snapshots) if s < cfg.steps)
        snap_path = {s: path.with_name(f"high@{s}.pt") for s in snaps}
        same = meta.get("cfg") == cfg.model_dump(mode="json") and meta.get("strides", base.subgoal_stride) == strides
        if same and all(str(s) in meta.get("snapshot_seconds", {}) and snap_path[s].exists() for s in snaps):
            model, seconds = load_stitcher(path), meta["train_seconds"]
            snap_seconds = {s: meta["snapshot_seconds"][str(s)] for s in snaps}
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            model, seconds, snap_seconds, history = train_high(
                ds, norm, cfg, args.seed, strides, snap_path, name, path.parent
            )
            save_stitcher(path, model, 2)
            meta = {
                "cfg": cfg.model_dump(mode="json"),
                "strides": strides,
                "train_seconds": seconds,
                "snapshot_seconds": {str(k): v for k, v in snap_seconds.items()},
                "log": history,
            }
            atomic_write_json(meta_path, meta)
        print(f"{name}: trained in {seconds:.0f} s", flush=True)
        stages = [(f"{name}@{s}", load_stitcher(snap_path[s]), s, snap_seconds[s]) for s in snaps]
        for label, trained, steps_done, secs in [*stages, (name, model, cfg.steps, seconds)]:
            for samp, fields, project in samplings:
                m = replace(trained, cfg=StitcherConfig.model_validate({**trained.cfg.model_dump(), **fields}))
                key = label + (f" ({samp})" if samp else "")
                r = judge_high(m, geo, args.plans, args.seed, tuple(args.best_of), project)
                r.update(
                    {
                        "overrides": over,
                        "strides": strides,
                        "sampling": {**fields, **({"project": True} if project else {})},
                        "train_seconds": secs,
                        "steps_trained": steps_done,
                    }
                )
                results["variants"][key] = r
    table = Table(title=f"HD high level on {args.data.name}: {args.plans} subgoal plans per task x 5, {args.env}")
    for col in (
        "variant",
        "train s",
        "subgoals in wall",
        "walk in wall",
        "walk jumps",
        "walk valid",
        "step mean/max",
        "outside support",
        "best of 8: valid / outside",
    ):
        table.add_column(col)
    for key, r in results["variants"].items():
        b8 = r.get("best_of_8")
        table.add_row(
            key,
            f"{r['train_seconds']:.0f}",
            f"{r['subgoal_wall_fraction']:.3f}",
            f"{r['walk/wall_point_fraction']:.3f}",
            f"{r['walk/jump_fraction']:.4f}",
            f"{r['walk/valid_fraction']:.2f}",
            f"{r['subgoals']['plan/step_mean']:.2f}/{r['subgoals']['plan/step_max']:.2f}",
            f"{r.get('outside_support', float('nan')):.3f}",
            f"{b8['walk/valid_fraction']:.2f} / {b8['outside_support']:.3f}" if b8 else "–",
        )
    Console(width=200).print(table)
    print(f"data: subgoal step mean {step.mean():.2f}, max {step.max():.2f}")
    ds_span = results["data_span"]
    per = ds_span["per_task"]
    tasks = Table(title=f"tasks against the training windows ({span} rows): BFS cells spanned, {ds_span['bfs']}")
    for col in (
        "task",
        "BFS cells",
        "windows spanning >= it",
        *(f"{k}: subgoals / walk in wall" for k in results["variants"]),
    ):
        tasks.add_column(col)
    for t, v in per.items():
        cells = [
            f"{r['per_task'][t]['subgoal_wall_fraction']:.3f} / {r['per_task'][t]['walk/wall_point_fraction']:.3f}"
            for r in results["variants"].values()
        ]
        tasks.add_row(t, str(v["bfs"]), f"{v['windows_at_least']:.3f}", *cells)
    Console(width=200).print(tasks)
    best = Table(title="the plans best of N follows (least outside the data's support of N draws)")
    for col in ("variant", "N", "subgoals in wall", "walk in wall", "walk valid", "outside support"):
        best.add_column(col)
    for key, r in results["variants"].items():
        for n, b in r.get("best_of", {}).items():
            best.add_row(
                key,
                n,
                f"{b['subgoal_wall_fraction']:.3f}",
                f"{b['walk/wall_point_fraction']:.3f}",
                f"{b['walk/valid_fraction']:.2f}",
                f"{b['outside_support']:.3f}",
            )
    Console(width=200).print(best)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out, results, indent=2)


if __name__ == "__main__":
    main()
