"""Stage E: refinement (every H-state window regenerated with its endpoints fixed) and action labelling.

Windows sit at positions 0, H-1, 2(H-1), ... of each stitched trajectory; window n keeps states n(H-1) and
(n+1)(H-1) (the previous endpoint and the chosen segment's endpoint) and the stitcher resamples the H-2
states between them. Only the kNN-chosen endpoints survive from the original data. Windows are independent
given their endpoints, so they are batched across trajectories and positions. Trajectory i's sampling noise
comes from SeedSequence([seed, i]) alone.

With `unit_quaternion` (antmaze), the torso quaternion of every generated state is renormalised first; with
`clamp_to_support`, its support dims (antmaze: torso height, joint angles) are clamped into the support's range.
With `resample_invalid` = R > 0, a window with a state outside the stitcher's support (an xy square of the grid
no training state visits: inside a wall, across a corner; on antmaze also a torso height or joint angle outside
the data's range) is redrawn with fresh noise, attempt a drawing from
SeedSequence([seed, i, a]), up to R times; a window still outside keeps its stitched states (real data, so
valid, with the stitch's junction jump). Each window's fate depends on its own draws only, so chunking does not
change the output.
"""

from __future__ import annotations

import numpy as np

from scots_core.config import RefineConfig
from scots_core.datasets import Dataset, Normalizer
from scots_core.device import module_device, use_bf16
from scots_core.diffusion import StitcherModel
from scots_core.invdyn import InverseDynamics, label_actions


def _noise(seed: int, traj: int, attempt: int, shape: tuple[int, int, int]) -> np.ndarray:
    """Trajectory `traj`'s standard-normal draw for all its windows; attempt 0 is the first pass."""
    key = [seed, 0x2EF1, traj] if attempt == 0 else [seed, 0x2EF1, traj, attempt]
    return np.random.default_rng(np.random.SeedSequence(key)).standard_normal(shape).astype(np.float32)


def unit_quaternions(states: np.ndarray, dims: tuple[int, ...]) -> np.ndarray:
    """`states` [..., D] with the quaternion in `dims` scaled to unit norm (in place; returned)."""
    if dims:
        q = states[..., list(dims)]
        states[..., list(dims)] = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-8)
    return states


def _sample(
    stitcher: StitcherModel, firsts: np.ndarray, lasts: np.ndarray, noise: np.ndarray, cfg: RefineConfig
) -> np.ndarray:
    out = np.empty(noise.shape, dtype=np.float32)
    batch = cfg.batch_windows
    bf16 = use_bf16(cfg.bf16, module_device(stitcher.ema))
    for s in range(0, len(noise), batch):
        e = min(s + batch, len(noise))
        out[s:e] = stitcher.sample_with_noise(firsts[s:e], lasts[s:e], noise[s:e], bf16)
    if cfg.unit_quaternion:  # the interior only: the endpoints are data states, kept bit for bit
        unit_quaternions(out[:, 1:-1], cfg.unit_quaternion)
    sup = stitcher.support
    if cfg.clamp_to_support and sup is not None and sup.box_dims and sup.box_lo is not None:
        dims = list(sup.box_dims)
        inner = out[:, 1:-1]
        inner[..., dims] = np.clip(inner[..., dims], sup.box_lo, sup.box_hi).astype(np.float32)
    return out


def refine_trajectories(
    stitcher: StitcherModel,
    trajectories: np.ndarray,
    cfg: RefineConfig,
    seed: int,
    first: int,
    stats: dict[str, int] | None = None,
) -> np.ndarray:
    """[B, L, obs] stitched (trajectory ids first..first+B-1) -> refined [B, L, obs].

    `stats`, if given, receives the counts of windows, redrawn windows and windows left stitched."""
    b, length, d = trajectories.shape
    h = stitcher.cfg.horizon
    if (length - 1) % (h - 1):
        raise ValueError(f"trajectory length {length} is not 1 + n*(H-1) for H = {h}")
    support = stitcher.support
    if cfg.resample_invalid and support is None:
        raise ValueError(
            "refine.resample_invalid needs a stitcher saved with its xy support (stitcher.support_resolution > 0); "
            "retrain the stitcher or set refine.resample_invalid=0"
        )
    n_win = (length - 1) // (h - 1)
    bounds = np.arange(n_win + 1) * (h - 1)
    firsts = trajectories[:, bounds[:-1]].reshape(-1, d)  # [B*n_win, d], trajectory-major
    lasts = trajectories[:, bounds[1:]].reshape(-1, d)
    noise = np.concatenate([_noise(seed, first + i, 0, (n_win, h, d)) for i in range(b)])
    out = _sample(stitcher, firsts, lasts, noise, cfg)
    redrawn = left = 0
    if cfg.resample_invalid and support is not None:
        bad = np.flatnonzero(~support.contains_states(out[:, 1:-1]).all(axis=1))
        redrawn = len(bad)
        for attempt in range(1, cfg.resample_invalid + 1):
            if len(bad) == 0:
                break
            trajs = np.unique(bad // n_win)
            fresh = {int(t): _noise(seed, first + int(t), attempt, (n_win, h, d)) for t in trajs}
            draw = np.stack([fresh[int(w // n_win)][w % n_win] for w in bad])
            out[bad] = _sample(stitcher, firsts[bad], lasts[bad], draw, cfg)
            bad = bad[~support.contains_states(out[bad, 1:-1]).all(axis=1)]
        for w in bad:  # still outside: keep the stitched states of that window
            t, n = divmod(int(w), n_win)
            out[w] = trajectories[t, bounds[n] : bounds[n + 1] + 1]
        left = len(bad)
    if stats is not None:
        stats.update(windows=b * n_win, redrawn=redrawn, left_stitched=left)
    refined = trajectories.astype(np.float32, copy=True)
    windows = out.reshape(b, n_win, h, d)
    for n in range(n_win):
        refined[:, bounds[n] + 1 : bounds[n + 1]] = windows[:, n, 1:-1]
    return refined


def to_dataset(trajectories: np.ndarray, invdyn: InverseDynamics, normalizer: Normalizer) -> Dataset:
    """Label actions with inverse dynamics and flatten [B, L, obs] into an OGBench-format dataset."""
    b, length, d = trajectories.shape
    actions = label_actions(invdyn, normalizer, trajectories)
    terminals = np.zeros(b * length, dtype=bool)
    terminals[length - 1 :: length] = True
    return Dataset(
        observations=np.ascontiguousarray(trajectories.reshape(b * length, d), dtype=np.float32),
        actions=np.ascontiguousarray(actions.reshape(b * length, -1), dtype=np.float32),
        terminals=terminals,
    )
