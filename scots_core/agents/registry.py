"""Agent names -> classes and configs, and the profiles: `agent_config` resolves an agent's config (profile, then
the dataset's OGBench hyperparameters from `scots_core.hyperparams`, then overrides).

The rest of an agent's life is in its own module: `trained` (training on datasets), `policy` (what evaluation
drives), `checkpoint` (checkpoint directories)."""

from __future__ import annotations

import os
from typing import Any

from pydantic import BaseModel

from scots_core.agents.common import GCAgent
from scots_core.agents.crl import CRL, CRLConfig
from scots_core.agents.gcbc import GCBC, GCBCConfig
from scots_core.agents.gciql import GCIQL, GCIQLConfig
from scots_core.agents.hd import CONTROLLER_TRACKING, HIGH_SUPPORT, LEVEL_DEFAULTS, HDConfig
from scots_core.agents.hiql import HIQL, HIQLConfig
from scots_core.agents.qrl import QRL, QRLConfig
from scots_core.config import Profile, _merge
from scots_core.errors import UnknownNameError
from scots_core.hyperparams import agent_defaults, dataset_kind, hd_controller, hd_high_horizon

AnyAgentConfig = GCBCConfig | GCIQLConfig | HIQLConfig | CRLConfig | QRLConfig | HDConfig
GC_AGENTS: dict[str, tuple[type[GCAgent], type[BaseModel]]] = {
    "gcbc": (GCBC, GCBCConfig),
    "gciql": (GCIQL, GCIQLConfig),
    "hiql": (HIQL, HIQLConfig),
    "crl": (CRL, CRLConfig),
    "qrl": (QRL, QRLConfig),
}
AGENTS: tuple[str, ...] = (*GC_AGENTS, "hd")

_GC_PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    # 22k steps: the training-loop changes of issue 18 run GCIQL / HIQL / CRL 1.07-1.22x the float32 steps/s of
    # the 20k-step budget this profile had (bench/results/speed/train.json); bf16 does not pay at this width (256³:
    # 0.8-1.1x in 200-step rounds, speed/train_cpu_long_rounds.json), so the profile stays float32
    "cpu": {"hidden": (256, 256, 256), "batch_size": 256, "steps": 22_000, "log_every": 1000},
    "smoke": {"hidden": (32, 32), "batch_size": 64, "steps": 20, "log_every": 10},
}
_AGENT_PROFILE_EXTRA: dict[str, dict[str, dict[str, Any]]] = {
    "crl": {"smoke": {"latent_dim": 16}, "cpu": {"latent_dim": 256}},
    "qrl": {"smoke": {"latent_dim": 16, "components": 4}, "cpu": {"latent_dim": 256}},
}
_HD_LEVEL_PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {
        "d_model": 128,
        "depth": 4,
        "steps": 3000,
        "ema": 0.999,
        "clip_denoised": True,
        "sample_steps": 10,
        "log_every": 250,
    },
    "smoke": {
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
}

