"""What every goal-conditioned agent shares: the config fields, goal sampling, the Gaussian actor, the loop.

Goal sampling follows OGBench's GCDataset over the regular (transition) view of a dataset. For state i of a
trajectory whose last transition is f(i), a goal is
    the current state i                     with p_cur,
    a future state of the same trajectory   with p_traj (geometric offset k >= 1, success prob 1 - γ,
                                            clipped to f(i); or uniform over i+1 .. f(i)),
    a uniformly random dataset state        with p_random.
Rewards are 0 when the goal index equals i (success) else -1; masks are 1 - success. Value/critic goals and
actor goals are drawn independently, each with its own probabilities.

Training step (`train_agent`): one vectorised batch draw, the agent's losses as tensors (no host sync; floats
only on logged steps), fused Adam (one kernel over all parameters), one foreach Polyak update; freed
activations stay in the heap (`scots_core.nets.retain_freed_memory`). `bf16` runs the hidden-layer matmuls
under bfloat16 autocast (AMX / AVX512-BF16 CPUs, GPUs) with float32 outputs and float32 optimiser state;
`threads` pins torch's intra-op threads (1 per training when trainings share cores).
"""

from __future__ import annotations

import copy
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from scots_core.datasets import Dataset
from scots_core.device import DeviceLike, native_bf16, resolve_device, to_tensor
from scots_core.nets import MLP, polyak_, retain_freed_memory
from scots_core.resume import Resume, StageState, data_fingerprint, state_key
from scots_core.training import TrainLog


