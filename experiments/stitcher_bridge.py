"""How well a trained stitcher bridges two states: windows sampled between real endpoints, replayed in MuJoCo.

    python experiments/stitcher_bridge.py runs/data/pointmaze-medium-stitch-v0.npz \
        runs/aug-medium-cpu2/checkpoints runs/aug-medium-cpu3/checkpoints \
        --out bench/results/ablations/stitcher_bridge.json

    # bench/results/ablations/stitcher_bridge_medium_moving.json: the cpu run (runs/aug) and the previous cpu
    # stitcher (runs/aug-medium-cpu3) against variants trained here, on the windows refinement bridges
    python experiments/stitcher_bridge.py runs/data/pointmaze-medium-stitch-v0.npz runs/aug/checkpoints \
        runs/aug-medium-cpu3/checkpoints --min-xy-displacement 2 \
        --train mask_moving:mask_strategy=true,temperature=0.5 \
        --train nomask_all:min_xy_displacement=0,temperature=0.5 --sampler 20:0.5 --sampler 20:0.2 \
        --out bench/results/ablations/stitcher_bridge_medium_moving.json

For each checkpoint folder (an augment run's `checkpoints/`: stitcher + inverse dynamics), draw `--windows`
real H-state windows of the dataset, keep their first and last state, and let the stitcher regenerate the
H-2 states between them (what refinement does to every window of a stitched trajectory). The actions are
labelled by the same folder's inverse dynamics and every transition is replayed in the simulator:
- `replay_mean`: mean replay error over the window's H-1 transitions;
- `replay_first` / `replay_last`: the transition out of the fixed first state / into the fixed last state
  (in a refined trajectory the first one is the junction between two windows);
- `step_first`, `step_interior`, `step_last`: xy step lengths (the data's own mean is printed beside them).
`--sampler steps:temperature[:bf16]` (repeatable) re-samples the same windows with other DDIM settings
(`:bf16`: the denoiser's matmuls in bfloat16, as `refine.bf16` does).
The bf16 check of docs/results/refinement-error.md:
    python experiments/stitcher_bridge.py runs/data/pointmaze-medium-stitch-v0.npz runs/aug/checkpoints \
        --min-xy-displacement 2 --sampler 20:0.2:bf16
`--train NAME:field=value,...` (repeatable) first trains a stitcher with the `--profile` settings and these
`stitcher.` overrides on DATASET into `--work/NAME` (reused when its config is unchanged), with the inverse
dynamics of the first checkpoints folder, and adds it to the comparison.
"""

from __future__ import annotations

import argparse
import itertools
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from scots_core.atomic import atomic_write_json
from scots_core.checkpoints import load_invdyn, load_stitcher, save_stitcher
from scots_core.config import augment_spec, parse_overrides
from scots_core.datasets import Dataset, Normalizer, load_npz
from scots_core.diffusion import StartFrame, StitcherModel, offset_bounds, train_stitcher
from scots_core.envs import make_env
from scots_core.invdyn import label_actions
from scots_core.profiles import ANT_TORSO_QUATERNION, PROFILES
from scots_core.refine import unit_quaternions


def bridge_stats(
    model: StitcherModel,
    invdyn_dir: Path,
    real: np.ndarray,
    env_name: str,
    bf16: bool = False,
    quaternion: tuple[int, ...] = (),
) -> dict[str, float]:
    inv, inv_norm = load_invdyn(invdyn_dir / "invdyn.pt")
    windows = model.sample(real[:, 0], real[:, -1], np.random.default_rng(1), bf16)
    if quaternion:  # as refine.unit_quaternion does (antmaze)
        unit_quaternions(windows[:, 1:-1], quaternion)
    steps = np.linalg.norm(np.diff(windows[..., :2], axis=1), axis=2)
    actions = label_actions(inv, inv_norm, windows)
    env = make_env(env_name)
    try:
        b, h, _ = windows.shape
        err = np.empty((b, h - 1))
        err_xy = np.empty((b, h - 1))
        for i in range(b):
            for t in range(h - 1):
                qpos, qvel = env.state_from_observation(windows[i, t])
                diff = env.replay(qpos, qvel, actions[i, t]) - windows[i, t + 1]
                err[i, t], err_xy[i, t] = np.linalg.norm(diff), np.linalg.norm(diff[:2])
    finally:
        env.close()
    return {
        "replay_mean": float(err.mean()),
        "replay_first": float(err[:, 0].mean()),
        "replay_last": float(err[:, -1].mean()),
        "replay_xy_mean": float(err_xy.mean()),
        "replay_xy_first": float(err_xy[:, 0].mean()),
        "step_first": float(steps[:, 0].mean()),
        "step_interior": float(steps[:, 1:-1].mean()),
        "step_last": float(steps[:, -1].mean()),
    }


def parse_sampler(text: str) -> tuple[int, float, bool]:
    """`steps:temperature[:bf16]` -> (steps, temperature, bf16)."""
    parts = text.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "bf16"):
        raise SystemExit(f"--sampler: expected steps:temperature[:bf16], got {text!r}")
    return int(parts[0]), float(parts[1]), len(parts) == 3


