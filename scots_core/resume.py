"""Resumable trainings: a training loop's whole state, written every few minutes and read back on restart.

Every training loop of the project (φ, inverse dynamics, the stitcher and HD's two levels, the GCRL agents)
takes an optional `Resume` for one stage. At a due step (every `every_s` wall seconds, every `every_steps`
steps when set, and always at the last step) it writes `DIR/STAGE.pt` atomically: the step, the networks and
their target/EMA copies, the optimiser and learning-rate schedule, the numpy generator that draws the batches,
torch's generator, and the logged rows. A loop started with the same `Resume` finds that file, checks that it
belongs to the same training (`key`: the stage's config, seed and data shape), restores it and carries on from
the next step. The draws and the arithmetic after the restore are the ones the uninterrupted loop would have
made, so a training killed at any point and resumed ends with the same weights, byte for byte (on one device
and one thread count: a CPU's float rounding depends on both).

A finished stage keeps its file (step = steps), so a training of several stages (HD: high level, low level,
controller; SCoTS: φ, inverse dynamics, stitcher) skips the stages it had finished. The caller removes the
folder once the whole training's result is written (`Resume.clear`).
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scots_core.atomic import atomic_write

# the most wall time a training may run between two writes of its state
MAX_EVERY_S = 600.0


class ResumeMismatch(ValueError):
    """The state in a resume folder belongs to another training (other config, seed or data)."""


def state_key(**parts: Any) -> str:
    """A short hash of what identifies a training stage (its config dump, seed, data shape...)."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class Resume:
    """Where one training keeps its stages' states, and how often each is written.

    `every_s`: wall seconds between writes (at most `MAX_EVERY_S`); `every_steps`: also every that many steps
    (tests use it to stop at an exact step)."""

    dir: Path
    every_s: float = 300.0
    every_steps: int | None = None
    _last: dict[str, float] = field(default_factory=dict, repr=False)
    resumed: dict[str, int] = field(default_factory=dict)  # stage -> the step its loaded state had reached

    def __post_init__(self) -> None:
        self.dir = Path(self.dir)
        if not 0 < self.every_s <= MAX_EVERY_S:
            raise ValueError(f"resume every_s must lie in (0, {MAX_EVERY_S:.0f}] seconds, got {self.every_s}")
        if self.every_steps is not None and self.every_steps < 1:
            raise ValueError(f"resume every_steps must be >= 1, got {self.every_steps}")

    def path(self, stage: str) -> Path:
        return self.dir / f"{stage}.pt"

    def load(self, stage: str, key: str) -> dict[str, Any] | None:
        """The saved state of `stage`, or None when there is none; `ResumeMismatch` when it is another training's."""
        self._last[stage] = time.monotonic()
        p = self.path(stage)
        if not p.is_file():
            return None
        state: dict[str, Any] = torch.load(p, map_location="cpu", weights_only=True)
        if state.get("key") != key:
            raise ResumeMismatch(
                f"{p} holds the state of another training (key {state.get('key')}, this one {key}): remove "
                f"{self.dir} to start this training afresh"
            )
        self.resumed[stage] = int(state["step"])
        return state

    def due(self, stage: str, step: int, total: int) -> bool:
        if step == total or (self.every_steps is not None and step % self.every_steps == 0):
            return True
        return time.monotonic() - self._last.get(stage, 0.0) >= self.every_s

    def save(self, stage: str, key: str, step: int, state: dict[str, Any]) -> None:
        payload = {"key": key, "step": int(step), **state}
        buf = io.BytesIO()
        torch.save(payload, buf)
        atomic_write(self.path(stage), lambda p: p.write_bytes(buf.getvalue()), fsync=True)
        self._last[stage] = time.monotonic()

    def clear(self) -> None:
        """Remove the folder (after the training's result is written)."""
        shutil.rmtree(self.dir, ignore_errors=True)


def rng_state(rng: np.random.Generator, device: torch.device) -> dict[str, Any]:
    """The numpy generator's and torch's generator states (the device's too when it is a GPU)."""
    state: dict[str, Any] = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng(rng: np.random.Generator, state: dict[str, Any], device: torch.device) -> None:
    rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def cpu_copy(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", copy=True) for k, v in module.state_dict().items()}


def data_fingerprint(*arrays: np.ndarray) -> list[Any]:
    """Shapes and a hash of every 997th row of each array: cheap, and tells two datasets apart."""
    out: list[Any] = []
    for a in arrays:
        rows = np.ascontiguousarray(np.asarray(a)[::997])
        out.append([list(a.shape), hashlib.sha256(rows.tobytes()).hexdigest()[:16]])
    return out


@dataclass
class StageState:
    """One training loop's resumable parts: `parts` are the objects with `state_dict`/`load_state_dict`
    (networks, target copies, optimiser, schedule), `rng` the batches' generator, `rows` the logged rows.

        stage = StageState(resume, "agent", key, rng, dev, {"agent": agent, "opt": opt}, log.rows)
        for step in range(stage.restore(), total + 1):
            ...one update...
            stage.after(step, total)
    """

    resume: Resume | None
    stage: str
    key: str
    rng: np.random.Generator
    device: torch.device
    parts: dict[str, Any]
    rows: list[Any]

    def restore(self) -> int:
        """Load the saved state if there is one; the first step still to run (1 when starting afresh)."""
        if self.resume is None:
            return 1
        state = self.resume.load(self.stage, self.key)
        if state is None:
            return 1
        for name, obj in self.parts.items():
            obj.load_state_dict(state["parts"][name])
        restore_rng(self.rng, state["rng"], self.device)
        self.rows[:] = state["rows"]
        return int(state["step"]) + 1

    def after(self, step: int, total: int) -> None:
        """Write the state when a write is due (always at the last step)."""
        if self.resume is not None and self.resume.due(self.stage, step, total):
            parts = {name: obj.state_dict() for name, obj in self.parts.items()}
            state = {"parts": parts, "rng": rng_state(self.rng, self.device), "rows": list(self.rows)}
            self.resume.save(self.stage, self.key, step, state)
