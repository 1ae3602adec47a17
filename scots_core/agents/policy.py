"""What evaluation drives: a policy (`reset` per episode, `act` per step), and a GC agent as one."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from scots_core.agents.common import GCAgent
from scots_core.device import module_device, to_numpy, to_tensor


class Policy(Protocol):
    """What evaluation drives: one `reset` per episode, one `act` per step (numpy in, numpy out)."""

    def reset(self, goal: np.ndarray, rng: np.random.Generator) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


class AgentPolicy:
    """A GC agent as a policy: the deterministic (mean, clipped) action towards the episode's goal, computed on
    the device the agent's weights are on."""

    def __init__(self, agent: GCAgent):
        self.agent = agent.eval()
        self.device = module_device(agent)
        self.goal = torch.zeros(1, device=self.device)

    def reset(self, goal: np.ndarray, rng: np.random.Generator) -> None:
        self.goal = to_tensor(np.asarray(goal, np.float32)[None], self.device)

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            o = to_tensor(np.asarray(obs, np.float32)[None], self.device)
            return to_numpy(self.agent.act(o, self.goal)[0]).astype(np.float64)