class AgentConfig(BaseModel):
    """Fields common to every GCRL agent (OGBench's defaults; subclasses set the per-agent ones)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    agent: str = Field(description="Agent name (gcbc, gciql, hiql, crl, qrl, hd)")
    steps: int = Field(1_000_000, ge=0, description="Gradient steps")
    batch_size: int = Field(1024, gt=0, description="Transitions per step")
    lr: float = Field(3e-4, gt=0, description="Adam learning rate")
    hidden: tuple[int, ...] = Field((512, 512, 512), description="Hidden widths of every MLP (GELU)")
    discount: float = Field(0.99, gt=0, lt=1, description="γ (0.995 for giant mazes)")
    tau: float = Field(0.005, gt=0, le=1, description="Polyak rate of target networks, per step")
    alpha: float = Field(0.0, ge=0, description="Actor weight: BC coefficient (DDPG+BC) or AWR temperature")
    value_p_cur: float = Field(0.2, ge=0, le=1, description="Value goals: probability of the current state")
    value_p_traj: float = Field(0.5, ge=0, le=1, description="Value goals: probability of a future state")
    value_p_random: float = Field(0.3, ge=0, le=1, description="Value goals: probability of a random state")
    value_geom: bool = Field(True, description="Value future goals: geometric (True) or uniform offset")
    actor_p_cur: float = Field(0.0, ge=0, le=1, description="Actor goals: probability of the current state")
    actor_p_traj: float = Field(1.0, ge=0, le=1, description="Actor goals: probability of a future state")
    actor_p_random: float = Field(0.0, ge=0, le=1, description="Actor goals: probability of a random state")
    actor_geom: bool = Field(False, description="Actor future goals: geometric (True) or uniform offset")
    subgoal_steps: int = Field(25, gt=0, description="Steps to the subgoal state (HIQL's low-level goal)")
    log_every: int = Field(1000, gt=0, description="Steps between logged metric rows")
    threads: int = Field(2, gt=0, description="torch threads while training")
    bf16: bool = Field(False, description="bfloat16 autocast for the hidden-layer matmuls while training")


@dataclass
class GoalSampler:
    """Batches of (s, a, s', goals) over the regular view of one or more datasets (concatenated)."""

    observations: np.ndarray  # [T, obs_dim]
    actions: np.ndarray  # [T, act_dim]
    next_observations: np.ndarray  # [T, obs_dim]
    final_index: np.ndarray  # [T] index of the last transition of i's trajectory

    @classmethod
    def from_dataset(cls, dataset: Dataset) -> GoalSampler:
        view = dataset.regular_view()
        ends = np.flatnonzero(view["terminals"] > 0)
        traj = np.searchsorted(ends, np.arange(len(view["terminals"])))
        obs = np.ascontiguousarray(view["observations"], np.float32)
        return cls(obs, np.asarray(view["actions"], np.float32), view["next_observations"], ends[traj])

    def __len__(self) -> int:
        return len(self.observations)

    def goals(
        self,
        rng: np.random.Generator,
        idx: np.ndarray,
        p_cur: float,
        p_traj: float,
        p_random: float,
        geom: bool,
        discount: float,
    ) -> np.ndarray:
        """Goal indices [B] for states `idx` [B] with the mixture of the module docstring."""
        b, final = len(idx), self.final_index[idx]
        if geom:
            u = rng.random(b)
            k = np.maximum(np.ceil(np.log1p(-u) / np.log(discount)), 1).astype(np.int64)
            future = np.minimum(idx + k, final)
        else:
            future = np.minimum(idx + 1 + np.floor(rng.random(b) * (final - idx)).astype(np.int64), final)
        random = rng.integers(len(self), size=b)
        pick = rng.random(b) * (p_cur + p_traj + p_random)
        return np.where(pick < p_cur, idx, np.where(pick < p_cur + p_traj, future, random))

    def sample(self, rng: np.random.Generator, cfg: AgentConfig) -> dict[str, np.ndarray]:
        """One training batch with value goals, actor goals and HIQL's subgoal targets."""
        b = cfg.batch_size
        idx = rng.integers(len(self), size=b)
        vg = self.goals(rng, idx, cfg.value_p_cur, cfg.value_p_traj, cfg.value_p_random, cfg.value_geom, cfg.discount)
        ag = self.goals(rng, idx, cfg.actor_p_cur, cfg.actor_p_traj, cfg.actor_p_random, cfg.actor_geom, cfg.discount)
        final = self.final_index[idx]
        low = np.minimum(idx + cfg.subgoal_steps, final)
        # the high-level target: `subgoal_steps` ahead, but not past a same-trajectory goal
        same_traj = (ag >= idx) & (ag <= final)
        high = np.where(same_traj, np.minimum(idx + cfg.subgoal_steps, ag), low)
        success = (vg == idx).astype(np.float32)
        return {
            "observations": self.observations[idx],
            "actions": self.actions[idx],
            "next_observations": self.next_observations[idx],
            "value_goals": self.observations[vg],
            "rewards": success - 1.0,
            "masks": 1.0 - success,
            "actor_goals": self.observations[ag],
            "low_goals": self.observations[low],
            "high_targets": self.observations[high],
        }


class GaussianActor(nn.Module):
    """π(a | x) = N(μ(x), std² I) with a constant std (1 during training): an MLP without LayerNorm whose
    output layer starts 10x smaller than Xavier (OGBench's final_fc_init_scale 0.01 on the variance)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int):
        super().__init__()
        self.mean = MLP(in_dim, hidden, out_dim, layer_norm=False)
        last = self.mean.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.xavier_uniform_(last.weight, gain=0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mean(x)

    @staticmethod
    def log_prob(mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log N(actions; mean, I), summed over action dims: [B]."""
        d = mean.shape[-1]
        return -0.5 * ((actions - mean) ** 2).sum(-1) - 0.5 * d * float(np.log(2 * np.pi))


def polyak(online: nn.Module, target: nn.Module, tau: float) -> None:
    """Target parameters <- lerp(target, online, tau), in one foreach call."""
    polyak_(online.parameters(), target.parameters(), tau)


def frozen_copy(module: nn.Module) -> nn.Module:
    return copy.deepcopy(module).requires_grad_(False)


Info = dict[str, torch.Tensor]  # detached scalar tensors, turned into floats only when logged


def ddpg_bc_loss(q: torch.Tensor, log_prob: torch.Tensor, alpha: float) -> tuple[torch.Tensor, Info]:
    """-Q(s, μ, g) / stopgrad(mean |Q|) - α log π(a | s, g), both means over the batch."""
    q_loss = -q.mean() / (q.abs().mean().detach() + 1e-6)
    bc_loss = -(alpha * log_prob).mean()
    return q_loss + bc_loss, {"actor/q_loss": q_loss.detach(), "actor/bc_loss": bc_loss.detach()}


def awr_loss(adv: torch.Tensor, log_prob: torch.Tensor, alpha: float) -> tuple[torch.Tensor, Info]:
    """-mean(min(exp(α · adv), 100) · log π): advantage-weighted regression."""
    w = torch.clamp(torch.exp(alpha * adv.detach()), max=100.0)
    loss = -(w * log_prob).mean()
    return loss, {"adv": adv.mean().detach(), "weight": w.mean().detach(), "loss": loss.detach()}


def combine(*parts: tuple[torch.Tensor, Info]) -> tuple[torch.Tensor, Info]:
    """The training loss of an agent: the sum of its named losses (left to right) and their infos, merged."""
    total, info = parts[0][0], dict(parts[0][1])
    for loss, part in parts[1:]:
        total = total + loss
        info.update(part)
    return total, info


def as_floats(info: Mapping[str, torch.Tensor | float]) -> dict[str, float]:
    return {k: float(v) for k, v in info.items()}


def expectile_loss(adv: torch.Tensor, diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """|ξ - 1[adv < 0]| · diff², elementwise."""
    w = torch.where(adv >= 0, torch.full_like(adv, expectile), torch.full_like(adv, 1 - expectile))
    return w * diff**2


class GCAgent(nn.Module):
    """A goal-conditioned agent: `loss(batch)` for training, `act(obs, goals)` for deterministic actions."""

    name: ClassVar[str]
    cfg: Any

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Info]:
        """(total loss, named detached scalars): what the training loop runs, with no host synchronisation.

        Each agent names its losses as OGBench does (`value_loss`, `critic_loss`, `actor_loss`, ...), each
        `(batch) -> (loss, info)`; `losses` is their sum (`combine`), sharing the forwards they have in common."""
        raise NotImplementedError

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """`losses` with the named scalars as floats."""
        total, info = self.losses(batch)
        return total, as_floats(info)

    def update_targets(self) -> None:
        """Polyak-average target networks (after every optimiser step); no-op for agents without any."""

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


@dataclass
class TrainResult:
    agent: GCAgent
    history: list[tuple[int, dict[str, float]]]
    seconds: float


def train_agent(
    agent: GCAgent,
    sampler: GoalSampler,
    cfg: AgentConfig,
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    device: DeviceLike = None,
    resume: Resume | None = None,
    stage: str = "agent",
    snapshot_steps: Sequence[int] = (),
    on_snapshot: Callable[[int, GCAgent, list[tuple[int, dict[str, float]]]], None] | None = None,
) -> TrainResult:
    """Adam over all the agent's parameters on the sum of its losses, then the target update, every step.

    The agent is moved to `device` (`scots_core.device`) and stays there; batches are drawn on the CPU.
    Adam is the fused implementation (the same update as the per-parameter loop, to float rounding).
    `resume` keeps the loop's state as `stage` (`scots_core.resume`): a killed training restarted with it ends
    with the same weights. At each step of `snapshot_steps`, `on_snapshot(step, agent, rows)` sees the agent and
    the logged rows as they stand then (no schedule depends on `cfg.steps`: it is the agent a training of that
    many steps ends with)."""
    dev = resolve_device(device)
    if cfg.bf16 and dev.type == "cpu" and not native_bf16(dev):
        warnings.warn(
            "bf16=true on a CPU without AVX512-BF16 or AMX: bfloat16 matmuls are emulated and slower than float32;"
            " set bf16=false for this machine",
            RuntimeWarning,
            stacklevel=2,
        )
    torch.set_num_threads(cfg.threads)
    retain_freed_memory()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA6E]))
    agent.to(dev)
    opt = torch.optim.Adam([p for p in agent.parameters() if p.requires_grad], lr=cfg.lr, fused=True)
    log = TrainLog(cfg.log_every, cfg.steps, on_log)
    snapshot_at = {int(s) for s in snapshot_steps}
    if bad := sorted(s for s in snapshot_at if not 1 <= s <= cfg.steps):
        raise ValueError(f"{stage}: snapshot steps {bad} lie outside 1..{cfg.steps}")
    key = state_key(
        stage=stage, cfg=cfg.model_dump(mode="json"), seed=seed, data=data_fingerprint(sampler.observations)
    )
    state = StageState(resume, stage, key, rng, dev, {"agent": agent, "opt": opt}, log.rows)
    agent.train()
    t0 = time.perf_counter()
    first = state.restore()
    for step in range(first, cfg.steps + 1):
        batch = {k: to_tensor(v, dev) for k, v in sampler.sample(rng, cfg).items()}
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            loss, info = agent.losses(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        agent.update_targets()
        if log.due(step):
            log.add(step, {**as_floats(info), "train/steps_per_s": (step - first + 1) / (time.perf_counter() - t0)})
        if on_snapshot is not None and step in snapshot_at:
            agent.eval()
            on_snapshot(step, agent, list(log.rows))
            agent.train()
        state.after(step, cfg.steps)
    agent.eval()
    return TrainResult(agent, log.rows, time.perf_counter() - t0)