def train_variant(ds: Dataset, item: str, base: Path, args: argparse.Namespace) -> Path:
    """`NAME:field=value,...` -> a stitcher trained with the profile + overrides, in args.work/NAME."""
    name, _, fields = item.partition(":")
    over = parse_overrides([f"stitcher.{kv}" for kv in fields.split(",") if kv])
    cfg = augment_spec(args.profile, args.seed, over, dataset=args.dataset.name).stitcher
    out = args.work / name
    if (out / "stitcher.pt").exists() and load_stitcher(out / "stitcher.pt").cfg == cfg:
        return out
    out.mkdir(parents=True, exist_ok=True)
    print(f"training stitcher variant {name}: {fields or 'profile defaults'}", flush=True)
    model = train_stitcher(ds, Normalizer.fit(ds.observations), cfg, args.seed).model
    save_stitcher(out / "stitcher.pt", model, ds.obs_dim)
    shutil.copyfile(base / "invdyn.pt", out / "invdyn.pt")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("checkpoints", type=Path, nargs="+", help="augment runs' checkpoints/ folders")
    p.add_argument("--windows", type=int, default=500)
    p.add_argument(
        "--min-xy-displacement",
        type=float,
        default=0.0,
        help="draw only windows whose endpoints are >= this apart in xy (2.0 = the stitching pool's filter: "
        "the kind of window refinement bridges)",
    )
    p.add_argument("--sampler", action="append", default=[], help="steps:temperature[:bf16], besides the saved one")
    p.add_argument("--train", action="append", default=[], metavar="NAME:FIELD=VALUE,...")
    p.add_argument("--profile", default="cpu", choices=PROFILES, help="base of --train variants")
    p.add_argument("--seed", type=int, default=0, help="seed of --train variants")
    p.add_argument("--work", type=Path, default=Path("runs/stitcher-variants"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--clip-offsets",
        action="store_true",
        help="also sample with stitcher.clip_offsets (fitted on DATASET if needed)",
    )
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    ds = load_npz(args.dataset)
    name = args.dataset.stem
    rows: list[dict[str, Any]] = []
    real_step = None
    folders = list(args.checkpoints) + [train_variant(ds, item, args.checkpoints[0], args) for item in args.train]
    for ck in folders:
        saved = load_stitcher(ck / "stitcher.pt")
        h = saved.cfg.horizon
        starts = ds.window_starts(h)
        if args.min_xy_displacement > 0:
            starts = starts[ds.window_displacement(starts, h) >= args.min_xy_displacement]
        starts = np.random.default_rng(0).choice(starts, args.windows)
        real = ds.observations[starts[:, None] + np.arange(h)]
        real_step = float(np.linalg.norm(np.diff(real[..., :2], axis=1), axis=2).mean())
        settings = [(saved.cfg.sample_steps, saved.cfg.temperature, False)]
        settings += [parse_sampler(a) for a in args.sampler]
        offsets = saved.offset_bounds
        if args.clip_offsets and offsets is None and saved.frame_scale is not None:  # fitted here, as training does
            probe = np.random.default_rng(5).choice(ds.window_starts(h), 20_000)
            g = torch.from_numpy(saved.normalizer.normalize(ds.observations[probe[:, None] + np.arange(h)]))
            offsets = offset_bounds(StartFrame(torch.from_numpy(saved.frame_scale)).encode(g)[0])
        clips = [saved.cfg.clip_offsets] + ([True] if args.clip_offsets and not saved.cfg.clip_offsets else [])
        for (steps, temp, bf16), clip_off in itertools.product(dict.fromkeys(settings), clips):
            update = {"sample_steps": steps, "temperature": temp, "clip_offsets": clip_off}
            cfg = saved.cfg.model_copy(update=update)
            model = StitcherModel(saved.ema, saved.normalizer, cfg, saved.bounds, saved.frame_scale, None, offsets)
            quaternion = ANT_TORSO_QUATERNION if ds.obs_dim == 29 else ()  # antmaze: refine.unit_quaternion
            stats = bridge_stats(model, ck, real, name, bf16, quaternion)
            rows.append(
                {"checkpoints": str(ck), "frame": cfg.frame, "train_steps": cfg.steps}
                | {"mask_strategy": cfg.mask_strategy, "train_min_xy_displacement": cfg.min_xy_displacement, **stats}
                | {"sample_steps": steps, "temperature": temp, "bf16": bf16, "clip_offsets": clip_off}
            )

    moving = f", moving >= {args.min_xy_displacement:g}" if args.min_xy_displacement > 0 else ""
    table = Table(title=f"stitcher bridging {args.windows} real windows of {name}{moving} (data step {real_step:.3f})")
    for col in (
        "checkpoints",
        "frame",
        "train",
        "mask",
        "≥xy",
        "DDIM",
        "temp",
        "bf16",
        "offsets",
        "replay mean",
        "xy mean",
        "xy first",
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
            "on" if r["mask_strategy"] else "off",
            f"{r['train_min_xy_displacement']:g}",
            str(r["sample_steps"]),
            f"{r['temperature']:g}",
            "on" if r["bf16"] else "off",
            "on" if r["clip_offsets"] else "off",
            *(
                f"{r[k]:.4f}"
                for k in ("replay_mean", "replay_xy_mean", "replay_xy_first", "replay_first", "replay_last")
            ),
            *(f"{r[k]:.3f}" for k in ("step_first", "step_interior", "step_last")),
        )
    Console(width=170).print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"dataset": name, "min_xy_displacement": args.min_xy_displacement, "data_step": real_step}
        atomic_write_json(args.out, meta | {"rows": rows}, indent=1)


if __name__ == "__main__":
    main()
