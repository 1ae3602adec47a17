"""Checkpoint directories: DIR/agent.pt (CPU weights + configs), DIR/config.json, DIR/train_metrics.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from scots_core.agents.common import GCAgent
from scots_core.agents.hd import HDConfig, with_planning
from scots_core.agents.policy import Policy
from scots_core.agents.registry import GC_AGENTS, build_agent
from scots_core.agents.trained import Trained
from scots_core.atomic import atomic_write, atomic_write_json
from scots_core.checkpoints import stitcher_from_state, stitcher_state
from scots_core.device import DeviceLike, cpu_state, load_file, resolve_device


def _gc_state(agent: GCAgent) -> dict[str, Any]:
    return {"cfg": agent.cfg.model_dump(mode="json"), "state": cpu_state(agent)}


def _gc_from_state(ck: dict[str, Any], dims: tuple[int, int], device: torch.device) -> GCAgent:
    name = ck["cfg"]["agent"]
    cfg = GC_AGENTS[name][1].model_validate(ck["cfg"])
    agent = build_agent(cfg, *dims).to(device)
    agent.load_state_dict(ck["state"])
    return agent.eval()


def save_checkpoint(out: Path, trained: Trained, meta: dict[str, Any] | None = None) -> list[Path]:
    """DIR/agent.pt (CPU weights + configs), DIR/config.json (resolved config + meta), DIR/train_metrics.json."""
    out.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {"agent": trained.cfg.agent, "dims": list(trained.dims)}
    if trained.hd is not None:
        high, low, controller = trained.hd
        payload.update(high=stitcher_state(high, 2), low=stitcher_state(low, 2), controller=_gc_state(controller))
    else:
        assert trained.agent is not None
        payload.update(_gc_state(trained.agent))
    config = {"agent": trained.cfg.agent, "config": trained.cfg.model_dump(mode="json"), **(meta or {})}
    history = [{"step": s, **i} for s, i in trained.history]
    return [
        atomic_write(out / "agent.pt", lambda p: torch.save(payload, p)),
        atomic_write_json(out / "config.json", config, indent=2, sort_keys=True),
        atomic_write_json(out / "train_metrics.json", history),
    ]


def load_trained(path: Path, device: DeviceLike = None, planning: dict[str, Any] | None = None) -> Trained:
    """A checkpoint directory's agent (or HD's three parts), its tensors mapped onto `device`; `planning`
    overrides an HD checkpoint's planning-time settings (`hd.PLANNING_FIELDS`, e.g. plan_samples)."""
    ck_path = Path(path) / "agent.pt"
    if not ck_path.is_file():
        raise FileNotFoundError(f"{path} is not a checkpoint directory: no agent.pt")
    dev = resolve_device(device)
    ck = load_file(ck_path, dev)
    dims = (int(ck["dims"][0]), int(ck["dims"][1]))
    config = json.loads((Path(path) / "config.json").read_text())
    if planning and ck["agent"] != "hd":
        raise ValueError(f"{', '.join(sorted(planning))}: planning settings apply to HD checkpoints only")
    if ck["agent"] == "hd":
        cfg = HDConfig.model_validate(config["config"])
        if planning:
            cfg = with_planning(cfg, planning)
        hd = (
            stitcher_from_state(ck["high"], dev),
            stitcher_from_state(ck["low"], dev),
            _gc_from_state(ck["controller"], dims, dev),
        )
        return Trained(cfg, dims, hd=hd)
    agent = _gc_from_state(ck, dims, dev)
    return Trained(agent.cfg, dims, agent=agent)


def check_planning(path: Path, planning: dict[str, Any]) -> None:
    """Raise ValueError unless `planning` (as for `load_trained`) applies to the checkpoint at `path`; reads
    its config.json only, not the weights."""
    config = json.loads((Path(path) / "config.json").read_text())
    if config.get("agent") != "hd":
        raise ValueError(f"{', '.join(sorted(planning))}: planning settings apply to HD checkpoints only")
    with_planning(HDConfig.model_validate(config["config"]), planning)


def load_policy(path: Path, device: DeviceLike = None, planning: dict[str, Any] | None = None) -> Policy:
    return load_trained(path, device, planning).policy()
