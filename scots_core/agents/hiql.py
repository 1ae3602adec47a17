"""HIQL: hierarchical implicit Q-learning (a value over a learned goal representation, two AWR actors).

Goal representation z = φ([s; g]): an MLP (LayerNorm) to `rep_dim` dims, rescaled to norm sqrt(rep_dim).
Value: twin V_i(s, g) = MLP_i([s; φ([s; g])]) with Polyak targets, trained by the IVL expectile loss
    q_i = r + γ m V̄_i(s', g),   adv = r + γ m min_i V̄_i(s', g) - mean_i V̄_i(s, g),
    L_V = Σ_i mean |ξ - 1[adv < 0]| (q_i - V_i(s, g))².
Low actor π_l(a | s, φ([s; w])), w = the state `subgoal_steps` ahead (φ detached: no gradient from the
actor into the representation), AWR weight exp(α_l (V(s', w) - V(s, w))) capped at 100.
High actor π_h(z | s, g) predicts the representation of the subgoal target t (`subgoal_steps` ahead, not
past g), AWR weight exp(α_h (V(t, g) - V(s, g))). V in the actor weights = mean of the online twins.
Acting: z = normalised high-actor mean, then the low actor's mean action clipped to [-1, 1].

The gradient-free evaluations of a step run as two batched forwards: the target twins on (s, g) and (s', g)
together, and the online value on the four actor-weight pairs together with the representations both actors
need (φ([s; w]) is the one the value computes for V(s, w)).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from pydantic import Field
from torch import nn

from scots_core.agents.common import (
    AgentConfig,
    GaussianActor,
    GCAgent,
    Info,
    awr_loss,
    expectile_loss,
    frozen_copy,
    polyak,
)
from scots_core.nets import MLP, EnsembleMLP


class HIQLConfig(AgentConfig):
    agent: Literal["hiql"] = Field("hiql", description="Agent name")
    alpha: float = Field(3.0, ge=0, description="AWR temperature of both actors (3 stitch/navigate, 10 explore)")
    expectile: float = Field(0.7, gt=0, lt=1, description="Expectile ξ of the value regression")
    rep_dim: int = Field(10, gt=0, description="Goal representation dims (normalised to norm sqrt(rep_dim))")


def length_normalize(x: torch.Tensor) -> torch.Tensor:
    return x / torch.clamp(x.norm(dim=-1, keepdim=True), min=1e-6) * math.sqrt(x.shape[-1])


class GoalRep(nn.Module):
    def __init__(self, obs_dim: int, hidden: tuple[int, ...], rep_dim: int):
        super().__init__()
        self.mlp = MLP(2 * obs_dim, hidden, rep_dim)

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return length_normalize(self.mlp(torch.cat([s, g], -1)))


class TwinValue(nn.Module):
    """V_i(s, g) = MLP_i([s; φ([s; g])]), i = 1, 2, with its own goal representation φ."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...], rep_dim: int):
        super().__init__()
        self.rep = GoalRep(obs_dim, hidden, rep_dim)
        self.heads = EnsembleMLP(2, obs_dim + rep_dim, hidden, 1)

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self.of_rep(s, self.rep(s, g))  # [2, B]

    def of_rep(self, s: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """[2, B] twin values at states s [B, obs] with goal representations z [B, rep_dim]."""
        return self.heads(torch.cat([s, z], -1))[..., 0]


class HIQL(GCAgent):
    name = "hiql"

    def __init__(self, obs_dim: int, act_dim: int, cfg: HIQLConfig):
        super().__init__()
        self.cfg = cfg
        self.value = TwinValue(obs_dim, cfg.hidden, cfg.rep_dim)
        self.target_value = frozen_copy(self.value)
        self.low_actor = GaussianActor(obs_dim + cfg.rep_dim, cfg.hidden, act_dim)
        self.high_actor = GaussianActor(2 * obs_dim, cfg.hidden, cfg.rep_dim)

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        s, a, s2 = batch["observations"], batch["actions"], batch["next_observations"]
        g, r, m = batch["value_goals"], batch["rewards"], batch["masks"]
        gamma, cfg, b = self.cfg.discount, self.cfg, len(s)
        with torch.no_grad():
            tv_both = self.target_value(torch.cat([s, s2]), torch.cat([g, g]))  # [2, 2B]
            tv, tv_next = tv_both[:, :b], tv_both[:, b:]
            adv = r + gamma * m * tv_next.min(0).values - tv.mean(0)
            q = r + gamma * m * tv_next
        v = self.value(s, g)
        value_loss = expectile_loss(adv, q - v, cfg.expectile).mean(-1).sum()

        w, ga, t = batch["low_goals"], batch["actor_goals"], batch["high_targets"]
        with torch.no_grad():
            # representations of (s', w), (s, w), (t, ga), (s, ga) for the four values, and of (s, t)
            states = torch.cat([s2, s, t, s])
            reps = self.value.rep(torch.cat([states, s]), torch.cat([w, w, ga, ga, t]))  # [5B, rep]
            vals = self.value.of_rep(states, reps[: 4 * b]).mean(0)  # [4B]
            low_adv = vals[:b] - vals[b : 2 * b]
            high_adv = vals[2 * b : 3 * b] - vals[3 * b : 4 * b]
            w_rep, t_rep = reps[b : 2 * b], reps[4 * b :]
        low_mean = self.low_actor(torch.cat([s, w_rep], -1))
        low_loss, low_info = awr_loss(low_adv, GaussianActor.log_prob(low_mean, a), cfg.alpha)
        high_mean = self.high_actor(torch.cat([s, ga], -1))
        high_loss, high_info = awr_loss(high_adv, GaussianActor.log_prob(high_mean, t_rep), cfg.alpha)

        info = {
            "value/loss": value_loss.detach(),
            "value/v_mean": v.detach().mean(),
            **{f"low_actor/{k}": x for k, x in low_info.items()},
            **{f"high_actor/{k}": x for k, x in high_info.items()},
        }
        return value_loss + low_loss + high_loss, info

    def update_targets(self) -> None:
        polyak(self.value, self.target_value, self.cfg.tau)

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        z = length_normalize(self.high_actor(torch.cat([observations, goals], -1)))
        return self.low_actor(torch.cat([observations, z], -1)).clamp(-1, 1)
