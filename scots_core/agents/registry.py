"""Agent names -> classes and configs: `agent_config` resolves an agent's config (the profile's values on the
dataset from `scots_core.profiles`, then its OGBench hyperparameters from `scots_core.hyperparams`, then
overrides).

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
from scots_core.config import Profile
from scots_core.envs import DatasetName
from scots_core.errors import UnknownNameError
from scots_core.hyperparams import agent_defaults, dataset_kind, hd_controller, hd_high_horizon
from scots_core.profiles import PROFILES, merge, resolve

AnyAgentConfig = GCBCConfig | GCIQLConfig | HIQLConfig | CRLConfig | QRLConfig | HDConfig
GC_AGENTS: dict[str, tuple[type[GCAgent], type[BaseModel]]] = {
    "gcbc": (GCBC, GCBCConfig),
    "gciql": (GCIQL, GCIQLConfig),
    "hiql": (HIQL, HIQLConfig),
    "crl": (CRL, CRLConfig),
    "qrl": (QRL, QRLConfig),
}
AGENTS: tuple[str, ...] = (*GC_AGENTS, "hd")


def agent_config(
    agent: str,
    profile: Profile = "cpu",
    dataset: str | os.PathLike[str] | None = None,
    overrides: dict[str, Any] | None = None,
) -> AnyAgentConfig:
    """Resolve the profile's values on the dataset (`scots_core.profiles`), then its OGBench hyperparameters
    (`scots_core.hyperparams`), then `overrides`."""
    if agent not in AGENTS:
        raise UnknownNameError(f"unknown agent '{agent}' (expected one of {', '.join(AGENTS)})")
    if profile not in PROFILES:
        raise ValueError(f"unknown profile '{profile}' (expected one of {sorted(PROFILES)})")
    kind = dataset_kind(dataset) if dataset is not None else None
    if agent == "hd":
        ctrl = str((overrides or {}).get("controller", {}).get("agent", hd_controller(kind)))
        if ctrl not in CONTROLLER_TRACKING:
            raise UnknownNameError(f"unknown HD controller '{ctrl}' (expected one of {', '.join(CONTROLLER_TRACKING)})")
        controller = _gc_values(ctrl, profile, kind)
        level = resolve("hd.level", profile, kind)
        scale = resolve("hd.subgoal_scale", profile, kind).get("scale", 1.0)
        high = merge({"horizon": int((hd_high_horizon(kind) - 1) * scale) + 1, **LEVEL_DEFAULTS, **HIGH_SUPPORT}, level)
        values: dict[str, Any] = {
            "high": merge(high, resolve("hd.high", profile, kind)),
            "low": merge(merge({"horizon": 26, **LEVEL_DEFAULTS}, level), resolve("hd.low", profile, kind)),
            "controller": merge(controller, agent_defaults(ctrl, kind)),
            **CONTROLLER_TRACKING[ctrl],
            **resolve("hd.planning", profile, kind),
        }
        return HDConfig.model_validate(merge(values, overrides or {}))
    values = merge(_gc_values(agent, profile, kind), agent_defaults(agent, kind))
    return GC_AGENTS[agent][1].model_validate(merge(values, overrides or {}))  # type: ignore[return-value]


def _gc_values(agent: str, profile: Profile, kind: DatasetName | None) -> dict[str, Any]:
    """A GCRL agent's profile values: every agent's, then its own."""
    return {"agent": agent, **merge(resolve("agent", profile, kind), resolve(f"agent:{agent}", profile, kind))}


def config_model(cfg: dict[str, Any]) -> AnyAgentConfig:
    """A resolved config (JSON) back into its model."""
    if cfg.get("agent") == "hd":
        return HDConfig.model_validate(cfg)
    return GC_AGENTS[cfg["agent"]][1].model_validate(cfg)  # type: ignore[return-value]


def build_agent(cfg: BaseModel, obs_dim: int, act_dim: int) -> GCAgent:
    cls = GC_AGENTS[cfg.agent][0]  # type: ignore[attr-defined]
    return cls(obs_dim, act_dim, cfg)  # type: ignore[call-arg]
