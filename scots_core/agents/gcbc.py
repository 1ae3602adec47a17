"""GCBC: goal-conditioned behaviour cloning, π(a | s, g) by maximum likelihood on dataset actions.

    loss = -mean log N(a; μ([s; g]), I)
with g a uniformly sampled future state of the same trajectory (OGBench's actor goals, p_traj = 1).
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field

from scots_core.agents.common import AgentConfig, GaussianActor, GCAgent, Info


class GCBCConfig(AgentConfig):
    agent: Literal["gcbc"] = Field("gcbc", description="Agent name")


class GCBC(GCAgent):
    name = "gcbc"

    def __init__(self, obs_dim: int, act_dim: int, cfg: GCBCConfig):
        super().__init__()
        self.cfg = cfg
        self.actor = GaussianActor(2 * obs_dim, cfg.hidden, act_dim)

    def actor_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """Negative log-likelihood of the dataset action at the actor goal."""
        mean = self.actor(torch.cat([batch["observations"], batch["actor_goals"]], -1))
        log_prob = GaussianActor.log_prob(mean, batch["actions"])
        loss = -log_prob.mean()
        mse = ((mean.detach() - batch["actions"]) ** 2).mean()
        return loss, {"actor/loss": loss.detach(), "actor/mse": mse}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        return self.actor_loss(batch)

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self.actor(torch.cat([observations, goals], -1)).clamp(-1, 1)
