"""Checkpoint files of the three learned stages (torch state dicts + their resolved configs).

Saved from CPU tensors and loaded with `map_location` onto the requested device (`scots_core.device`), so a file
written on a GPU loads on a CPU-only machine and the other way round."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from scots_core.config import EmbedConfig, InvDynConfig, StitcherConfig
from scots_core.datasets import Normalizer, XYSupport
from scots_core.device import DeviceLike, cpu_state, load_file, resolve_device
from scots_core.diffusion import StitcherModel, build_dit
from scots_core.invdyn import InverseDynamics
from scots_core.nets import MLP


def save_embedding(path: Path, encoder: MLP, cfg: EmbedConfig, obs_dim: int) -> None:
    torch.save({"state": cpu_state(encoder), "cfg": cfg.model_dump(mode="json"), "obs_dim": obs_dim}, path)


def load_embedding(path: Path, device: DeviceLike = None) -> tuple[MLP, EmbedConfig]:
    dev = resolve_device(device)
    ck = load_file(path, dev)
    cfg = EmbedConfig.model_validate(ck["cfg"])
    mlp = MLP(ck["obs_dim"], tuple(cfg.hidden), cfg.latent_dim).to(dev)
    mlp.load_state_dict(ck["state"])
    return mlp.eval(), cfg


def save_invdyn(path: Path, model: InverseDynamics, cfg: InvDynConfig, norm: Normalizer, dims: tuple[int, int]) -> None:
    torch.save(
        {
            "state": cpu_state(model),
            "cfg": cfg.model_dump(mode="json"),
            "norm": norm.to_dict(),
            "dims": dims,
            "delta_scale": None if model.delta_scale is None else model.delta_scale.tolist(),
        },
        path,
    )


def load_invdyn(path: Path, device: DeviceLike = None) -> tuple[InverseDynamics, Normalizer]:
    dev = resolve_device(device)
    ck = load_file(path, dev)
    cfg = InvDynConfig.model_validate(ck["cfg"])
    model = InverseDynamics(ck["dims"][0], ck["dims"][1], cfg.hidden, cfg.dropout, ck["delta_scale"]).to(dev)
    model.load_state_dict(ck["state"], strict=False)
    return model.eval(), Normalizer.from_dict(ck["norm"])


def stitcher_state(model: StitcherModel, obs_dim: int) -> dict[str, Any]:
    """A diffusion model as plain CPU tensors + JSON (what `torch.load(weights_only=True)` accepts)."""
    return {
        "state": cpu_state(model.ema),
        "cfg": model.cfg.model_dump(mode="json"),
        "norm": model.normalizer.to_dict(),
        "obs_dim": obs_dim,
        "bounds": None if model.bounds is None else [b.tolist() for b in model.bounds],
        "frame_scale": None if model.frame_scale is None else model.frame_scale.tolist(),
        "offset_bounds": None if model.offset_bounds is None else model.offset_bounds.tolist(),
        "support": None
        if model.support is None
        else {
            "origin": model.support.origin.tolist(),
            "resolution": model.support.resolution,
            # bits, not a tensor: the grid is numpy data and stays on the CPU whatever device the model maps to
            "occupied_shape": list(model.support.occupied.shape),
            "occupied_bits": np.packbits(model.support.occupied).tobytes(),
            "box_dims": list(model.support.box_dims),
            "box_lo": None if model.support.box_lo is None else model.support.box_lo.tolist(),
            "box_hi": None if model.support.box_hi is None else model.support.box_hi.tolist(),
        },
    }


def _occupied(sup: dict[str, Any]) -> np.ndarray:
    """The support grid [nx, ny] bool of a saved support (packed bits; older checkpoints: a uint8 tensor)."""
    if "occupied_bits" in sup:
        shape = tuple(int(n) for n in sup["occupied_shape"])
        bits = np.unpackbits(np.frombuffer(sup["occupied_bits"], np.uint8), count=int(np.prod(shape)))
        return bits.reshape(shape).astype(bool)
    return sup["occupied"].cpu().numpy() > 0


def stitcher_from_state(ck: dict[str, Any], device: DeviceLike = None) -> StitcherModel:
    """The model of `stitcher_state` with its denoiser on `device` (the tensors of `ck` may be on any device)."""
    cfg = StitcherConfig.model_validate(ck["cfg"])
    dit = build_dit(ck["obs_dim"], cfg).to(resolve_device(device))
    dit.load_state_dict(ck["state"])
    bounds = None if ck.get("bounds") is None else tuple(np.asarray(b, np.float32) for b in ck["bounds"])
    scale = None if ck.get("frame_scale") is None else np.asarray(ck["frame_scale"], np.float32)
    sup = ck.get("support")
    support = (
        None
        if sup is None
        else XYSupport(
            np.asarray(sup["origin"], np.float64),
            float(sup["resolution"]),
            _occupied(sup),
            tuple(int(d) for d in sup.get("box_dims") or ()),
            None if sup.get("box_lo") is None else np.asarray(sup["box_lo"], np.float64),
            None if sup.get("box_hi") is None else np.asarray(sup["box_hi"], np.float64),
        )
    )
    offsets = None if ck.get("offset_bounds") is None else np.asarray(ck["offset_bounds"], np.float32)
    norm = Normalizer.from_dict(ck["norm"])
    return StitcherModel(dit.eval(), norm, cfg, bounds, scale, support, offsets)  # type: ignore[arg-type]


def save_stitcher(path: Path, model: StitcherModel, obs_dim: int) -> None:
    torch.save(stitcher_state(model, obs_dim), path)


def load_stitcher(path: Path, device: DeviceLike = None) -> StitcherModel:
    dev = resolve_device(device)
    return stitcher_from_state(load_file(path, dev), dev)
