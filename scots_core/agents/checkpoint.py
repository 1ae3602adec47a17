"""Checkpoint directories: DIR/agent.pt (CPU weights + configs), DIR/config.json, DIR/train_metrics.json."""

from __future__ import annotations

import io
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


def _gc_state(agent: GCAgent, cfg: Any = None) -> dict[str, Any]:
    """The agent's weights and config (`cfg`: the config to record instead of the agent's own, e.g. a
    snapshot's, whose step count is the snapshot's)."""
    return {"cfg": (cfg or agent.cfg).model_dump(mode="json"), "state": cpu_state(agent)}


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
        payload.update(_gc_state(trained.agent, trained.cfg))
    config = {"agent": trained.cfg.agent, "config": trained.cfg.model_dump(mode="json"), **(meta or {})}
    history = [{"step": s, **i} for s, i in trained.history]
    return [
        atomic_write(out / "agent.pt", lambda p: p.write_bytes(_torch_bytes(payload))),
        atomic_write_json(out / "config.json", config, indent=2, sort_keys=True),
        atomic_write_json(out / "train_metrics.json", history),
    ]


def _torch_bytes(obj: Any) -> bytes:
    """`torch.save` into memory: saved to a path, the zip's folder is named after the file, and the atomic
    writer's temp name is random, so the same weights would give other bytes on every write."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def load_trained(
    path: Path,
    device: DeviceLike = None,
    planning: dict[str, Any] | None = None,
    controller: Path | None = None,
) -> Trained:
    """A checkpoint directory's agent (or HD's three parts), its tensors mapped onto `device`; `planning`
    overrides an HD checkpoint's planning-time settings (`hd.PLANNING_FIELDS`, e.g. plan_samples), and
    `controller` (a GCRL checkpoint directory) replaces an HD checkpoint's low-level controller: the plans stay
    the trained planner's, only who follows them changes (`check_controller` says when it cannot)."""
    ck_path = Path(path) / "agent.pt"
    if not ck_path.is_file():
        raise FileNotFoundError(f"{path} is not a checkpoint directory: no agent.pt")
    dev = resolve_device(device)
    ck = load_file(ck_path, dev)
    dims = (int(ck["dims"][0]), int(ck["dims"][1]))
    config = json.loads((Path(path) / "config.json").read_text())
    if planning and ck["agent"] != "hd":
        raise ValueError(f"{', '.join(sorted(planning))}: planning settings apply to HD checkpoints only")
    if controller is not None:
        check_controller(path, controller)
    if ck["agent"] == "hd":
        cfg = HDConfig.model_validate(config["config"])
        if planning:
            cfg = with_planning(cfg, planning)
        if controller is not None:
            low = load_file(Path(controller) / "agent.pt", dev)
            ctrl = _gc_from_state(low, dims, dev)
            cfg = cfg.model_copy(update={"controller": ctrl.cfg})
        else:
            ctrl = _gc_from_state(ck["controller"], dims, dev)
        hd = (stitcher_from_state(ck["high"], dev), stitcher_from_state(ck["low"], dev), ctrl)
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


def check_controller(path: Path, controller: Path) -> dict[str, Any]:
    """Raise ValueError unless the GCRL checkpoint directory `controller` can drive the HD checkpoint at `path`
    (an HD checkpoint; a GCIQL or CRL agent on states and actions of the same sizes); reads both config.json
    files and the controller's weights' header only. Returns what an evaluation record keeps of it."""
    hd_config = json.loads((Path(path) / "config.json").read_text())
    if hd_config.get("agent") != "hd":
        raise ValueError(f"--controller: {path} is a {hd_config.get('agent')} checkpoint; only HD has a controller")
    ck_path = Path(controller) / "agent.pt"
    if not ck_path.is_file():
        raise ValueError(f"--controller: {controller} is not a checkpoint directory (no agent.pt)")
    saved = json.loads((Path(controller) / "config.json").read_text())
    if saved.get("agent") not in ("gciql", "crl"):
        raise ValueError(f"--controller: {controller} is a {saved.get('agent')} checkpoint, not GCIQL or CRL")
    low = load_file(ck_path, torch.device("cpu"))
    hd_dims = tuple(load_file(Path(path) / "agent.pt", torch.device("cpu"))["dims"])
    if tuple(low["dims"]) != hd_dims:
        raise ValueError(
            f"--controller: {controller} acts on (state, action) sizes {tuple(low['dims'])}, the HD checkpoint on "
            f"{hd_dims}"
        )
    return {"path": str(controller), **{k: saved.get(k) for k in ("agent", "config_hash", "seed", "datasets")}}


def load_policy(
    path: Path, device: DeviceLike = None, planning: dict[str, Any] | None = None, controller: Path | None = None
) -> Policy:
    return load_trained(path, device, planning, controller).policy()
