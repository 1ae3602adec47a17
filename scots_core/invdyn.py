"""Stage B: inverse dynamics f(norm s_t, norm s_{t+1}) -> a_t, used to label every augmented transition.

Linear(2o -> h) GELU Dropout Linear(h -> h) GELU Linear(h -> act) Tanh, MSE to the dataset action.
Each step draws `batch_windows` windows of `window` rows and uses all window-1 consecutive pairs;
Adam with cosine annealing to 0 over the run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from scots_core.config import InvDynConfig
from scots_core.datasets import Dataset, Normalizer
from scots_core.device import DeviceLike, module_device, resolve_device, to_numpy, to_tensor
from scots_core.resume import Resume, StageState, data_fingerprint, state_key
from scots_core.training import TrainLog


class InverseDynamics(nn.Module):
    """With `delta_scale` set, the second input is (s' - s) / delta_scale (normalised raw step) instead of
    norm(s'): the same information, but a step is O(1) instead of a 1/30 difference of two O(1) inputs,
    which the MLP otherwise needs ~100x more steps to resolve (measured on pointmaze)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: int = 256,
        dropout: float = 0.1,
        delta_scale: list[float] | None = None,
    ):
        super().__init__()
        self.delta_scale: torch.Tensor | None
        self.register_buffer("delta_scale", None if delta_scale is None else torch.tensor(delta_scale))
        self.net = nn.Sequential(
            nn.Linear(2 * obs_dim, hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, act_dim),
            nn.Tanh(),
        )

    def forward(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """s, s_next: normalised observations [..., obs_dim] -> actions [..., act_dim]."""
        if self.delta_scale is not None:
            s_next = (s_next - s) / self.delta_scale
        return self.net(torch.cat([s, s_next], dim=-1))


@dataclass
class InvDynResult:
    model: InverseDynamics  # eval mode
    history: list[tuple[int, dict[str, float]]]


def train_inverse_dynamics(
    dataset: Dataset,
    normalizer: Normalizer,
    cfg: InvDynConfig,
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    device: DeviceLike = None,
    resume: Resume | None = None,
) -> InvDynResult:
    """Window rows are drawn on the CPU; the normalised dataset, the model and the loss live on `device`.
    `resume`: the loop's state is kept as stage "invdyn" (`scots_core.resume`)."""
    dev = resolve_device(device)
    torch.manual_seed(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x1D]))
    starts = dataset.window_starts(cfg.window)
    if len(starts) == 0:
        raise ValueError(f"no episode has {cfg.window} rows: lower invdyn.window")
    obs = torch.from_numpy(normalizer.normalize(dataset.observations))
    act = torch.from_numpy(dataset.actions)
    delta_scale = None
    if cfg.delta_input:
        rows = np.flatnonzero(~dataset.terminals)
        std = (obs[rows + 1] - obs[rows]).std(0)
        delta_scale = torch.where(std > 0, std, torch.ones_like(std)).tolist()  # from the CPU copy on any device
    model = InverseDynamics(dataset.obs_dim, dataset.act_dim, cfg.hidden, cfg.dropout, delta_scale).to(dev)
    obs, act = obs.to(dev), act.to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1), eta_min=0.0)
    offsets = torch.arange(cfg.window - 1, device=dev)
    log = TrainLog(cfg.log_every, cfg.steps, on_log)
    key = state_key(
        stage="invdyn", cfg=cfg.model_dump(mode="json"), seed=seed, data=data_fingerprint(dataset.observations)
    )
    state = StageState(resume, "invdyn", key, rng, dev, {"model": model, "opt": opt, "sched": sched}, log.rows)
    model.train()
    for step in range(state.restore(), cfg.steps + 1):
        rows = (to_tensor(rng.choice(starts, size=cfg.batch_windows), dev)[:, None] + offsets).reshape(-1)
        pred = model(obs[rows], obs[rows + 1])
        loss = ((pred - act[rows]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if log.due(step):
            log.add(step, {"invdyn/loss": float(loss.detach()), "invdyn/lr": float(sched.get_last_lr()[0])})
        state.after(step, cfg.steps)
    return InvDynResult(model.eval(), log.rows)


@torch.no_grad()
def label_actions(model: InverseDynamics, normalizer: Normalizer, trajectories: np.ndarray) -> np.ndarray:
    """Actions for stitched trajectories [B, L, obs] -> [B, L, act]; the last state is queried as (s_L, s_L)."""
    norm = to_tensor(normalizer.normalize(trajectories), module_device(model))
    nxt = torch.cat([norm[:, 1:], norm[:, -1:]], dim=1)
    return to_numpy(model(norm, nxt))
