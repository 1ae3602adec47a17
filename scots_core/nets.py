"""Network building blocks: MLPs (single and ensembled), the Polyak update, and the DiT-1D denoiser.

Shapes are written [batch, ...]; E = ensemble members, H = window length, D = d_model.

Both MLPs take `frozen=True` to evaluate with detached parameters (gradients reach the input, never the
weights: what a DDPG actor loss needs from its critic), and under bfloat16 autocast they run their output
layer in float32: value targets such as r + γ·V with |V| ~ 100 need float32's 24-bit mantissa (bfloat16
rounds 100 to steps of 0.5), while the hidden matmuls, which hold almost all the FLOPs, run in bfloat16.
"""

from __future__ import annotations

import ctypes
import functools
import itertools
import math
from collections.abc import Iterable

import torch
import torch.nn.functional as F
from torch import nn


def polyak_(online: Iterable[torch.Tensor], target: Iterable[torch.Tensor], rate: float) -> None:
    """target <- target + rate · (online - target), pairwise, in place: one foreach kernel over all tensors."""
    tgt, src = list(target), list(online)
    if len(tgt) != len(src):
        raise ValueError(f"polyak_: {len(src)} online tensors but {len(tgt)} targets")
    with torch.no_grad():
        torch._foreach_lerp_(tgt, src, rate)


@functools.cache
def retain_freed_memory() -> bool:
    """Keep freed tensor memory in the process heap for reuse (glibc malloc; a no-op elsewhere).

    glibc serves blocks above a size threshold with fresh mmap pages and unmaps them on free, and trims the
    heap top; a training step allocates and frees the same activation sizes every step, so each step
    page-faults its working set back in (hundreds to thousands of faults per agent step at batch 256).
    Raising the mmap threshold to its 32 MiB maximum and the trim threshold to 1 GiB keeps that memory
    mapped (RSS stays at the peak working set). Process-wide, called once by the training loops.
    Returns whether the settings were applied."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(libc.mallopt(m_mmap_threshold, 32 << 20)) and bool(libc.mallopt(m_trim_threshold, 1 << 30))


def _param(p: torch.Tensor | None, frozen: bool) -> torch.Tensor | None:
    return p.detach() if frozen and p is not None else p


def _output_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """F.linear, in float32 when autocast is on (see the module docstring)."""
    if torch.is_autocast_enabled(x.device.type):
        with torch.autocast(x.device.type, enabled=False):
            return F.linear(x.float(), weight, bias)
    return F.linear(x, weight, bias)


def _output_baddbmm(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """torch.baddbmm, in float32 when autocast is on."""
    if torch.is_autocast_enabled(x.device.type):
        with torch.autocast(x.device.type, enabled=False):
            return torch.baddbmm(b, x.float(), w)
    return torch.baddbmm(b, x, w)


class MLP(nn.Module):
    """Linear -> GELU -> (LayerNorm) per hidden layer, then a linear output (no activation)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, layer_norm: bool = True):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.GELU()]
            if layer_norm:
                layers.append(nn.LayerNorm(h, eps=1e-5))
            d = h
        layers.append(nn.Linear(d, out_dim))
        self.net = nn.Sequential(*layers)
        for m in self.net:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        if not frozen and not torch.is_autocast_enabled(x.device.type):
            return self.net(x)
        layers = list(self.net)
        for m in layers[:-1]:
            if isinstance(m, nn.Linear):
                x = F.linear(x, _param(m.weight, frozen), _param(m.bias, frozen))
            elif isinstance(m, nn.LayerNorm):
                x = F.layer_norm(x, m.normalized_shape, _param(m.weight, frozen), _param(m.bias, frozen), m.eps)
            else:
                x = m(x)
        out = layers[-1]
        assert isinstance(out, nn.Linear)
        return _output_linear(x, _param(out.weight, frozen), _param(out.bias, frozen))


