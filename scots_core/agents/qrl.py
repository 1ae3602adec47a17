"""QRL: quasimetric RL. An IQE quasimetric d(φ(s), φ(g)) is pushed apart on random pairs while one-step
transitions are held to distance <= 1 by a Lagrange multiplier; a latent dynamics model gives the actor Q.

IQE: a latent of `latent_dim` = K·m is split into K components of m coordinates; component k's distance
is the total length of the union of the intervals [x_i, max(x_i, y_i)], i = 1..m, and the components are
combined as w·max_k + (1 - w)·mean_k with a learned w in (0, 1). d(x, x) = 0 and d obeys the triangle
inequality but need not be symmetric.
    L_d   = mean 100·softplus(5 - d(φ(s), φ(g))/100)          (g random: push apart, saturating)
    c     = mean relu(d(φ(s), φ(s')) - 1)² - ε²               (one step costs at most 1)
    L_λ   = stopgrad(λ)·c - λ·stopgrad(c),  λ = softplus(λ_raw)  (dual ascent on λ)
    L_T   = mean d(ẑ', z') + d(z', ẑ'),  ẑ' = z + T([z; a]), z = stopgrad φ(s), z' = stopgrad φ(s')
    L_π   = -Q / stopgrad(mean |Q|) - α log π(a | s, g),  Q = -d(z + T([z; μ]), φ(g)), φ and T frozen.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from scots_core.agents.common import AgentConfig, GaussianActor, GCAgent, Info, combine, ddpg_bc_loss
from scots_core.nets import MLP

Latents = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # φ(s), φ(s'), φ(g)


class QRLConfig(AgentConfig):
    agent: Literal["qrl"] = Field("qrl", description="Agent name")
    alpha: float = Field(0.003, ge=0, description="BC coefficient α (0.0003 pointmaze, 0.003 antmaze, 0.001 explore)")
    latent_dim: int = Field(512, gt=0, description="IQE latent size K·m")
    components: int = Field(8, gt=0, description="IQE components K")
    eps: float = Field(0.05, gt=0, description="Allowed root-mean-square excess of the one-step distance")
    value_p_cur: float = Field(0.0, ge=0, le=1, description="Value goals: probability of the current state")
    value_p_traj: float = Field(0.0, ge=0, le=1, description="Value goals: probability of a future state")
    value_p_random: float = Field(1.0, ge=0, le=1, description="Value goals: probability of a random state")


def interval_union_length(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Total length of the union of [x_i, max(x_i, y_i)] over the last dim: [..., m] -> [...].

    y may carry extra leading dims ([N, ..., m] -> [N, ...]): N right-hand sides share one sort of x."""
    lo, order = torch.sort(x, dim=-1)
    lo, order = lo.expand(y.shape), order.expand(y.shape)
    hi = torch.gather(torch.maximum(x, y), -1, order)
    reach = torch.cummax(hi, dim=-1).values  # furthest right end among intervals starting before i
    prev = torch.cat([torch.full_like(reach[..., :1], -math.inf), reach[..., :-1]], -1)
    return F.relu(hi - torch.maximum(lo, prev)).sum(-1)


