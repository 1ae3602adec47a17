"""Stage E: refinement (every H-state window regenerated with its endpoints fixed) and action labelling.

Windows sit at positions 0, H-1, 2(H-1), ... of each stitched trajectory; window n keeps states n(H-1) and
(n+1)(H-1) (the previous endpoint and the chosen segment's endpoint) and the stitcher resamples the H-2
states between them. Only the kNN-chosen endpoints survive from the original data. Windows are independent
given their endpoints, so they are batched across trajectories and positions. Trajectory i's sampling noise
comes from SeedSequence([seed, i]) alone.
"""

from __future__ import annotations

import numpy as np

from scots_core.config import RefineConfig
from scots_core.datasets import Dataset, Normalizer
from scots_core.diffusion import StitcherModel
from scots_core.invdyn import InverseDynamics, label_actions


def refine_trajectories(
    stitcher: StitcherModel, trajectories: np.ndarray, cfg: RefineConfig, seed: int, first: int
) -> np.ndarray:
    """[B, L, obs] stitched (trajectory ids first..first+B-1) -> refined [B, L, obs]."""
    b, length, d = trajectories.shape
    h = stitcher.cfg.horizon
    if (length - 1) % (h - 1):
        raise ValueError(f"trajectory length {length} is not 1 + n*(H-1) for H = {h}")
    n_win = (length - 1) // (h - 1)
    bounds = np.arange(n_win + 1) * (h - 1)
    firsts = trajectories[:, bounds[:-1]].reshape(-1, d)  # [B*n_win, d], trajectory-major
    lasts = trajectories[:, bounds[1:]].reshape(-1, d)
    # noise: one [n_win, H, d] draw per trajectory from its own generator, so chunking does not matter
    noise = np.concatenate(
        [
            np.random.default_rng(np.random.SeedSequence([seed, 0x2EF1, first + i])).standard_normal((n_win, h, d))
            for i in range(b)
        ]
    ).astype(np.float32)
    out = np.empty((b * n_win, h, d), dtype=np.float32)
    for s in range(0, b * n_win, cfg.batch_windows):
        e = min(s + cfg.batch_windows, b * n_win)
        out[s:e] = stitcher.sample_with_noise(firsts[s:e], lasts[s:e], noise[s:e])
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
