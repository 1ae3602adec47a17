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

# cpu high level: a residual MLP over the flattened subgoal window, faster than the DiT and its plans closer to the
# data (docs/results/hd-plans.md)
_HD_MLP_LEVEL: dict[str, Any] = {"denoiser": "mlp", "d_model": 256, "depth": 3, "batch_size": 256, "lr": 1e-3}
_HD_HIGH_PROFILES: dict[str, dict[str, Any]] = {"paper": {}, "cpu": {**_HD_MLP_LEVEL, "steps": 20_000}, "smoke": {}}
# cpu high level on pointmaze: subgoals also as Fourier features of xy, fewer subgoals in walls (hd-plans.md)
_HD_POINT_HIGH_PROFILES: dict[str, dict[str, Any]] = {"paper": {}, "cpu": {"input_fourier": 4}, "smoke": {}}
# cpu high level on pointmaze large and giant: the mask strategy on half the batches, so plans both reach round
# the maze and stop at a near goal; large over 1.5x the paper's subgoal intervals (hd-plans.md)
_HD_POINT_MAZE_HIGH: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {"large": {"mask_fraction": 0.5}, "giant": {"mask_fraction": 0.5}}
}
_HD_SUBGOAL_SCALE: dict[str, dict[str, float]] = {"cpu": {"large": 1.5}}
# cpu low level: the same residual MLP: dense plans at the data's step size, sampled far faster (hd-plans.md)
_HD_LOW_PROFILES: dict[str, dict[str, Any]] = {"paper": {}, "cpu": {**_HD_MLP_LEVEL, "steps": 10_000}, "smoke": {}}
# cpu planning: the best-supported of 16 plans, both levels' samples projected onto the data's xy support at
# every denoising step (planning only: training unchanged; hd-plans.md, "Projected sampling")
_HD_PLANNING_PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {"plan_samples": 16, "project_support": "all"},
    "smoke": {},
}
# cpu planning on pointmaze large and giant: of the better-supported half, the plan that arrives within half a
# cell of the goal soonest, cut there, against plans looping through a near goal's cell (hd-plans.md)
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
