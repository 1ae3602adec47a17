"""Which torch device the models run on: `--device {auto,cpu,cuda}` or `$SCOTS_DEVICE` (auto = CUDA when present).

Every training and sampling function takes `device` (a name, a `torch.device` or None) and resolves it here.
Data sampling stays on the CPU (numpy generators) and batches are moved to the device after they are drawn, so
a run on the CPU draws and computes exactly what it would without the argument. Checkpoints hold CPU tensors
(`cpu_state`) and are loaded with `map_location` onto the requested device (`load_file`), so a checkpoint
written on a GPU loads on a CPU-only machine and vice versa.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

DEVICE_ENV = "SCOTS_DEVICE"
DEVICE_CHOICES = ("auto", "cpu", "cuda")
DeviceLike = str | torch.device | None


def device_name(name: str | None = None) -> str:
    """The requested device as written: `name`, else `$SCOTS_DEVICE`, else 'auto'; lower-cased and checked to be
    auto, cpu, cuda or cuda:N (availability is not checked: see `resolve_device`)."""
    raw = name if name is not None else os.environ.get(DEVICE_ENV) or "auto"
    key = raw.strip().lower()
    if key in DEVICE_CHOICES or (key.startswith("cuda:") and key[5:].isdigit()):
        return key
    source = "--device" if name is not None else DEVICE_ENV
    raise ValueError(f"{source}: unknown device '{raw}' (expected one of {', '.join(DEVICE_CHOICES)})")


def resolve_device(name: DeviceLike = None) -> torch.device:
    """`name` (None: `$SCOTS_DEVICE`, else 'auto') as a `torch.device`: auto is CUDA when torch sees a GPU, else
    the CPU; cuda without a usable GPU is a ValueError that names the option. A `torch.device` passes through."""
    if isinstance(name, torch.device):
        return name
    key = device_name(name)
    if key == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if key == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        source = "--device" if name is not None else DEVICE_ENV
        raise ValueError(
            f"{source} {key}: CUDA is not available to torch here (torch {torch.__version__}); "
            f"use --device cpu or auto (or set {DEVICE_ENV}=cpu)"
        )
    index = torch.device(key).index
    if index is not None and index >= torch.cuda.device_count():
        raise ValueError(f"--device {key}: only {torch.cuda.device_count()} CUDA device(s) visible")
    return torch.device(key)


def native_bf16(device: torch.device) -> bool:
    """Whether `device` multiplies bfloat16 natively, where bf16 autocast pays: a CUDA GPU with bf16 support, or a
    CPU with AVX512-BF16 or AMX (elsewhere a CPU emulates bf16 matmuls: refinement sampling ran 8x slower than
    float32 on an AVX2-only EPYC)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    probes = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(bool(f()) for f in probes if f is not None)


def use_bf16(setting: bool | str, device: torch.device) -> bool:
    """A `bf16` setting resolved for `device`: True / False as given; 'auto' = `native_bf16(device)`."""
    return native_bf16(device) if setting == "auto" else bool(setting)


def module_device(module: nn.Module) -> torch.device:
    """The device of a module's first parameter (or buffer); the CPU for a module without any."""
    for t in module.parameters():
        return t.device
    for t in module.buffers():
        return t.device
    return torch.device("cpu")


def to_tensor(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """numpy -> torch on `device`; on the CPU the tensor shares the array's memory (no copy)."""
    return torch.from_numpy(array).to(device)


def to_numpy(tensor: torch.Tensor) -> np.ndarray:
    """torch (any device) -> numpy on the CPU."""
    return tensor.detach().cpu().numpy()


def cpu_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """A module's state dict with every tensor on the CPU (what checkpoints hold)."""
    return {k: v.detach().cpu() for k, v in module.state_dict().items()}


def load_file(path: Path, device: torch.device) -> Any:
    """`torch.load` of a checkpoint (plain tensors + JSON only) with its tensors mapped onto `device`."""
    return torch.load(path, map_location=device, weights_only=True)
