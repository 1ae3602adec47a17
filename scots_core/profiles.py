"""The profiles as one declarative table: what `smoke`, `cpu`, `cpu-long` and `paper` change, per maze family,
maze and dataset type, in each section of a config. One `resolve()` reads it. `cpu-long` extends `cpu`
(`PARENTS`): `cpu`'s rules, then its own longer training budgets and the paper's trajectory count on antmaze.

A rule is keyed by (profile, family, maze, dataset type), each part a name or `"*"`, and holds overrides per
section:

- `augment`: the augmentation spec (`config.AugmentSpec`: embed / invdyn / stitcher / stitch / refine);
- `agent`: every GCRL agent (and HD's controller); `agent:NAME`: that agent only;
- `hd.level`: both HD levels; `hd.high`, `hd.low`: one level; `hd.planning`: HD's planning fields;
- `hd.subgoal_scale`: `{"scale": s}` stretches HD's subgoal intervals (`hyperparams.hd_high_horizon`).

Rules apply from the least to the most specific (fewer `"*"` parts wins; ties in table order), each merged
deeply into what came before, and overrides merge last. OGBench's own per-dataset values are not here: they
are `scots_core.hyperparams`, applied between the profile and the overrides. `paper` is the release's settings:
no rule but the antmaze stitcher's 1M steps. The evidence behind each rule is in `docs/results/`.
"""

from __future__ import annotations

from typing import Any

from scots_core.envs import DatasetName

PROFILES: tuple[str, ...] = ("paper", "cpu", "cpu-long", "smoke")
# a profile that extends another: the parent's rules apply first, then its own (whatever their specificity)
PARENTS: dict[str, str] = {"cpu-long": "cpu"}
SECTIONS: tuple[str, ...] = (
    "augment",
    "agent",
    "agent:crl",
    "agent:qrl",
    "hd.level",
    "hd.high",
    "hd.low",
    "hd.planning",
    "hd.subgoal_scale",
)

ANT_TORSO_QUATERNION = (3, 4, 5, 6)  # in the 29-d ant state: qpos 15 (xy, torso height, quaternion, 8 joints), qvel 14
ANT_POSTURE_DIMS = (2, *range(7, 15))  # torso height and the 8 joint angles

_MLP_LEVEL = {"denoiser": "mlp", "d_model": 256, "depth": 3, "batch_size": 256, "lr": 1e-3}
_ARRIVAL = {"plan_select": "arrival", "cut_at_goal": True, "arrive_tol": 2.0}

