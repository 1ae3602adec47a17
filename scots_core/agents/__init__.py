"""Downstream agents trained on (augmented) OGBench datasets: GCBC, GCIQL, HIQL, CRL, QRL and the HD planner.

`agent_config` resolves an agent's config (profile + the dataset's OGBench hyperparameters + overrides),
`train` trains it on one or more datasets and `save_checkpoint` / `load_policy` move it through a
checkpoint directory that `scots evaluate` reads.
"""

from __future__ import annotations

from scots_core.agents.checkpoint import load_policy, save_checkpoint
from scots_core.agents.common import AgentConfig, GCAgent, GoalSampler, train_agent
from scots_core.agents.policy import AgentPolicy, Policy
from scots_core.agents.registry import AGENTS, AnyAgentConfig, agent_config, dataset_kind
from scots_core.agents.trained import train

__all__ = [
    "AGENTS",
    "AgentConfig",
    "AgentPolicy",
    "AnyAgentConfig",
    "GCAgent",
    "GoalSampler",
    "Policy",
    "agent_config",
    "dataset_kind",
    "load_policy",
    "save_checkpoint",
    "train",
    "train_agent",
]
