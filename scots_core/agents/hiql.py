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

Losses as OGBench names them: `value_loss`, `low_actor_loss`, `high_actor_loss`. Their gradient-free
evaluations run as two batched forwards: the target twins on (s, g) and (s', g) together (in `value_loss`), and
the online value on the four actor-weight pairs together with the representations both actors need
(`_actor_targets`, shared by the two actor losses; φ([s; w]) is the one the value computes for V(s, w)).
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
    combine,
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

    def value_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """IVL expectile loss of both twins against the Polyak targets at (s, g) and (s', g)."""
        s, s2 = batch["observations"], batch["next_observations"]
        g, r, m = batch["value_goals"], batch["rewards"], batch["masks"]
        gamma, b = self.cfg.discount, len(s)
        with torch.no_grad():
            tv_both = self.target_value(torch.cat([s, s2]), torch.cat([g, g]))  # [2, 2B]
            tv, tv_next = tv_both[:, :b], tv_both[:, b:]
            adv = r + gamma * m * tv_next.min(0).values - tv.mean(0)
            q = r + gamma * m * tv_next
        v = self.value(s, g)
        loss = expectile_loss(adv, q - v, self.cfg.expectile).mean(-1).sum()
        return loss, {"value/loss": loss.detach(), "value/v_mean": v.detach().mean()}

    def _actor_targets(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Both actors' advantages and target representations, from one batched gradient-free forward:
        representations of (s', w), (s, w), (t, g), (s, g) for the four values, and of (s, t)."""
        s, s2 = batch["observations"], batch["next_observations"]
        w, ga, t = batch["low_goals"], batch["actor_goals"], batch["high_targets"]
        b = len(s)
        with torch.no_grad():
            states = torch.cat([s2, s, t, s])
            reps = self.value.rep(torch.cat([states, s]), torch.cat([w, w, ga, ga, t]))  # [5B, rep]
            vals = self.value.of_rep(states, reps[: 4 * b]).mean(0)  # [4B]
        return {
            "low_adv": vals[:b] - vals[b : 2 * b],
            "high_adv": vals[2 * b : 3 * b] - vals[3 * b : 4 * b],
            "w_rep": reps[b : 2 * b],
            "t_rep": reps[4 * b :],
        }

    def low_actor_loss(
        self, batch: dict[str, torch.Tensor], targets: dict[str, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, Info]:
        """AWR of the dataset action towards the subgoal w, weight exp(α (V(s', w) - V(s, w)))."""
        tg = self._actor_targets(batch) if targets is None else targets
        s, a = batch["observations"], batch["actions"]
        mean = self.low_actor(torch.cat([s, tg["w_rep"]], -1))
        loss, info = awr_loss(tg["low_adv"], GaussianActor.log_prob(mean, a), self.cfg.alpha)
        return loss, {f"low_actor/{k}": x for k, x in info.items()}

    def high_actor_loss(
        self, batch: dict[str, torch.Tensor], targets: dict[str, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, Info]:
        """AWR of the subgoal target's representation, weight exp(α (V(t, g) - V(s, g)))."""
        tg = self._actor_targets(batch) if targets is None else targets
        s, ga = batch["observations"], batch["actor_goals"]
        mean = self.high_actor(torch.cat([s, ga], -1))
        loss, info = awr_loss(tg["high_adv"], GaussianActor.log_prob(mean, tg["t_rep"]), self.cfg.alpha)
        return loss, {f"high_actor/{k}": x for k, x in info.items()}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        value = self.value_loss(batch)
        targets = self._actor_targets(batch)
        return combine(value, self.low_actor_loss(batch, targets), self.high_actor_loss(batch, targets))

    def update_targets(self) -> None:
        polyak(self.value, self.target_value, self.cfg.tau)

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        z = length_normalize(self.high_actor(torch.cat([observations, goals], -1)))
        return self.low_actor(torch.cat([observations, z], -1)).clamp(-1, 1)
