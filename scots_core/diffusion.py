"""Stage C: the boundary-conditioned diffusion stitcher over H-state windows (normalised observations).

Continuous-time VP SDE, linear schedule (β0 = 0.1, β1 = 20):
    log α_t = -(β1 - β0) t² / 4 - β0 t / 2,   σ_t = sqrt(1 - α_t²),   x_t = α_t x0 + σ_t ε.
Training: t ~ U[1e-3, 1], the first and last state are overwritten with clean x0 (inpainting condition),
the DiT predicts ε and the loss is the MSE over the free entries only. The optional mask strategy picks one
m in {0..H-2} per batch and repeats state m to the end ("arrive, then stay"). EMA weights for sampling.
Sampling: deterministic DDIM on a uniform grid of `sample_steps` + 1 times from 1 to 1e-3, initial noise
scaled by the temperature, the fixed entries reset to the prior after every step. The sampled endpoints
are the conditioning states exactly.

Frames (`StitcherConfig.frame`): 'global' diffuses the dataset-normalised states (the paper). 'start' diffuses
r_k = (g_k - g_0) / scale, the displacement from the window's first state in units of the typical window
displacement, and gives the DiT both endpoints' normalised states as a per-window condition (so it still knows
where the walls are). A pointmaze step is ~0.02 dataset-std units; in the start frame it is ~0.1, so a model
with the same relative precision places the states next to the fixed endpoints ~5x closer.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from scots_core.config import StitcherConfig
from scots_core.datasets import Dataset, Normalizer, XYSupport
from scots_core.device import DeviceLike, module_device, resolve_device, to_numpy, to_tensor
from scots_core.nets import DiT1D, MLPDenoiser, polyak_, retain_freed_memory
from scots_core.resume import Resume, StageState, data_fingerprint, state_key
from scots_core.training import TrainLog

BETA0, BETA1, T_MIN = 0.1, 20.0, 1e-3
Denoiser = DiT1D | MLPDenoiser  # StitcherConfig.denoiser


def alpha_sigma(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    log_alpha = -(BETA1 - BETA0) * t**2 / 4 - BETA0 * t / 2
    alpha = torch.exp(log_alpha)
    return alpha, torch.sqrt(1 - alpha**2)


def endpoint_mask(horizon: int, device: torch.device | None = None) -> torch.Tensor:
    """[H] bool, True at the fixed (first and last) positions."""
    fix = torch.zeros(horizon, dtype=torch.bool, device=device)
    fix[0] = fix[-1] = True
    return fix


def apply_mask_strategy(x0: torch.Tensor, m: int) -> torch.Tensor:
    """All states after index m replaced by state m (the plan arrives at step m and stays)."""
    out = x0.clone()
    out[:, m + 1 :] = x0[:, m : m + 1]
    return out


@dataclass(frozen=True)
class StartFrame:
    """Window coordinates relative to the first state: r_k = (g_k - g_0) / scale, g = normalised states."""

    scale: torch.Tensor  # [D], normalised units

    def encode(self, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, H, D] normalised windows -> (r [B, H, D], condition [B, 2D] = (g_0, g_H-1))."""
        return (g - g[:, :1]) / self.scale, torch.cat([g[:, 0], g[:, -1]], dim=-1)

    def decode(self, r: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
        return first[:, None] + r * self.scale

    @staticmethod
    def fit(windows: torch.Tensor) -> StartFrame:
        """Scale = root-mean-square first-to-last displacement per dimension of sample windows [B, H, D]."""
        disp = windows[:, -1] - windows[:, 0]
        return StartFrame(disp.pow(2).mean(0).sqrt().clamp_min(1e-6))


def offset_bounds(r: torch.Tensor) -> np.ndarray:
    """[4, H, D] from start-frame windows r [B, H, D]: per position, the range of r_k (the displacement from
    the first state) and of r_k - r_H-1 (from the last); `StitcherConfig.clip_offsets`."""
    to_end = r - r[:, -1:]
    return torch.stack([r.amin(0), r.amax(0), to_end.amin(0), to_end.amax(0)]).numpy()


def diffusion_loss(
    model: Denoiser, x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor, cond: torch.Tensor | None = None
) -> torch.Tensor:
    """ε-prediction MSE over the non-fixed entries; x0 [B, H, D], t [B], eps [B, H, D], cond [B, C] or None."""
    alpha, sigma = alpha_sigma(t)
    xt = alpha[:, None, None] * x0 + sigma[:, None, None] * eps
    fix = endpoint_mask(x0.shape[1], x0.device)
    xt[:, fix] = x0[:, fix]
    free = (~fix).to(x0.dtype)[None, :, None]
    err = (model(xt, t, cond) - eps) ** 2 * free
    return err.sum() / (free.sum() * x0.shape[0] * x0.shape[2])


@torch.no_grad()
def ddim_inpaint(
    model: Denoiser,
    first: torch.Tensor,
    last: torch.Tensor,
    horizon: int,
    steps: int,
    temperature: float,
    noise: torch.Tensor,
    clip: tuple[torch.Tensor, torch.Tensor] | None = None,
    cond: torch.Tensor | None = None,
    bf16: bool = False,
    project: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """Sample windows [B, H, D] whose first/last states are `first`/`last` [B, D] (normalised).

    `noise` [B, H, D] is the standard-normal initial draw (the caller owns the randomness). With `clip`
    = (lo, hi) [D], x̂0 is clamped to the data's box and ε re-derived from it: near t = 1, α ≈ 0.0066, so an
    ε error is amplified ~150x in x̂0; a briefly trained (CPU-budget) model needs this, the paper's does not.
    `bf16` runs the denoiser under bfloat16 autocast (its matmuls in bf16); ε comes back as float32 and the DDIM
    update, the clamp and the inpainted endpoints stay float32. `project` maps x̂0 [B, H, D] to the nearest
    admissible windows (after the clamp; ε re-derived from it the same way), e.g. onto the data's xy support;
    the sampled windows are projected once more at the end (their endpoints stay the given ones)."""
    grid = torch.linspace(1.0, T_MIN, steps + 1, device=noise.device)
    x = noise * temperature
    x[:, 0], x[:, -1] = first, last
    b = x.shape[0]
    for t_now, t_next in itertools.pairwise(grid):
        a_now, s_now = alpha_sigma(t_now)
        a_next, s_next = alpha_sigma(t_next)
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
            eps = model(x, t_now.expand(b), cond)
        eps = eps.float()
        x0_hat = (x - s_now * eps) / a_now
        if clip is not None:
            x0_hat = torch.maximum(torch.minimum(x0_hat, clip[1]), clip[0])
        if project is not None:
            x0_hat = project(x0_hat)
        if clip is not None or project is not None:
            eps = (x - a_now * x0_hat) / s_now
        x = a_next * x0_hat + s_next * eps
        x[:, 0], x[:, -1] = first, last
    if project is not None:  # the last step leaves noise of σ(T_MIN) ≈ 0.01: the result itself is admissible too
        x = project(x)
        x[:, 0], x[:, -1] = first, last
    return x


@dataclass
class StitcherModel:
    """The trained stitcher: EMA denoiser + the normaliser its windows live in."""

    ema: Denoiser
    normalizer: Normalizer
    cfg: StitcherConfig
    bounds: tuple[np.ndarray, np.ndarray] | None = None  # per-dim (min, max) of the training data, model frame
    frame_scale: np.ndarray | None = None  # the start frame's scale [D]; None = global frame
    support: XYSupport | None = None  # where the training states lie in xy (for refine.resample_invalid)
    offset_bounds: np.ndarray | None = None  # [4, H, D] start frame: r_k and r_k - r_H-1 (lo, hi); clip_offsets

    def clip_box(self, end: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The x̂0 clamp for windows ending at `end` [B, D] (model frame): the global box, intersected per
        position with the offset boxes when `clip_offsets` is on ([B, H, D]); None without clip_denoised."""
        if not self.cfg.clip_denoised or self.bounds is None:
            return None
        dev = end.device
        lo, hi = to_tensor(self.bounds[0], dev), to_tensor(self.bounds[1], dev)
        if not self.cfg.clip_offsets or self.offset_bounds is None:
            return lo, hi
        ob = to_tensor(self.offset_bounds, dev)
        k_lo = torch.maximum(ob[0][None], end[:, None] + ob[2][None])
        k_hi = torch.minimum(ob[1][None], end[:, None] + ob[3][None])
        # endpoints further apart than any training window's: meet half-way between the two boxes
        empty = k_lo > k_hi
        mid = (k_lo + k_hi) / 2
        k_lo, k_hi = torch.where(empty, mid, k_lo), torch.where(empty, mid, k_hi)
        return torch.clamp(k_lo, lo, hi), torch.clamp(k_hi, lo, hi)  # inside the global box too

    def sample(
        self, first: np.ndarray, last: np.ndarray, rng: np.random.Generator, bf16: bool = False, project: bool = False
    ) -> np.ndarray:
        """Raw-unit windows [B, H, D] bridging raw `first` -> `last` [B, D]; endpoints exact."""
        noise = rng.standard_normal((len(first), self.cfg.horizon, first.shape[1])).astype(np.float32)
        return self.sample_with_noise(first, last, noise, bf16, project)

    def support_projection(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """x̂0 [B, H, D] (normalised, global frame) -> the same with every xy point outside the data's xy support
        moved into its nearest supported square (`XYSupport.project`): a projected sampler's constraint."""
        support = self.support
        if support is None or self.frame_scale is not None:
            raise ValueError("projection onto the xy support needs a global-frame model with a support grid")
        mean, std = self.normalizer.mean[:2], self.normalizer.std[:2]

        def project(x0: torch.Tensor) -> torch.Tensor:
            xy = to_numpy(x0[..., :2]).astype(np.float64) * std + mean
            moved = ((support.project(xy) - mean) / std).astype(np.float32)
            out = x0.clone()
            out[..., :2] = to_tensor(moved, x0.device)
            return out

        return project

    def sample_with_noise(
        self, first: np.ndarray, last: np.ndarray, noise: np.ndarray, bf16: bool = False, project: bool = False
    ) -> np.ndarray:
        """As `sample`, with the standard-normal initial draw [B, H, D] given; `bf16` as in `ddim_inpaint`;
        `project`: x̂0 projected onto the data's xy support at every step (`support_projection`).
        The denoiser runs on the device its weights are on; inputs and outputs are numpy on the CPU."""
        dev = module_device(self.ema)
        f = to_tensor(self.normalizer.normalize(first), dev)
        g = to_tensor(self.normalizer.normalize(last), dev)
        h, steps, temp = self.cfg.horizon, self.cfg.sample_steps, self.cfg.temperature
        eps = to_tensor(noise, dev)
        proj = self.support_projection() if project else None
        if self.frame_scale is None:
            x = ddim_inpaint(self.ema, f, g, h, steps, temp, eps, self.clip_box(g), bf16=bf16, project=proj)
        else:
            frame = StartFrame(to_tensor(self.frame_scale, dev))
            cond = torch.cat([f, g], dim=-1)
            start, end = torch.zeros_like(f), (g - f) / frame.scale
            r = ddim_inpaint(self.ema, start, end, h, steps, temp, eps, self.clip_box(end), cond, bf16)
            x = frame.decode(r, f)
        out = self.normalizer.unnormalize(to_numpy(x))
        out[:, 0], out[:, -1] = first, last  # exact in raw units (no normalise round trip)
        return out


@dataclass
class StitcherResult:
    model: StitcherModel
    history: list[tuple[int, dict[str, float]]]


def build_dit(obs_dim: int, cfg: StitcherConfig) -> Denoiser:
    """The ε-network `cfg.denoiser` names (untrained), for windows of `obs_dim`-d states."""
    cond_dim = 2 * obs_dim if cfg.frame == "start" else 0
    if cfg.denoiser == "mlp":
        return MLPDenoiser(obs_dim, cfg.horizon, cfg.d_model, cfg.depth, cond_dim, cfg.input_fourier)
    return DiT1D(obs_dim, cfg.horizon, cfg.d_model, cfg.depth, cfg.heads, cfg.mlp_ratio, cond_dim, cfg.input_fourier)


def _window_starts(dataset: Dataset, cfg: StitcherConfig, span: int, prefix: str) -> np.ndarray:
    """The first rows of the `span`-row windows training draws from: all of them, or with `min_xy_displacement`
    those that move at least that far in xy (an error if some exist and none does)."""
    starts = dataset.window_starts(span)
    if cfg.min_xy_displacement > 0 and len(starts):
        moved = dataset.window_displacement(starts, span) >= cfg.min_xy_displacement
        if not moved.any():
            raise ValueError(
                f"no {span}-row window moves >= {cfg.min_xy_displacement} in xy: lower {prefix}.min_xy_displacement"
            )
        starts = starts[moved]
    return starts


def train_stitcher(
    dataset: Dataset,
    normalizer: Normalizer,
    cfg: StitcherConfig,
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    stride: int | Sequence[int] = 1,
    prefix: str = "stitcher",
    device: DeviceLike = None,
    snapshot_steps: Sequence[int] = (),
    on_snapshot: Callable[[int, StitcherModel], None] | None = None,
    resume: Resume | None = None,
) -> StitcherResult:
    """Train on windows of H states `stride` rows apart ((H-1)·stride + 1 rows of one episode each); the
    stitcher uses stride 1, the Hierarchical Diffuser's high level uses stride 25 (subgoals). With several
    strides, each batch is drawn at one of them (uniformly, among those some episode is long enough for), so the
    model learns windows that span more of an episode; one stride draws exactly what the int does.

    Windows, times and noise are drawn on the CPU and moved to `device`; the frame scale and the bounds are
    computed on the CPU copy of the data, so they are the same on every device. At each step of
    `snapshot_steps`, `on_snapshot(step, model)` gets a copy of the EMA model as it stands then (a learning curve
    within one run; the learning-rate schedule is still the one of `cfg.steps`); the training draws are unchanged.
    `resume`: the loop's state is kept as stage `prefix` (`scots_core.resume`)."""
    dev = resolve_device(device)
    retain_freed_memory()
    torch.manual_seed(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xD1F]))
    strides = [stride] if isinstance(stride, int) else sorted({int(s) for s in stride})
    if not strides or strides[0] < 1:
        raise ValueError(f"{prefix}: strides must be >= 1, got {stride}")
    windows = [(s, _window_starts(dataset, cfg, (cfg.horizon - 1) * s + 1, prefix)) for s in strides]
    windows = [(s, w) for s, w in windows if len(w)]  # a longer stride may fit no episode: it is left out
    if not windows:
        span = (cfg.horizon - 1) * strides[0] + 1
        raise ValueError(f"no episode has {span} rows: lower {prefix}.horizon")
    starts = windows[0][1]
    obs = torch.from_numpy(normalizer.normalize(dataset.observations))
    offsets = torch.arange(cfg.horizon) * windows[0][0]
    frame = None
    if cfg.frame == "start":  # fitted on up to 20k windows drawn from their own stream (training draws unchanged)
        probe = np.random.default_rng(np.random.SeedSequence([seed, 0xF4A])).choice(starts, min(len(starts), 20_000))
        probe_windows = obs[torch.from_numpy(probe)[:, None] + offsets]
        frame = StartFrame.fit(probe_windows)
    model = build_dit(dataset.obs_dim, cfg).to(dev)  # initialised on the CPU
    ema = copy.deepcopy(model).requires_grad_(False).eval()
    obs_dev = obs.to(dev)
    offsets_dev = [(torch.arange(cfg.horizon) * s).to(dev) for s, _ in windows]
    frame_dev = None if frame is None else StartFrame(frame.scale.to(dev))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1))
    log = TrainLog(cfg.log_every, cfg.steps, on_log)
    support = (
        XYSupport.fit(dataset.observations, cfg.support_resolution, cfg.support_dims, cfg.support_quantile)
        if cfg.support_resolution
        else None
    )

    def finish(denoiser: Denoiser) -> StitcherModel:
        """The sampling model around trained EMA weights: normaliser, bounds, frame and support."""
        if frame is None:
            bounds = (obs.min(0).values.numpy(), obs.max(0).values.numpy())
            return StitcherModel(denoiser, normalizer, cfg, bounds, support=support)
        r, _ = frame.encode(probe_windows)
        bounds = (r.amin((0, 1)).numpy(), r.amax((0, 1)).numpy())
        offsets_box = offset_bounds(r) if cfg.clip_offsets else None
        return StitcherModel(denoiser, normalizer, cfg, bounds, frame.scale.numpy(), support, offsets_box)

    snapshot_at = {int(s) for s in snapshot_steps}
    if bad := sorted(s for s in snapshot_at if not 1 <= s <= cfg.steps):
        raise ValueError(f"{prefix}: snapshot steps {bad} lie outside 1..{cfg.steps}")
    key = state_key(
        stage=prefix, cfg=cfg.model_dump(mode="json"), seed=seed, strides=strides, data=data_fingerprint(obs.numpy())
    )
    parts = {"model": model, "ema": ema, "opt": opt, "sched": sched}
    state = StageState(resume, prefix, key, rng, dev, parts, log.rows)
    model.train()
    for step in range(state.restore(), cfg.steps + 1):
        k = int(rng.integers(len(windows))) if len(windows) > 1 else 0  # one stride: the int's draws, unchanged
        rows = to_tensor(rng.choice(windows[k][1], size=cfg.batch_size), dev)[:, None] + offsets_dev[k]
        x0 = obs_dev[rows]
        # a share below 1 draws one uniform per batch first; at 1 the draws are the paper's exactly
        if cfg.mask_strategy and (cfg.mask_fraction >= 1.0 or rng.random() < cfg.mask_fraction):
            x0 = apply_mask_strategy(x0, int(rng.integers(cfg.horizon - 1)))
        cond = None
        if frame_dev is not None:
            x0, cond = frame_dev.encode(x0)
        t = to_tensor(rng.uniform(T_MIN, 1.0, size=cfg.batch_size).astype(np.float32), dev)
        eps = to_tensor(rng.standard_normal(tuple(x0.shape)).astype(np.float32), dev)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            loss = diffusion_loss(model, x0, t, eps, cond)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        polyak_(model.parameters(), ema.parameters(), 1 - cfg.ema)
        if log.due(step):
            log.add(step, {f"{prefix}/loss": float(loss.detach()), f"{prefix}/lr": float(sched.get_last_lr()[0])})
        if on_snapshot is not None and step in snapshot_at:
            on_snapshot(step, finish(copy.deepcopy(ema)))
        state.after(step, cfg.steps)
    return StitcherResult(finish(ema), log.rows)
