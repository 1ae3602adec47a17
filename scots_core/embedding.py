"""Stage A: temporal-distance embedding φ (HILP parameterisation, trained with the IVL expectile loss).

V(s, g) = -||φ(s) - φ(g)||, so ||φ(s) - φ(g)|| approximates the number of steps from s to g under the
reward -1 per step (0 at the goal). Two ensemble members, each with a Polyak target copy:
    q_i   = r + γ m V̄_i(s', g)                          (each member's own target)
    adv   = r + γ m min_i V̄_i(s', g) - mean_i V̄_i(s, g) (only for the expectile weight)
    loss  = Σ_i mean(|ξ - 1[adv < 0]| (q_i - V_i(s, g))²)
r = 0 and m = 0 when the goal index equals the state index, else r = -1 and m = 1. Goals: with p_trajgoal a
future state of the same trajectory at a geometric offset (success prob 1-γ, clipped to the trajectory's
end), with p_randomgoal a uniformly random dataset state. Downstream uses member 0 only, on raw observations.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from scots_core.config import EmbedConfig
from scots_core.datasets import Dataset
from scots_core.device import DeviceLike, module_device, resolve_device, to_numpy, to_tensor
from scots_core.nets import MLP, EnsembleMLP, polyak_, retain_freed_memory
from scots_core.resume import Resume, StageState, data_fingerprint, state_key
from scots_core.training import TrainLog


@dataclass
class GoalSampler:
    """Goal-conditioned batches over the regular (transition) view of a dataset."""

    observations: np.ndarray  # [T, obs_dim], states s_i with a successor
    next_observations: np.ndarray  # [T, obs_dim]
    final_index: np.ndarray  # [T], index of the last transition of i's trajectory

    @classmethod
    def from_dataset(cls, dataset: Dataset) -> GoalSampler:
        view = dataset.regular_view()
        ends = np.flatnonzero(view["terminals"] > 0)
        traj = np.searchsorted(ends, np.arange(len(view["terminals"])))
        return cls(view["observations"], view["next_observations"], ends[traj])

    def sample(
        self, rng: np.random.Generator, batch: int, discount: float, p_traj: float, p_random: float
    ) -> dict[str, np.ndarray]:
        n = len(self.observations)
        idx = rng.integers(n, size=batch)
        # geometric offset k >= 1 with success prob 1 - γ, as ceil(log(1-u) / log γ)
        u = rng.random(batch)
        k = np.maximum(np.ceil(np.log1p(-u) / np.log(discount)), 1).astype(np.int64)
        future = np.minimum(idx + k, self.final_index[idx])
        random = rng.integers(n, size=batch)
        pick = rng.random(batch)
        goal = np.where(pick < p_traj, future, np.where(pick < p_traj + p_random, random, idx))
        success = (goal == idx).astype(np.float32)
        return {
            "observations": self.observations[idx],
            "next_observations": self.next_observations[idx],
            "goals": self.observations[goal],
            "rewards": success - 1.0,
            "masks": 1.0 - success,
        }


def value(phi_s: torch.Tensor, phi_g: torch.Tensor) -> torch.Tensor:
    """V = -||φ(s) - φ(g)||, with the squared norm floored at 1e-6 (gradient-safe at s = g)."""
    return -torch.sqrt(torch.clamp(((phi_s - phi_g) ** 2).sum(-1), min=1e-6))


def expectile_weight(adv: torch.Tensor, expectile: float) -> torch.Tensor:
    return torch.where(adv >= 0, torch.full_like(adv, expectile), torch.full_like(adv, 1 - expectile))


def ivl_loss(
    online: EnsembleMLP, target: EnsembleMLP, batch: dict[str, torch.Tensor], cfg: EmbedConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """The two-member IVL loss of the module docstring; returns (loss, info)."""
    s, s2, g = batch["observations"], batch["next_observations"], batch["goals"]
    b = len(s)
    with torch.no_grad():
        tphi = target(torch.cat([s, s2, g]))  # [2, 3B, latent]
        tv = value(tphi[:, :b], tphi[:, 2 * b :])  # V̄_i(s, g), [2, B]
        tv_next = value(tphi[:, b : 2 * b], tphi[:, 2 * b :])  # V̄_i(s', g)
        r, m = batch["rewards"], batch["masks"]
        adv = r + cfg.discount * m * tv_next.min(0).values - tv.mean(0)
        q = r + cfg.discount * m * tv_next  # [2, B]
    phi = online(torch.cat([s, g]))
    v = value(phi[:, :b], phi[:, b:])  # [2, B]
    w = expectile_weight(adv, cfg.expectile)
    loss = (w * (q - v) ** 2).mean(-1).sum()
    v = v.detach()
    info = {
        "embed/loss": float(loss.detach()),
        "embed/v_mean": float(v.mean()),
        "embed/v_max": float(v.max()),
        "embed/v_min": float(v.min()),
        "embed/adv_mean": float(adv.mean()),
        "embed/adv_positive": float((adv >= 0).float().mean()),
    }
    return loss, info


@dataclass
class EmbeddingResult:
    encoder: MLP  # φ = member 0, in eval mode
    history: list[tuple[int, dict[str, float]]]  # (step, info) every log_every steps


def train_embedding(
    dataset: Dataset,
    cfg: EmbedConfig,
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    device: DeviceLike = None,
    bf16: bool = False,
    resume: Resume | None = None,
) -> EmbeddingResult:
    """Batches are drawn on the CPU and moved to `device` (`scots_core.device`); the encoder stays there.
    Fused Adam and one foreach Polyak update per step (the per-parameter updates, to float rounding).
    `bf16`: the hidden-layer matmuls under bfloat16 autocast (φ's output layer and the loss stay float32).
    `resume`: the loop's state is kept as stage "embed" (`scots_core.resume`)."""
    dev = resolve_device(device)
    retain_freed_memory()
    torch.manual_seed(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE3B]))
    sampler = GoalSampler.from_dataset(dataset)
    online = EnsembleMLP(2, dataset.obs_dim, cfg.hidden, cfg.latent_dim).to(dev)  # initialised on the CPU
    target = copy.deepcopy(online).requires_grad_(False)
    opt = torch.optim.Adam(online.parameters(), lr=cfg.lr, fused=True)
    log = TrainLog(cfg.log_every, cfg.steps, on_log)
    key = state_key(
        stage="embed",
        cfg=cfg.model_dump(mode="json"),
        seed=seed,
        bf16=bf16,
        data=data_fingerprint(sampler.observations),
    )
    parts = {"online": online, "target": target, "opt": opt}
    state = StageState(resume, "embed", key, rng, dev, parts, log.rows)
    for step in range(state.restore(), cfg.steps + 1):
        np_batch = sampler.sample(rng, cfg.batch_size, cfg.discount, cfg.p_trajgoal, cfg.p_randomgoal)
        batch = {k: to_tensor(v, dev) for k, v in np_batch.items()}
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            loss, info = ivl_loss(online, target, batch, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        polyak_(online.parameters(), target.parameters(), cfg.tau)
        if log.due(step):
            log.add(step, info)
        state.after(step, cfg.steps)
    return EmbeddingResult(online.member(0).eval(), log.rows)


@torch.no_grad()
def embed(encoder: MLP, observations: np.ndarray, batch: int = 65536) -> np.ndarray:
    """φ of raw observations, [N, latent] float32 (member 0, eval mode, batched on the encoder's device)."""
    dev = module_device(encoder)
    out = [
        to_numpy(encoder(to_tensor(np.ascontiguousarray(observations[i : i + batch], dtype=np.float32), dev)))
        for i in range(0, len(observations), batch)
    ]
    return np.concatenate(out) if out else np.zeros((0, encoder.net[-1].out_features), np.float32)