Key = tuple[str, str, str, str]  # (profile, family, maze, dataset type); "*" matches any
TABLE: list[tuple[Key, dict[str, dict[str, Any]]]] = [
    (
        ("cpu", "*", "*", "*"),
        {
            "augment": {
                "embed": {"hidden": (256, 256, 256), "steps": 3000, "batch_size": 512, "log_every": 250},
                "invdyn": {"steps": 3000, "delta_input": True, "log_every": 250},
                "stitcher": {
                    "d_model": 128,
                    "depth": 4,
                    "steps": 4000,
                    "batch_size": 64,
                    "ema": 0.999,
                    "clip_denoised": True,
                    "frame": "start",  # 4000 steps resolve the first step only in the start frame (refinement-error.md)
                    "mask_strategy": False,  # with it a short-trained model front-loads long windows (same page)
                    "min_xy_displacement": 2.0,  # train on the windows refinement bridges
                    "temperature": 0.2,  # the lowest replay error per step (refinement-error.md)
                    "log_every": 250,
                },
                "stitch": {"num_train": 1000, "num_val": 100, "max_pool": 400_000, "knn_backend": "kdtree"},
                # redraw windows that cut wall corners; bf16 only where the CPU has it natively (benchmarks.md)
                "refine": {"batch_windows": 200, "resample_invalid": 2, "bf16": "auto"},
            },
            "agent": {"hidden": (256, 256, 256), "batch_size": 256, "steps": 22_000, "log_every": 1000},
            "agent:crl": {"latent_dim": 256},
            "agent:qrl": {"latent_dim": 256},
            "hd.level": {
                "d_model": 128,
                "depth": 4,
                "steps": 3000,
                "ema": 0.999,
                "clip_denoised": True,
                "sample_steps": 10,
                "log_every": 250,
            },
            "hd.high": {**_MLP_LEVEL, "steps": 20_000},  # a residual MLP: plans closer to the data (hd-plans.md)
            "hd.low": {**_MLP_LEVEL, "steps": 10_000},
            # the best-supported of 16 plans, projected onto the data's xy support (hd-plans.md)
            "hd.planning": {"plan_samples": 16, "project_support": "all"},
        },
    ),
    (
        ("smoke", "*", "*", "*"),
        {
            "augment": {
                "embed": {"hidden": (64, 64), "latent_dim": 8, "steps": 60, "batch_size": 128, "log_every": 20},
                "invdyn": {"hidden": 64, "steps": 60, "batch_windows": 16, "delta_input": True, "log_every": 20},
                "stitcher": {
                    "d_model": 32,
                    "depth": 1,
                    "heads": 2,
                    "steps": 30,
                    "batch_size": 16,
                    "ema": 0.9,
                    "clip_denoised": True,
                    "frame": "start",  # the cpu profile's path
                    "mask_strategy": False,
                    "min_xy_displacement": 2.0,
                    "temperature": 0.2,
                    "sample_steps": 4,
                    "log_every": 10,
                },
                "stitch": {"num_train": 6, "num_val": 2, "segments": 4, "chunk_trajectories": 4, "max_pool": 20_000},
                "refine": {"batch_windows": 16, "resample_invalid": 1},
            },
            "agent": {"hidden": (32, 32), "batch_size": 64, "steps": 20, "log_every": 10},
            "agent:crl": {"latent_dim": 16},
            "agent:qrl": {"latent_dim": 16, "components": 4},
            "hd.level": {
                "d_model": 32,
                "depth": 1,
                "heads": 2,
                "steps": 20,
                "batch_size": 16,
                "ema": 0.9,
                "clip_denoised": True,
                "sample_steps": 3,
                "log_every": 10,
            },
        },
    ),
    (("paper", "antmaze", "*", "*"), {"augment": {"stitcher": {"steps": 1_000_000}}}),  # the release's antmaze
    (
        ("cpu", "antmaze", "*", "*"),
        {
            "augment": {
                # unit torso quaternions, posture clamped to the data's range, only the 5 states round each
                # junction redrawn (antmaze-augment.md)
                "refine": {"unit_quaternion": ANT_TORSO_QUATERNION, "clamp_to_support": True, "junction_horizon": 7},
                # 29-d windows need 3x the pointmaze steps; offsets clamped to the data's (antmaze-augment.md)
                "stitcher": {"steps": 12_000, "support_dims": ANT_POSTURE_DIMS, "clip_offsets": True},
            }
        },
    ),
    (
        ("smoke", "antmaze", "*", "*"),
        {
            "augment": {
                "refine": {"unit_quaternion": ANT_TORSO_QUATERNION, "clamp_to_support": True},
                "stitcher": {"support_dims": ANT_POSTURE_DIMS, "clip_offsets": True},
            }
        },
    ),
    # explore data drifts: φ needs 10000 steps to retrieve near windows (antmaze-reproduction.md)
    (("cpu", "antmaze", "*", "explore"), {"augment": {"embed": {"steps": 10_000}}}),
    (("cpu", "pointmaze", "*", "*"), {"hd.high": {"input_fourier": 4}}),  # fewer subgoals in walls (hd-plans.md)
    # mask strategy on half the batches; the arrival rule among the better-supported half (hd-plans.md)
    (
        ("cpu", "pointmaze", "large", "*"),
        {"hd.high": {"mask_fraction": 0.5}, "hd.subgoal_scale": {"scale": 1.5}, "hd.planning": _ARRIVAL},
    ),
    (("cpu", "pointmaze", "giant", "*"), {"hd.high": {"mask_fraction": 0.5}, "hd.planning": _ARRIVAL}),
    # `cpu-long`: the `cpu` profile with the training budgets antmaze needs (antmaze-budget.md). The CRL
    # controller's cap on BFS plans saturates at 200k steps (large-stitch, seed 0: 78 / 90 / 88 / 98 / 96 % at
    # 22k / 50k / 100k / 200k / 300k), so every GCRL agent (and HD's controller) trains 200k steps. HD's high
    # level trains 100k: its plans on the SCoTS data are flat from 20k to 200k steps (18-19 % of subgoals in
    # walls), and a rule fixed before that curve, read literally, gives 100k (0 / 0 / 1 / 1 wall-free plans of
    # 80). The augmentation makes the paper's 5000 + 500 trajectories with `cpu`'s models: 31.6 min of stitching
    # and refinement on one core, against hours of training.
    (
        ("cpu-long", "antmaze", "*", "*"),
        {
            "agent": {"steps": 200_000},
            "hd.high": {"steps": 100_000},
            "augment": {"stitch": {"num_train": 5000, "num_val": 500}},
        },
    ),
]


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`over` merged into `base`, nested dicts key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def lineage(profile: str) -> list[str]:
    """`profile` and the profiles it extends (`PARENTS`), the most basic first."""
    chain = [profile]
    while chain[-1] in PARENTS:
        chain.append(PARENTS[chain[-1]])
    return chain[::-1]


def _matches(key: Key, profile: str, kind: DatasetName | None) -> bool:
    want = (profile, *((kind.family, kind.maze, kind.dataset_type) if kind is not None else (None, None, None)))
    return all(k == "*" or k == w for k, w in zip(key, want, strict=True))


def resolve(section: str, profile: str, kind: DatasetName | None = None) -> dict[str, Any]:
    """What `profile` sets in `section` on the dataset `kind` (None: no dataset, the profile's own rules): the
    rules of the profiles it extends first, then its own; within a profile, from the least specific."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile '{profile}' (expected one of {sorted(PROFILES)})")
    if section not in SECTIONS and not section.startswith("agent:"):
        raise ValueError(f"unknown profile section '{section}' (expected one of {', '.join(SECTIONS)})")
    chain = lineage(profile)
    rules = sorted(
        (i for i, (key, _) in enumerate(TABLE) if any(_matches(key, p, kind) for p in chain)),
        key=lambda i: (chain.index(TABLE[i][0][0]), 4 - TABLE[i][0].count("*"), i),
    )
    out: dict[str, Any] = {}
    for i in rules:
        out = merge(out, TABLE[i][1].get(section, {}))
    return out
