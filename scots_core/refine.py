"""Stage E: refinement (every H-state window regenerated with its endpoints fixed) and action labelling.

Windows sit at positions 0, H-1, 2(H-1), ... of each stitched trajectory; window n keeps states n(H-1) and
(n+1)(H-1) (the previous endpoint and the chosen segment's endpoint) and the stitcher resamples the H-2
states between them. Only the kNN-chosen endpoints survive from the original data. Windows are independent
given their endpoints, so they are batched across trajectories and positions. Trajectory i's sampling noise
comes from SeedSequence([seed, i]) alone.

With `junction_horizon` = J (junction refinement), the refined windows are instead the J states centred on
each junction n(H-1), n = 1..N-1 (positions n(H-1) - (J-1)//2 ... n(H-1) + J-1-(J-1)//2), where the stitched
trajectory jumps from one chosen window into the next; both endpoints are the data's own states and the
stitcher, trained on J-state windows, resamples the J-2 between them. Every other state stays real data.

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


def refine_windows(length: int, segment_horizon: int, junction_horizon: int = 0) -> tuple[np.ndarray, int]:
    """(first position of every refined window, the window length) in a stitched trajectory of `length` states
    made of `segment_horizon`-state segments: every segment (junction_horizon 0), or the junction_horizon
    states centred on each junction between two segments."""
    h = segment_horizon
    if (length - 1) % (h - 1):
        raise ValueError(f"trajectory length {length} is not 1 + n*(H-1) for H = {h}")
    bounds = np.arange((length - 1) // (h - 1) + 1) * (h - 1)
    if not junction_horizon:
        return bounds[:-1], h
    if not 3 <= junction_horizon < h:
        raise ValueError(f"junction_horizon {junction_horizon} must lie in [3, H) for H = {h}")
    return bounds[1:-1] - (junction_horizon - 1) // 2, junction_horizon


def refine_trajectories(
    stitcher: StitcherModel,
    trajectories: np.ndarray,
    cfg: RefineConfig,
    seed: int,
    first: int,
    stats: dict[str, int] | None = None,
    segment_horizon: int | None = None,
) -> np.ndarray:
    """[B, L, obs] stitched (trajectory ids first..first+B-1) -> refined [B, L, obs].

    `segment_horizon` is the stitching's segment length (default: the stitcher's horizon, which it must be
    unless `cfg.junction_horizon` is set, and then the stitcher's horizon must be that). `stats`, if given,
    receives the counts of windows, redrawn windows and windows left stitched."""
    b, length, d = trajectories.shape
    starts, w = refine_windows(length, segment_horizon or stitcher.cfg.horizon, cfg.junction_horizon)
    if w != stitcher.cfg.horizon:
        raise ValueError(
            f"refinement needs {w}-state windows and this stitcher samples {stitcher.cfg.horizon}: train the "
            "stitcher at that horizon (refine.junction_horizon trains it on junction windows)"
        )
    support = stitcher.support
    if cfg.resample_invalid and support is None:
        raise ValueError(
            "refine.resample_invalid needs a stitcher saved with its xy support (stitcher.support_resolution > 0); "
            "retrain the stitcher or set refine.resample_invalid=0"
        )
    refined = trajectories.astype(np.float32, copy=True)
    n_win = len(starts)
    if n_win == 0:  # one segment and junction refinement: nothing to refine
        if stats is not None:
            stats.update(windows=0, redrawn=0, left_stitched=0)
        return refined
    firsts = trajectories[:, starts].reshape(-1, d)  # [B*n_win, d], trajectory-major
    lasts = trajectories[:, starts + w - 1].reshape(-1, d)
    noise = np.concatenate([_noise(seed, first + i, 0, (n_win, w, d)) for i in range(b)])
    out = _sample(stitcher, firsts, lasts, noise, cfg)
    redrawn = left = 0
    if cfg.resample_invalid and support is not None:
        bad = np.flatnonzero(~support.contains_states(out[:, 1:-1]).all(axis=1))
        redrawn = len(bad)
        for attempt in range(1, cfg.resample_invalid + 1):
            if len(bad) == 0:
                break
            trajs = np.unique(bad // n_win)
            fresh = {int(t): _noise(seed, first + int(t), attempt, (n_win, w, d)) for t in trajs}
            draw = np.stack([fresh[int(k // n_win)][k % n_win] for k in bad])
            out[bad] = _sample(stitcher, firsts[bad], lasts[bad], draw, cfg)
            bad = bad[~support.contains_states(out[bad, 1:-1]).all(axis=1)]
        for k in bad:  # still outside: keep the stitched states of that window
            t, n = divmod(int(k), n_win)
            out[k] = trajectories[t, starts[n] : starts[n] + w]
        left = len(bad)
    if stats is not None:
        stats.update(windows=b * n_win, redrawn=redrawn, left_stitched=left)
    windows = out.reshape(b, n_win, w, d)
    for n, s0 in enumerate(starts):
        refined[:, s0 + 1 : s0 + w - 1] = windows[:, n, 1:-1]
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
