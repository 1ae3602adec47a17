"""Training an agent (or HD's three parts) on one or more datasets; the result is a `Trained`."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from scots_core.agents.common import GCAgent, GoalSampler, train_agent
from scots_core.agents.hd import HDConfig, HDPlanner, train_hd_diffusers
from scots_core.agents.policy import AgentPolicy, Policy
from scots_core.agents.registry import AnyAgentConfig, build_agent
from scots_core.datasets import Dataset, concat
from scots_core.device import DeviceLike, resolve_device
from scots_core.resume import Resume


@dataclass
class Trained:
    """A trained agent (or HD's three parts) with its resolved config and training history."""

    cfg: AnyAgentConfig
    dims: tuple[int, int]
    agent: GCAgent | None = None
    hd: tuple[Any, Any, GCAgent] | None = None  # (high StitcherModel, low StitcherModel, controller)
    history: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    seconds: float = 0.0

    def policy(self) -> Policy:
        if self.hd is not None:
            assert isinstance(self.cfg, HDConfig)
            return HDPlanner(*self.hd, self.cfg)
        assert self.agent is not None
        return AgentPolicy(self.agent)


def train(
    cfg: AnyAgentConfig,
    datasets: Sequence[Dataset],
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    controller: GCAgent | None = None,
    device: DeviceLike = None,
    resume: Resume | None = None,
    snapshot_steps: Sequence[int] = (),
    on_snapshot: Callable[[int, GCAgent, list[tuple[int, dict[str, float]]]], None] | None = None,
) -> Trained:
    """Train on the concatenation of `datasets` (e.g. original + augmented: OGBench's aug_only = False), on
    `device` (`scots_core.device`; a given HD controller is moved there). `resume` keeps every loop's state
    (`scots_core.resume`: stages "agent"; HD's "hd_high", "hd_low", "controller"); `snapshot_steps` and
    `on_snapshot` are `train_agent`'s (GCRL agents only)."""
    dev = resolve_device(device)
    data = concat(list(datasets)) if len(datasets) > 1 else datasets[0]
    dims = (data.obs_dim, data.act_dim)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    if isinstance(cfg, HDConfig):
        history: list[tuple[int, dict[str, float]]] = []

        def log(step: int, info: dict[str, float]) -> None:
            history.append((step, info))
            if on_log is not None:
                on_log(step, info)

        if snapshot_steps:
            raise ValueError("snapshot steps apply to GCRL agents, not to HD")
        high, low, cfg = train_hd_diffusers(data, cfg, seed, log, dev, resume)
        if controller is None:
            agent = build_agent(cfg.controller, *dims)
            sampler = GoalSampler.from_dataset(data)
            res = train_agent(agent, sampler, cfg.controller, seed + 2, device=dev, resume=resume, stage="controller")
            controller = res.agent
            history += [(s, {f"controller/{k}": v for k, v in i.items()}) for s, i in res.history]
        hd = (high, low, controller.to(dev).eval())
        return Trained(cfg, dims, hd=hd, history=history, seconds=time.perf_counter() - t0)
    sampler = GoalSampler.from_dataset(data)
    res = train_agent(
        build_agent(cfg, *dims), sampler, cfg, seed, on_log, dev, resume, "agent", snapshot_steps, on_snapshot
    )
    return Trained(cfg, dims, agent=res.agent, history=res.history, seconds=time.perf_counter() - t0)
