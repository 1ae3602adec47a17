"""What evaluation drives: a policy (`reset` per episode, `act` per step), and a GC agent as one.

Evaluation steps many episodes in lockstep (`scots_core.evaluate.run_lockstep`): a policy that also offers
`start(slot, goal, rng)` and `act_batch(slots, obs)` (`BatchPolicy`) is asked once per step for the actions of
every live episode, each in its slot. Every network forward runs on at least `ROW_FLOOR` rows (padded with
copies of the first): below that torch's CPU matmul takes another kernel whose rounding differs in the last
bit, and one bit is enough for two MuJoCo rollouts to part. From `ROW_FLOOR` rows on, a row's output does not
depend on the other rows, so an episode's actions are the same whichever episodes share its batch: results
do not depend on the batch size, the worker count or the episodes' order.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from scots_core.agents.common import GCAgent
from scots_core.device import module_device, to_numpy, to_tensor

ROW_FLOOR = 8  # the fewest rows a policy's forward runs on (tests/test_evaluate.py checks the invariance)


def floor_rows(fn: Callable[..., torch.Tensor], *inputs: torch.Tensor) -> torch.Tensor:
    """`fn(*inputs)` on inputs of at least `ROW_FLOOR` rows (padded with copies of the first row), cut back to
    the rows given."""
    n = len(inputs[0])
    if n >= ROW_FLOOR:
        return fn(*inputs)
    pad = [torch.cat([x, x[:1].expand(ROW_FLOOR - n, *x.shape[1:])]) for x in inputs]
    return fn(*pad)[:n]


class Policy(Protocol):
    """What evaluation drives: one `reset` per episode, one `act` per step (numpy in, numpy out)."""

    def reset(self, goal: np.ndarray, rng: np.random.Generator) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class BatchPolicy(Protocol):
    """A policy for episodes in lockstep: `start` one in a slot (0 <= slot < `slots`), then `act_batch` for the
    live slots [n] and their observations [n, obs_dim] -> actions [n, act_dim]. `slots` grows on demand."""

    def start(self, slot: int, goal: np.ndarray, rng: np.random.Generator) -> None: ...

    def act_batch(self, slots: np.ndarray, obs: np.ndarray) -> np.ndarray: ...


class SlotPolicies:
    """A `BatchPolicy` of one plain `Policy` per slot (made by `make` as slots are first used), each asked in
    turn: for policies with nothing to batch (the BFS oracle)."""

    def __init__(self, make: Callable[[], Policy], first: Policy | None = None):
        self.make = make
        self.policies: list[Policy] = [first] if first is not None else []

    def start(self, slot: int, goal: np.ndarray, rng: np.random.Generator) -> None:
        while len(self.policies) <= slot:
            self.policies.append(self.make())
        self.policies[slot].reset(goal, rng)

    def act_batch(self, slots: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return np.stack([self.policies[int(s)].act(o) for s, o in zip(slots, obs, strict=True)])


def as_batch_policy(policy: Policy | BatchPolicy, make: Callable[[], Policy] | None = None) -> BatchPolicy:
    """`policy` itself when it batches, else a `SlotPolicies` of it (slot 0) and of `make()`'s (slots > 0;
    without `make`, one slot only)."""
    if isinstance(policy, BatchPolicy):
        return policy

    def refuse() -> Policy:
        raise ValueError(f"{type(policy).__name__} runs one episode at a time: give run_lockstep one env")

    return SlotPolicies(make or refuse, first=policy)  # type: ignore[arg-type]


class AgentPolicy:
    """A GC agent as a policy: the deterministic (mean, clipped) action towards each episode's goal, computed
    on the device the agent's weights are on, one forward for all live slots."""

    def __init__(self, agent: GCAgent):
        self.agent = agent.eval()
        self.device = module_device(agent)
        self.goals: dict[int, np.ndarray] = {}  # slot -> its episode's goal (float32)

    def start(self, slot: int, goal: np.ndarray, rng: np.random.Generator) -> None:
        self.goals[slot] = np.asarray(goal, np.float32)

    def act_batch(self, slots: np.ndarray, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            o = to_tensor(np.asarray(obs, np.float32), self.device)
            g = to_tensor(np.stack([self.goals[int(s)] for s in slots]), self.device)
            return to_numpy(floor_rows(self.agent.act, o, g)).astype(np.float64)

    def reset(self, goal: np.ndarray, rng: np.random.Generator) -> None:
        self.start(0, goal, rng)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.act_batch(np.zeros(1, np.int64), np.asarray(obs)[None])[0]