# What the high level changes on top of the level profile. cpu: a residual MLP over the flattened 21 x 2 subgoal
# window instead of the DiT: 9560 vs 531 windows/s on one core, so 20k steps at batch 256 (5.1M windows) fit in
# the DiT's 3000 x 64 time (358 vs 407 s). Its plans stay inside the maze more (subgoals in walls 9.8 -> 6.8 %,
# largest subgoal step 9.8 -> 5.0, the data's own 5.25; experiments/hd_levels.py), and HD on medium SCoTS data,
# seed 0, went 42 -> 82 % (docs/results/hd-plans.md)
_HD_MLP_LEVEL: dict[str, Any] = {"denoiser": "mlp", "d_model": 256, "depth": 3, "batch_size": 256, "lr": 1e-3}
_HD_HIGH_PROFILES: dict[str, dict[str, Any]] = {"paper": {}, "cpu": {**_HD_MLP_LEVEL, "steps": 20_000}, "smoke": {}}
# What the high level changes on pointmaze data on top of that. cpu: the subgoals also enter as Fourier features
# (sin/cos of 2^k·π·x, k < 4, of the normalised xy; StitcherConfig.input_fourier): on large SCoTS data subgoals in
# walls 20.7 -> 16.6 % at 20k steps (what 6x the steps gave the raw-coordinate net), HD+SCoTS 38 ± 4 -> 65 ± 12 %,
# HD on the original data 35 ± 5 -> 37 ± 4, medium unchanged (SCoTS 100 / 100 / 100 %, original 60 / 60 / 60,
# before 60 / 62 / 60) (docs/results/hd-plans.md, sessions 29-30). Not measured on antmaze: its profile is as it was.
_HD_POINT_HIGH_PROFILES: dict[str, dict[str, Any]] = {"paper": {}, "cpu": {"input_fourier": 4}, "smoke": {}}
# And on pointmaze large and giant (session 31): the mask strategy on half the batches. Masked on every batch a plan
# steps about half the data's pace, so 21 subgoals reach half of large's longest route (task 2, never solved); never
# masked, plans keep the pace but loop round a near goal (0 of 50). Half the batches keep both. On large also over
# 1.5x the paper's subgoal intervals (31 subgoals where it has 21): HD+SCoTS 65 ± 12 -> 82 ± 0 % (task 2, 19 BFS
# cells, 0 -> 30 of 30), on the original data 37 ± 4 either way. Giant keeps the paper's 41 (session 32): over 61
# its plans detour (2.6x the BFS distance, seed 0 30 %), over 41 seed 0 reaches 72 %. Not on medium, whose routes
# are short: the longer plans detour there (HD+SCoTS seed 0 100 -> 84 %) (docs/results/hd-plans.md).
# profile -> pointmaze size -> what its high level changes, and the factor on the paper's subgoal intervals
_HD_POINT_MAZE_HIGH: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {"large": {"mask_fraction": 0.5}, "giant": {"mask_fraction": 0.5}}
}
_HD_SUBGOAL_SCALE: dict[str, dict[str, float]] = {"cpu": {"large": 1.5}}
# What the low level changes on top of the level profile. cpu: the same residual MLP over the flattened 26 x 2
# window instead of the DiT; the DiT's dense plans stepped 0.53 on average (max 2.28, the data's max 0.77), the
# MLP's 0.15 (max 0.62), and with the MLP high level HD on medium SCoTS data, seed 0, best of 8, went 84 -> 92 %
# (plan points in walls 7.0 -> 2.2 %); an evaluation samples in 28 s instead of ~1000 s (docs/results/hd-plans.md)
_HD_LOW_PROFILES: dict[str, dict[str, Any]] = {"paper": {}, "cpu": {**_HD_MLP_LEVEL, "steps": 10_000}, "smoke": {}}
# HD planning settings per profile. cpu: follow the best of 16 plans (the one least outside the data's xy support);
# a CPU-trained planner still draws some plans that cross walls: with both MLP levels on medium SCoTS data (seed 0)
# plan points in walls are 7.1 % with 1 plan, 2.2 % with 8, 1.3 % with 16, 1.1 % with 32 (docs/results/hd-plans.md).
# A planning setting: training is unchanged, evaluation samples 16x the plans (cheap with MLP levels).
# And project both levels' samples onto that support at every DDIM step (`project_support="all"`): the same
# checkpoints, HD+SCoTS on medium s1/s2 94/96 -> 100/100 %, on large s0-s2 16/0/6 -> 42/38/34 %, no plan point
# in a wall (15 % before on large); on the original data medium s1 60 -> 62, large s0/s1 22/34 -> 40/34
# (docs/results/hd-plans.md, "Projected sampling"). Never worse on any checkpoint measured.
_HD_PLANNING_PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {"plan_samples": 16, "project_support": "all"},
    "smoke": {},
}
# And on pointmaze large and giant (sessions 34-35): of the better-supported half of the 16 plans, follow the one
# that comes within half a cell (2.0) of the goal soonest, cut there. Giant's 41-subgoal plans (1000 steps) for a
# goal a few cells away looped through the goal's cell 2 units off its centre and back (task 4: 4 / 0 / 0 of 10):
# the same checkpoints go 72 / 78 / 78 -> 86 / 92 / 80 % (task 4 5 / 8 / 1). The cut alone (at 1.0, or 2.0) stays
# at 75-78 % on average; a soonest-arrival score adding the outside length took plans leaping walls (task 5 s0
# 7 -> 1 of 10). On large the same setting takes the same checkpoints 82 / 82 / 82 -> 98 / 94 / 86 %, HD on the
# original data 40 / 32 / 38 unchanged (task 1 6 / 6 / 7 -> 10 / 10 / 10 of 10; no plan point in a wall either
# way, moves through a wall 0.17 -> 0.21 %). Medium (100 %) keeps the best-supported plan
# (docs/results/hd-plans.md, sessions 34 and 35).
_ARRIVAL = {"plan_select": "arrival", "cut_at_goal": True, "arrive_tol": 2.0}
_HD_POINT_MAZE_PLANNING: dict[str, dict[str, dict[str, Any]]] = {"cpu": {"large": _ARRIVAL, "giant": _ARRIVAL}}