class IQE(nn.Module):
    def __init__(self, latent_dim: int, components: int):
        super().__init__()
        if latent_dim % components:
            raise ValueError(f"qrl.latent_dim ({latent_dim}) must be a multiple of qrl.components ({components})")
        self.k = components
        self.raw_weight = nn.Parameter(torch.tensor(0.0))

    def components_of(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        m = x.shape[-1] // self.k
        xs, ys = x.reshape(*x.shape[:-1], self.k, m), y.reshape(*y.shape[:-1], self.k, m)
        return interval_union_length(xs, ys)  # [..., K]

    def forward(self, x: torch.Tensor, y: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """d(x, y) [...] for latents [..., latent_dim] (`frozen`: no gradient into the mixing weight)."""
        d = self.components_of(x, y)
        raw = self.raw_weight.detach() if frozen else self.raw_weight
        w = torch.sigmoid(raw)
        return w * d.max(-1).values + (1 - w) * d.mean(-1)


class QRL(GCAgent):
    name = "qrl"

    def __init__(self, obs_dim: int, act_dim: int, cfg: QRLConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = MLP(obs_dim, cfg.hidden, cfg.latent_dim)
        self.metric = IQE(cfg.latent_dim, cfg.components)
        self.dynamics = MLP(cfg.latent_dim + act_dim, cfg.hidden, cfg.latent_dim)
        self.raw_lam = nn.Parameter(torch.tensor(0.0))
        self.actor = GaussianActor(2 * obs_dim, cfg.hidden, act_dim)

    def next_latent(self, z: torch.Tensor, a: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        return z + self.dynamics(torch.cat([z, a], -1), frozen=frozen)

    def _latents(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """φ(s), φ(s'), φ(g) from one batched encoder forward."""
        s, s2, g = batch["observations"], batch["next_observations"], batch["value_goals"]
        b = len(s)
        z_all = self.encoder(torch.cat([s, s2, g]))
        return z_all[:b], z_all[b : 2 * b], z_all[2 * b :]

    def value_loss(self, batch: dict[str, torch.Tensor], latents: Latents | None = None) -> tuple[torch.Tensor, Info]:
        """L_d + L_λ: random pairs pushed apart, one-step distances held to <= 1 by the multiplier."""
        z, z2, zg = self._latents(batch) if latents is None else latents
        d_neg, d_pos = self.metric(z, torch.stack([zg, z2]))  # one sort of z for both
        dist_loss = (100.0 * F.softplus(5.0 - d_neg / 100.0)).mean()
        c = (F.relu(d_pos - 1.0) ** 2).mean() - self.cfg.eps**2
        lam = F.softplus(self.raw_lam)
        lam_loss = lam.detach() * c - lam * c.detach()
        info = {
            "value/dist_loss": dist_loss.detach(),
            "value/d_neg": d_neg.detach().mean(),
            "value/d_pos": d_pos.detach().mean(),
            "value/constraint": c.detach(),
            "value/lambda": lam.detach(),
        }
        return dist_loss + lam_loss, info

    def dynamics_loss(
        self, batch: dict[str, torch.Tensor], latents: Latents | None = None
    ) -> tuple[torch.Tensor, Info]:
        """L_T: the latent model's next latent against φ(s') both ways, φ and the metric's weight constant."""
        z, z2, _ = self._latents(batch) if latents is None else latents
        zd, z2d = z.detach(), z2.detach()
        pred = self.next_latent(zd, batch["actions"])
        loss = (self.metric(pred, z2d, frozen=True) + self.metric(z2d, pred, frozen=True)).mean()
        return loss, {"dynamics/loss": loss.detach()}

    def actor_loss(self, batch: dict[str, torch.Tensor], latents: Latents | None = None) -> tuple[torch.Tensor, Info]:
        """DDPG+BC on Q = -d(z + T([z; μ]), φ(g)), with φ, T and the metric frozen."""
        z, _, _ = self._latents(batch) if latents is None else latents
        s, a, ga = batch["observations"], batch["actions"], batch["actor_goals"]
        mean = self.actor(torch.cat([s, ga], -1))
        with torch.no_grad():
            zga = self.encoder(ga)
        q_pi = -self.metric(self.next_latent(z.detach(), mean.clamp(-1, 1), frozen=True), zga, frozen=True)
        loss, info = ddpg_bc_loss(q_pi, GaussianActor.log_prob(mean, a), self.cfg.alpha)
        return loss, {"actor/loss": loss.detach(), **info}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        latents = self._latents(batch)
        return combine(
            self.value_loss(batch, latents), self.dynamics_loss(batch, latents), self.actor_loss(batch, latents)
        )

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self.actor(torch.cat([observations, goals], -1)).clamp(-1, 1)