class EnsembleMLP(nn.Module):
    """E independent MLPs evaluated with one batched matmul per layer: [E, B, in] -> [E, B, out]."""

    def __init__(self, members: int, in_dim: int, hidden: tuple[int, ...], out_dim: int):
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.ln_w = nn.ParameterList()
        self.ln_b = nn.ParameterList()
        for a, b in itertools.pairwise(dims):
            w = torch.empty(members, a, b)
            for e in range(members):
                nn.init.xavier_uniform_(w[e].T)  # same law as nn.Linear's [out, in] Xavier init
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(members, 1, b)))
        for h in hidden:
            self.ln_w.append(nn.Parameter(torch.ones(members, 1, h)))
            self.ln_b.append(nn.Parameter(torch.zeros(members, 1, h)))
        self.members = members

    def forward(self, x: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """[B, in] (shared by every member) or [E, B, in] -> [E, B, out]."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        n = len(self.weights)
        for k in range(n - 1):
            x = torch.baddbmm(_param(self.biases[k], frozen), x, _param(self.weights[k], frozen))
            x = F.gelu(x)
            # per-member affine b + LN(x)·w in one addcmul pass, in the activations' dtype (bfloat16 under
            # autocast: mixed-dtype elementwise kernels are several times slower on the CPU)
            ln_w, ln_b = _param(self.ln_w[k], frozen).to(x.dtype), _param(self.ln_b[k], frozen).to(x.dtype)
            x = torch.addcmul(ln_b, F.layer_norm(x, x.shape[-1:], eps=1e-5), ln_w)
        return _output_baddbmm(_param(self.biases[-1], frozen), x, _param(self.weights[-1], frozen))

    def member(self, e: int) -> MLP:
        """Member e as a plain `MLP` (for inference and export)."""
        hidden = tuple(int(w.shape[2]) for w in list(self.weights)[:-1])
        mlp = MLP(int(self.weights[0].shape[1]), hidden, int(self.weights[-1].shape[2])).to(self.weights[0].device)
        linears = [m for m in mlp.net if isinstance(m, nn.Linear)]
        norms = [m for m in mlp.net if isinstance(m, nn.LayerNorm)]
        with torch.no_grad():
            for k, lin in enumerate(linears):
                lin.weight.copy_(self.weights[k][e].T)
                lin.bias.copy_(self.biases[k][e, 0])
            for k, ln in enumerate(norms):
                ln.weight.copy_(self.ln_w[k][e, 0])
                ln.bias.copy_(self.ln_b[k][e, 0])
        return mlp


def sinusoidal_positions(length: int, dim: int) -> torch.Tensor:
    """Fixed sinusoidal embedding of sequence positions, [length, dim]."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, dtype=torch.float32) / dim)
    emb = torch.zeros(length, dim)
    emb[:, 0::2] = torch.sin(pos * freq)
    emb[:, 1::2] = torch.cos(pos * freq[: emb[:, 1::2].shape[1]])
    return emb


def fourier_features(x: torch.Tensor, octaves: int) -> torch.Tensor:
    """[..., D] -> [..., D·(1 + 2·octaves)]: x, then sin and cos of 2^k·π·x for k = 0 .. octaves-1 (per
    dimension, grouped by octave). Periods 2, 1, 1/2, ... in the input's units, so a network fed these can
    resolve detail that fine in a normalised state (a maze wall, ~0.4 of a large maze's normalised xy) where
    raw coordinates give it smooth functions first (spectral bias). octaves = 0 returns x."""
    if octaves == 0:
        return x
    freq = math.pi * 2.0 ** torch.arange(octaves, dtype=x.dtype, device=x.device)  # [K]
    ang = (x[..., None, :] * freq[:, None]).flatten(-2)  # [..., K·D]
    return torch.cat([x, ang.sin(), ang.cos()], dim=-1)


class FourierTimeEmbedding(nn.Module):
    """Continuous noise level t in [0, 1] -> 16 fixed random frequencies (cos, sin) -> MLP -> [B, dim]."""

    def __init__(self, dim: int = 128, num_freqs: int = 16, scale: float = 16.0):
        super().__init__()
        self.register_buffer("freqs", torch.randn(num_freqs) * scale)
        self.mlp = nn.Sequential(nn.Linear(2 * num_freqs, dim), nn.Mish(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        ang = 2 * math.pi * t[:, None] * self.freqs[None, :]
        return self.mlp(torch.cat([ang.cos(), ang.sin()], dim=-1))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


class DiTBlock(nn.Module):
    """Transformer block with adaLN-Zero conditioning on the noise-level embedding."""

    def __init__(self, d: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d)
        self.attn_out = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        hidden = int(d * mlp_ratio)
        # exact GELU, not the tanh approximation of the release: 5x faster on this CPU, same function to 1e-3
        self.mlp = nn.Sequential(nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, d))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        sh1, sc1, g1, sh2, sc2, g2 = self.ada(c).chunk(6, dim=-1)
        h = _modulate(self.norm1(x), sh1, sc1)
        b, n, d = h.shape
        q, k, v = self.qkv(h).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        x = x + g1[:, None, :] * self.attn_out(att)
        return x + g2[:, None, :] * self.mlp(_modulate(self.norm2(x), sh2, sc2))


class DiT1D(nn.Module):
    """DiT over a sequence of H states: [B, H, obs_dim] x noise level t [B] -> ε prediction [B, H, obs_dim]."""

    def __init__(
        self,
        obs_dim: int,
        horizon: int,
        d_model: int,
        depth: int,
        heads: int,
        mlp_ratio: float = 4.0,
        cond_dim: int = 0,
        input_fourier: int = 0,
    ):
        super().__init__()
        self.cond_dim = cond_dim  # > 0: a per-window vector [B, cond_dim] appended to every token's input
        self.input_fourier = input_fourier  # > 0: each token's state also as `fourier_features` of that many octaves
        self.proj = nn.Linear(obs_dim * (1 + 2 * input_fourier) + cond_dim, d_model)
        self.register_buffer("pos", sinusoidal_positions(horizon, d_model))
        self.t_embed = FourierTimeEmbedding(128)
        self.t_map = nn.Sequential(nn.Linear(128, d_model), nn.Mish(), nn.Linear(d_model, d_model), nn.Mish())
        self.blocks = nn.ModuleList(DiTBlock(d_model, heads, mlp_ratio) for _ in range(depth))
        self.final_norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.out = nn.Linear(d_model, obs_dim)
        self._init()

    def _init(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.t_map:
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
        for block in self.blocks:
            nn.init.zeros_(block.ada[-1].weight)
            nn.init.zeros_(block.ada[-1].bias)
        for lin in (self.final_ada[-1], self.out):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        x = fourier_features(x, self.input_fourier)
        if self.cond_dim:
            if cond is None:
                raise ValueError(f"this DiT needs a condition of {self.cond_dim} features per window")
            x = torch.cat([x, cond[:, None, :].expand(-1, x.shape[1], -1)], dim=-1)
        h = self.proj(x) + self.pos[None]
        c = self.t_map(self.t_embed(t))
        for block in self.blocks:
            h = block(h, c)
        shift, scale = self.final_ada(c).chunk(2, dim=-1)
        return self.out(_modulate(self.final_norm(h), shift, scale))

    def flops_per_window(self, horizon: int) -> float:
        """Dense forward FLOPs for one window (2 per multiply-add; linears + attention products)."""
        d = self.proj.out_features
        per_block = 0.0
        for block in self.blocks:
            hidden = block.mlp[0].out_features
            per_block += 2 * horizon * (4 * d * d + 2 * d * hidden) + 2 * 2 * horizon * horizon * d
        return per_block + 2 * horizon * d * (self.proj.in_features + self.out.out_features)


class MLPDenoiser(nn.Module):
    """ε-predictor over a whole flattened window: [B, H, obs_dim] x t [B] (x condition [B, cond_dim]) ->
    [B, H, obs_dim]. One input layer over (window, time features, condition), `depth` pre-LayerNorm residual
    blocks of width `hidden`, a zero-initialised output layer. For short, low-dimensional windows (HD's xy
    subgoals: 21 x 2 numbers) it sees 8x (width 512) to 18x (width 256) the windows per second of the `cpu`
    profile's DiT on one core (docs/results/hd-plans.md), so a CPU budget buys many more gradient steps."""

    def __init__(self, obs_dim: int, horizon: int, hidden: int, depth: int, cond_dim: int = 0, input_fourier: int = 0):
        super().__init__()
        self.cond_dim = cond_dim
        self.input_fourier = input_fourier
        self.t_embed = FourierTimeEmbedding(128)
        self.inp = nn.Linear(obs_dim * (1 + 2 * input_fourier) * horizon + 128 + cond_dim, hidden)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.Mish(), nn.Linear(hidden, hidden))
            for _ in range(depth)
        )
        self.final_norm = nn.LayerNorm(hidden)
        self.out = nn.Linear(hidden, obs_dim * horizon)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        b, h, d = x.shape
        parts = [fourier_features(x, self.input_fourier).reshape(b, -1), self.t_embed(t)]
        if self.cond_dim:
            if cond is None:
                raise ValueError(f"this denoiser needs a condition of {self.cond_dim} features per window")
            parts.append(cond)
        z = self.inp(torch.cat(parts, dim=-1))
        for block in self.blocks:
            z = z + block(z)
        return self.out(self.final_norm(z)).reshape(b, h, d)

    def flops_per_window(self, horizon: int) -> float:
        """Dense forward FLOPs for one window (2 per multiply-add)."""
        return float(sum(2 * m.in_features * m.out_features for m in self.modules() if isinstance(m, nn.Linear)))
