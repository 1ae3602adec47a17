"""How well a trained stitcher bridges two states: windows sampled between real endpoints, replayed in MuJoCo.

    python experiments/stitcher_bridge.py runs/data/pointmaze-medium-stitch-v0.npz \
        runs/aug-medium-cpu2/checkpoints runs/aug-medium-cpu3/checkpoints --out bench/results/stitcher_bridge.json

For each checkpoint folder (an augment run's `checkpoints/`: stitcher + inverse dynamics), draw `--windows`
real H-state windows of the dataset, keep their first and last state, and let the stitcher regenerate the
H-2 states between them (what refinement does to every window of a stitched trajectory). The actions are
labelled by the same folder's inverse dynamics and every transition is replayed in the simulator:
- `replay_mean`: mean replay error over the window's H-1 transitions;
- `replay_first` / `replay_last`: the transition out of the fixed first state / into the fixed last state
  (in a refined trajectory the first one is the junction between two windows);
- `step_first`, `step_interior`, `step_last`: xy step lengths (the data's own mean is printed beside them).
`--sampler steps:temperature` (repeatable) re-samples the same windows with other DDIM settings.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from scots_core.checkpoints import load_invdyn, load_stitcher
from scots_core.datasets import load_npz
from scots_core.diffusion import StitcherModel
from scots_core.envs import make_env
from scots_core.invdyn import label_actions


def bridge_stats(model: StitcherModel, invdyn_dir: Path, real: np.ndarray, env_name: str) -> dict[str, float]:
    inv, inv_norm = load_invdyn(invdyn_dir / "invdyn.pt")
    windows = model.sample(real[:, 0], real[:, -1], np.random.default_rng(1))
    steps = np.linalg.norm(np.diff(windows[..., :2], axis=1), axis=2)
    actions = label_actions(inv, inv_norm, windows)
    env = make_env(env_name)
    try:
        b, h, _ = windows.shape
        err = np.empty((b, h - 1))
        for i in range(b):
            for t in range(h - 1):
                qpos, qvel = env.state_from_observation(windows[i, t])
                err[i, t] = np.linalg.norm(env.replay(qpos, qvel, actions[i, t]) - windows[i, t + 1])
    finally:
        env.close()
    return {
        "replay_mean": float(err.mean()),
        "replay_first": float(err[:, 0].mean()),
        "replay_last": float(err[:, -1].mean()),
        "step_first": float(steps[:, 0].mean()),
        "step_interior": float(steps[:, 1:-1].mean()),
        "step_last": float(steps[:, -1].mean()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("checkpoints", type=Path, nargs="+", help="augment runs' checkpoints/ folders")
    p.add_argument("--windows", type=int, default=500)
    p.add_argument("--sampler", action="append", default=[], help="steps:temperature, besides the saved one")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    ds = load_npz(args.dataset)
    name = args.dataset.stem
    rows: list[dict[str, Any]] = []
    real_step = None
    for ck in args.checkpoints:
        saved = load_stitcher(ck / "stitcher.pt")
        h = saved.cfg.horizon
        starts = np.random.default_rng(0).choice(ds.window_starts(h), args.windows)
        real = ds.observations[starts[:, None] + np.arange(h)]
        real_step = float(np.linalg.norm(np.diff(real[..., :2], axis=1), axis=2).mean())
        settings = [(saved.cfg.sample_steps, saved.cfg.temperature)]
        settings += [(int(a.split(":")[0]), float(a.split(":")[1])) for a in args.sampler]
        for steps, temp in dict.fromkeys(settings):
            cfg = saved.cfg.model_copy(update={"sample_steps": steps, "temperature": temp})
            model = StitcherModel(saved.ema, saved.normalizer, cfg, saved.bounds, saved.frame_scale)
            stats = bridge_stats(model, ck, real, name)
            rows.append(
                {"checkpoints": str(ck), "frame": cfg.frame, "train_steps": cfg.steps, **stats}
                | {"sample_steps": steps, "temperature": temp}
            )

    table = Table(title=f"stitcher bridging {args.windows} real windows of {name} (data step {real_step:.3f})")
    for col in (
        "checkpoints",
        "frame",
        "train",
        "DDIM",
        "temp",
        "replay mean",
        "first",
        "last",
        "step 1st",
        "step mid",
        "step last",
    ):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["checkpoints"],
            r["frame"],
            str(r["train_steps"]),
            str(r["sample_steps"]),
            f"{r['temperature']:g}",
            *(f"{r[k]:.4f}" for k in ("replay_mean", "replay_first", "replay_last")),
            *(f"{r[k]:.3f}" for k in ("step_first", "step_interior", "step_last")),
        )
    Console(width=170).print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"dataset": name, "data_step": real_step, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
