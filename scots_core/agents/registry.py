"""Agent names -> classes and configs; profiles; per-dataset OGBench hyperparameters; checkpoints; policies."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from pydantic import BaseModel

from scots_core.agents.common import GCAgent, GoalSampler, train_agent
from scots_core.agents.crl import CRL, CRLConfig
from scots_core.agents.gcbc import GCBC, GCBCConfig
from scots_core.agents.gciql import GCIQL, GCIQLConfig
from scots_core.agents.hd import LEVEL_DEFAULTS, HDConfig, HDPlanner, train_hd_diffusers
from scots_core.agents.hiql import HIQL, HIQLConfig
from scots_core.agents.qrl import QRL, QRLConfig
from scots_core.checkpoints import stitcher_from_state, stitcher_state
from scots_core.config import Profile, _merge
from scots_core.datasets import Dataset, concat
from scots_core.device import DeviceLike, cpu_state, load_file, module_device, resolve_device, to_numpy, to_tensor
from scots_core.errors import UnknownNameError
from scots_core.hyperparams import agent_defaults, dataset_kind, hd_high_horizon

AnyAgentConfig = GCBCConfig | GCIQLConfig | HIQLConfig | CRLConfig | QRLConfig | HDConfig
GC_AGENTS: dict[str, tuple[type[GCAgent], type[BaseModel]]] = {
    "gcbc": (GCBC, GCBCConfig),
    "gciql": (GCIQL, GCIQLConfig),
    "hiql": (HIQL, HIQLConfig),
    "crl": (CRL, CRLConfig),
    "qrl": (QRL, QRLConfig),
}
AGENTS: tuple[str, ...] = (*GC_AGENTS, "hd")

_GC_PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {"hidden": (256, 256, 256), "batch_size": 256, "steps": 20_000, "log_every": 1000},
    "smoke": {"hidden": (32, 32), "batch_size": 64, "steps": 20, "log_every": 10},
}
_AGENT_PROFILE_EXTRA: dict[str, dict[str, dict[str, Any]]] = {
    "crl": {"smoke": {"latent_dim": 16}, "cpu": {"latent_dim": 256}},
    "qrl": {"smoke": {"latent_dim": 16, "components": 4}, "cpu": {"latent_dim": 256}},
}
_HD_LEVEL_PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {
        "d_model": 128,
        "depth": 4,
        "steps": 3000,
        "ema": 0.999,
        "clip_denoised": True,
        "sample_steps": 10,
        "log_every": 250,
    },
    "smoke": {
        "d_model": 32,
        "depth": 1,
        "heads": 2,
        "steps": 20,
        "batch_size": 16,
        "ema": 0.9,
        "clip_denoised": True,
        "sample_steps": 3,
        "log_every": 10,
    },
}


def agent_config(
    agent: str,
    profile: Profile = "cpu",
    dataset: str | os.PathLike[str] | None = None,
    overrides: dict[str, Any] | None = None,
) -> AnyAgentConfig:
    """Resolve profile defaults, then the dataset's OGBench hyperparameters, then `overrides`."""
    if agent not in AGENTS:
        raise UnknownNameError(f"unknown agent '{agent}' (expected one of {', '.join(AGENTS)})")
    if profile not in _GC_PROFILES:
        raise ValueError(f"unknown profile '{profile}' (expected one of {sorted(_GC_PROFILES)})")
    kind = dataset_kind(dataset) if dataset is not None else None
    if agent == "hd":
        level = _HD_LEVEL_PROFILES[profile]
        values: dict[str, Any] = {
            "high": {"horizon": hd_high_horizon(kind), **LEVEL_DEFAULTS, **level},
            "low": {"horizon": 26, **LEVEL_DEFAULTS, **level},
            "controller": _merge(_GC_PROFILES[profile], agent_defaults("gciql", kind)),
        }
        return HDConfig.model_validate(_merge(values, overrides or {}))
    values = {"agent": agent, **_GC_PROFILES[profile], **_AGENT_PROFILE_EXTRA.get(agent, {}).get(profile, {})}
    values = _merge(_merge(values, agent_defaults(agent, kind)), overrides or {})
    return GC_AGENTS[agent][1].model_validate(values)  # type: ignore[return-value]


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


def config_model(cfg: dict[str, Any]) -> AnyAgentConfig:
    """A resolved config (JSON) back into its model."""
    if cfg.get("agent") == "hd":
        return HDConfig.model_validate(cfg)
    return GC_AGENTS[cfg["agent"]][1].model_validate(cfg)  # type: ignore[return-value]


def build_agent(cfg: BaseModel, obs_dim: int, act_dim: int) -> GCAgent:
    cls = GC_AGENTS[cfg.agent][0]  # type: ignore[attr-defined]
    return cls(obs_dim, act_dim, cfg)  # type: ignore[call-arg]


def train(
    cfg: AnyAgentConfig,
    datasets: Sequence[Dataset],
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    controller: GCAgent | None = None,
    device: DeviceLike = None,
) -> Trained:
    """Train on the concatenation of `datasets` (e.g. original + augmented: OGBench's aug_only = False), on
    `device` (`scots_core.device`; a given HD controller is moved there)."""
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

        high, low, cfg = train_hd_diffusers(data, cfg, seed, log, dev)
        if controller is None:
            res = train_agent(
                build_agent(cfg.controller, *dims), GoalSampler.from_dataset(data), cfg.controller, seed + 2, device=dev
            )
            controller = res.agent
            history += [(s, {f"controller/{k}": v for k, v in i.items()}) for s, i in res.history]
        hd = (high, low, controller.to(dev).eval())
        return Trained(cfg, dims, hd=hd, history=history, seconds=time.perf_counter() - t0)
    res = train_agent(build_agent(cfg, *dims), GoalSampler.from_dataset(data), cfg, seed, on_log, dev)
    return Trained(cfg, dims, agent=res.agent, history=res.history, seconds=time.perf_counter() - t0)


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
    written = []
    for name, write in (
        ("agent.pt", lambda p: torch.save(payload, p)),
        ("config.json", lambda p: p.write_text(json.dumps(config, indent=2, sort_keys=True))),
        ("train_metrics.json", lambda p: p.write_text(json.dumps(history))),
    ):
        tmp = out / f".{name}.tmp"
        write(tmp)
        os.replace(tmp, out / name)
        written.append(out / name)
    return written


def load_trained(path: Path, device: DeviceLike = None) -> Trained:
    """A checkpoint directory's agent (or HD's three parts), its tensors mapped onto `device`."""
    ck_path = Path(path) / "agent.pt"
    if not ck_path.is_file():
        raise FileNotFoundError(f"{path} is not a checkpoint directory: no agent.pt")
    dev = resolve_device(device)
    ck = load_file(ck_path, dev)
    dims = (int(ck["dims"][0]), int(ck["dims"][1]))
    config = json.loads((Path(path) / "config.json").read_text())
    if ck["agent"] == "hd":
        cfg = HDConfig.model_validate(config["config"])
        hd = (
            stitcher_from_state(ck["high"], dev),
            stitcher_from_state(ck["low"], dev),
            _gc_from_state(ck["controller"], dims, dev),
        )
        return Trained(cfg, dims, hd=hd)
    agent = _gc_from_state(ck, dims, dev)
    return Trained(agent.cfg, dims, agent=agent)


def load_policy(path: Path, device: DeviceLike = None) -> Policy:
    return load_trained(path, device).policy()