def agent_config(
    agent: str,
    profile: Profile = "cpu",
    dataset: str | os.PathLike[str] | None = None,
    overrides: dict[str, Any] | None = None,
) -> AnyAgentConfig:
    """Resolve profile defaults, then the dataset's OGBench hyperparameters, then `overrides`."""
    if agent not in AGENTS:
        raise UnknownNameError(f"unknown agent '{agent}' (expected one of {', '.join(AGENTS)})")
    if profile not in _GC_PROFILES:
        raise ValueError(f"unknown profile '{profile}' (expected one of {sorted(_GC_PROFILES)})")
    kind = dataset_kind(dataset) if dataset is not None else None
    if agent == "hd":
        level = _HD_LEVEL_PROFILES[profile]
        ctrl = str((overrides or {}).get("controller", {}).get("agent", hd_controller(kind)))
        if ctrl not in CONTROLLER_TRACKING:
            raise UnknownNameError(f"unknown HD controller '{ctrl}' (expected one of {', '.join(CONTROLLER_TRACKING)})")
        controller = {"agent": ctrl, **_GC_PROFILES[profile], **_AGENT_PROFILE_EXTRA.get(ctrl, {}).get(profile, {})}
        point = kind is not None and kind.robot == "point"
        maze = kind.maze if kind is not None and point else None
        intervals = (hd_high_horizon(kind) - 1) * _HD_SUBGOAL_SCALE.get(profile, {}).get(maze or "", 1.0)
        values: dict[str, Any] = {
            "high": {
                "horizon": int(intervals) + 1,
                **LEVEL_DEFAULTS,
                **HIGH_SUPPORT,
                **level,
                **_HD_HIGH_PROFILES[profile],
                **(_HD_POINT_HIGH_PROFILES[profile] if point else {}),
                **_HD_POINT_MAZE_HIGH.get(profile, {}).get(maze or "", {}),
            },
            "low": {"horizon": 26, **LEVEL_DEFAULTS, **level, **_HD_LOW_PROFILES[profile]},
            "controller": _merge(controller, agent_defaults(ctrl, kind)),
            **CONTROLLER_TRACKING[ctrl],
            **_HD_PLANNING_PROFILES[profile],
            **_HD_POINT_MAZE_PLANNING.get(profile, {}).get(maze or "", {}),
        }
        return HDConfig.model_validate(_merge(values, overrides or {}))
    values = {"agent": agent, **_GC_PROFILES[profile], **_AGENT_PROFILE_EXTRA.get(agent, {}).get(profile, {})}
    values = _merge(_merge(values, agent_defaults(agent, kind)), overrides or {})
    return GC_AGENTS[agent][1].model_validate(values)  # type: ignore[return-value]


def config_model(cfg: dict[str, Any]) -> AnyAgentConfig:
    """A resolved config (JSON) back into its model."""
    if cfg.get("agent") == "hd":
        return HDConfig.model_validate(cfg)
    return GC_AGENTS[cfg["agent"]][1].model_validate(cfg)  # type: ignore[return-value]


def build_agent(cfg: BaseModel, obs_dim: int, act_dim: int) -> GCAgent:
    cls = GC_AGENTS[cfg.agent][0]  # type: ignore[attr-defined]
    return cls(obs_dim, act_dim, cfg)  # type: ignore[call-arg]
