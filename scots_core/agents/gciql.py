"""GCIQL: goal-conditioned implicit Q-learning with a DDPG+BC actor.

    value   L_V = mean |ξ - 1[Q̄ - V < 0]| (Q̄ - V(s, g))²,     Q̄ = min_i Q̄_i(s, a, g)  (target twins)
    critic  L_Q = Σ_i mean (r + γ m V(s', g) - Q_i(s, a, g))²
    actor   L_π = -Q(s, μ, g) / stopgrad(mean |Q|) - α log π(a | s, g),   μ = clip(mean action, -1, 1),
            Q = min_i Q_i over the online twins, which get no gradient from L_π.
Value goals 0.2 current / 0.5 geometric future / 0.3 random; actor goals per dataset type (scots_core/hyperparams.py).
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field

from scots_core.agents.common import (
    AgentConfig,
    GaussianActor,
    GCAgent,
    Info,
    combine,
    ddpg_bc_loss,
    expectile_loss,
    frozen_copy,
    polyak,
)
from scots_core.nets import MLP, EnsembleMLP


class GCIQLConfig(AgentConfig):
    agent: Literal["gciql"] = Field("gciql", description="Agent name")
    alpha: float = Field(0.3, ge=0, description="BC coefficient α (0.003 pointmaze, 0.3 antmaze, 0.01 explore)")
    expectile: float = Field(0.9, gt=0, lt=1, description="Expectile ξ of the value regression")


class GCIQL(GCAgent):
    name = "gciql"

    def __init__(self, obs_dim: int, act_dim: int, cfg: GCIQLConfig):
        super().__init__()
        self.cfg = cfg
        self.value = MLP(2 * obs_dim, cfg.hidden, 1)
        self.critic = EnsembleMLP(2, 2 * obs_dim + act_dim, cfg.hidden, 1)
        self.target_critic = frozen_copy(self.critic)
        self.actor = GaussianActor(2 * obs_dim, cfg.hidden, act_dim)

    def q(
        self, critic: EnsembleMLP, s: torch.Tensor, g: torch.Tensor, a: torch.Tensor, frozen: bool = False
    ) -> torch.Tensor:
        """[2, B] twin Q values (`frozen`: no gradient into the critic's weights)."""
        return critic(torch.cat([s, g, a], -1), frozen=frozen)[..., 0]

    def v(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self.value(torch.cat([s, g], -1))[..., 0]

    def value_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """Expectile regression of V(s, g) on the target twins' min Q̄(s, a, g)."""
        s, a, g = batch["observations"], batch["actions"], batch["value_goals"]
        with torch.no_grad():
            q_target = self.q(self.target_critic, s, g, a).min(0).values
        v = self.v(s, g)
        loss = expectile_loss(q_target - v, q_target - v, self.cfg.expectile).mean()
        return loss, {"value/loss": loss.detach(), "value/v_mean": v.detach().mean()}

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """Both twins regressed on r + γ m V(s', g)."""
        s, a, s2 = batch["observations"], batch["actions"], batch["next_observations"]
        g, r, m = batch["value_goals"], batch["rewards"], batch["masks"]
        with torch.no_grad():
            y = r + self.cfg.discount * m * self.v(s2, g)
        q = self.q(self.critic, s, g, a)
        loss = ((q - y) ** 2).mean(-1).sum()
        return loss, {"critic/loss": loss.detach(), "critic/q_mean": q.detach().mean()}

    def actor_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """DDPG+BC on the online twins' min Q (frozen) at the actor goals."""
        s, a, ga = batch["observations"], batch["actions"], batch["actor_goals"]
        mean = self.actor(torch.cat([s, ga], -1))
        q_pi = self.q(self.critic, s, ga, mean.clamp(-1, 1), frozen=True).min(0).values
        loss, info = ddpg_bc_loss(q_pi, GaussianActor.log_prob(mean, a), self.cfg.alpha)
        return loss, {"actor/loss": loss.detach(), **info}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        return combine(self.value_loss(batch), self.critic_loss(batch), self.actor_loss(batch))

    def update_targets(self) -> None:
        polyak(self.critic, self.target_critic, self.cfg.tau)

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self.actor(torch.cat([observations, goals], -1)).clamp(-1, 1)
