"""Network building blocks: MLPs (single and ensembled) and the DiT-1D denoiser.

Shapes are written [batch, ...]; E = ensemble members, H = window length, D = d_model.
"""

from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn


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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        n = len(self.weights)
        for k in range(n):
            x = torch.baddbmm(self.biases[k], x, self.weights[k])
            if k < n - 1:
                x = F.gelu(x)
                x = F.layer_norm(x, x.shape[-1:], eps=1e-5) * self.ln_w[k] + self.ln_b[k]
        return x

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
    ):
        super().__init__()
        self.cond_dim = cond_dim  # > 0: a per-window vector [B, cond_dim] appended to every token's input
        self.proj = nn.Linear(obs_dim + cond_dim, d_model)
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
