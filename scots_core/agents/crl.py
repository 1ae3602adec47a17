"""CRL: contrastive RL, a bilinear critic trained by binary NCE, and a DDPG+BC actor on its logit.

Critic: twin encoders φ_i(s, a), ψ_i(g) to `latent_dim`; logits_i[j, k] = φ_i(s_j, a_j)·ψ_i(g_k) / sqrt(latent_dim)
over a batch whose goal k = j is a future state of transition j (positives on the diagonal) and the other
goals of the batch are negatives:
    L_C = mean over i, j, k of BCE(logits_i[j, k], 1[j = k]).
Actor (the older CRL that SCoTS uses, actor_log_q): maximise log Q = min_i logit_i(s, μ, g) with
    L_π = -log Q / stopgrad(mean |log Q|) - α log π(a | s, g);  the critic gets no gradient from L_π.
Value goals: 100 % geometric future; actor goals per dataset type.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import Field

from scots_core.agents.common import AgentConfig, GaussianActor, GCAgent, Info, combine, ddpg_bc_loss
from scots_core.nets import EnsembleMLP


class CRLConfig(AgentConfig):
    agent: Literal["crl"] = Field("crl", description="Agent name")
    alpha: float = Field(0.1, ge=0, description="BC coefficient α (0.03 pointmaze, 0.1 antmaze stitch, 0.003 explore)")
    latent_dim: int = Field(512, gt=0, description="Dimension of φ(s, a) and ψ(g)")
    value_p_cur: float = Field(0.0, ge=0, le=1, description="Value goals: probability of the current state")
    value_p_traj: float = Field(1.0, ge=0, le=1, description="Value goals: probability of a future state")
    value_p_random: float = Field(0.0, ge=0, le=1, description="Value goals: probability of a random state")


class CRL(GCAgent):
    name = "crl"

    def __init__(self, obs_dim: int, act_dim: int, cfg: CRLConfig):
        super().__init__()
        self.cfg = cfg
        self.sa_encoder = EnsembleMLP(2, obs_dim + act_dim, cfg.hidden, cfg.latent_dim)
        self.g_encoder = EnsembleMLP(2, obs_dim, cfg.hidden, cfg.latent_dim)
        self.actor = GaussianActor(2 * obs_dim, cfg.hidden, act_dim)

    def logits(self, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """[2, B, B] pairwise logits of every (s_j, a_j) against every goal g_k."""
        phi = self.sa_encoder(torch.cat([s, a], -1))
        psi = self.g_encoder(g)
        return phi @ psi.transpose(1, 2) / math.sqrt(self.cfg.latent_dim)

    def log_q(self, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """[2, B] matched logits φ_i(s_j, a_j)·ψ_i(g_j) / sqrt(d) (`frozen`: no gradient into the encoders)."""
        phi = self.sa_encoder(torch.cat([s, a], -1), frozen=frozen)
        psi = self.g_encoder(g, frozen=frozen)
        return (phi * psi).sum(-1) / math.sqrt(self.cfg.latent_dim)

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """Binary NCE over the batch's pairwise logits, positives on the diagonal, for both twins."""
        s, a, g = batch["observations"], batch["actions"], batch["value_goals"]
        b = len(s)
        logits = self.logits(s, a, g)
        eye = torch.eye(b, device=s.device, dtype=logits.dtype).expand_as(logits)
        loss = F.binary_cross_entropy_with_logits(logits, eye)
        with torch.no_grad():
            detached = logits.detach()
            diag = torch.diagonal(detached, dim1=1, dim2=2)
            correct = (detached.argmax(-1) == torch.arange(b, device=s.device)).float().mean()
            logits_neg = (detached.sum((1, 2)) - diag.sum(-1)).mean() / (b**2 - b)
        info = {
            "critic/loss": loss.detach(),
            "critic/logits_pos": diag.mean(),
            "critic/logits_neg": logits_neg,
            "critic/accuracy": correct,
        }
        return loss, info

    def actor_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """DDPG+BC on log Q = min_i logit_i(s, μ, g) with the encoders frozen."""
        s, a, ga = batch["observations"], batch["actions"], batch["actor_goals"]
        mean = self.actor(torch.cat([s, ga], -1))
        q_pi = self.log_q(s, mean.clamp(-1, 1), ga, frozen=True).min(0).values
        loss, info = ddpg_bc_loss(q_pi, GaussianActor.log_prob(mean, a), self.cfg.alpha)
        return loss, {"actor/loss": loss.detach(), **info}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        return combine(self.critic_loss(batch), self.actor_loss(batch))

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self.actor(torch.cat([observations, goals], -1)).clamp(-1, 1)
