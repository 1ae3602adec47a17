"""Stage D: directional + novelty-driven stitching, all trajectories of a chunk advancing in lockstep.

Pool: every H-state window of the dataset (random order) whose first and last xy are >= 2 apart, capped.
Per trajectory i (randomness from SeedSequence([seed, i]) only): an initial window w0 drawn uniformly (the
current endpoint c starts as its first state), a unit direction z ~ N(0, I) fixed for the whole trajectory,
and the visited memory V = {φ(c)}. Then N times:
    1. the K windows whose first-state embedding is nearest φ(c)           (exact L2 KNN, batched over i)
    2. progress  P_j = <φ(last_j) - φ(first_j), z>
    3. novelty   N_j = mean distance from φ(last_j) to its k_density nearest points of V
    4. S_j = α (P_j standardised over the K) + β (N_j standardised), argmax; c := last state of the choice;
       V gains φ(c) (`endpoints`, the authors' code) or every state of the choice (`all_states`, the paper)
The trajectory is the first chosen window (H states) followed by the others minus their first state:
H + (N-1)(H-1) states (1001 for N = 40, H = 26). `score_space="raw"` scores in observation space instead
(retrieval stays latent).

Chunk invariance: all embeddings of the pool are computed once; the faiss result (whose float32 GEMM path
may depend on the batch) is re-ranked per row in float64, and every score is a per-row float64 computation,
so trajectory i's output does not depend on which other trajectories share its chunk.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import faiss
import numpy as np

if TYPE_CHECKING:
    import torch

from scots_core.config import StitchConfig
from scots_core.datasets import Dataset

EmbedFn = Callable[[np.ndarray], np.ndarray]


@dataclass
class WindowPool:
    """The candidate windows of one dataset (raw units) and their first/last-state embeddings."""

    observations: np.ndarray  # [rows, obs] the source dataset's observations
    starts: np.ndarray  # [W] first row of each window
    horizon: int
    phi_first: np.ndarray  # [W, latent] float32
    phi_last: np.ndarray  # [W, latent] float32
    candidates_total: int = 0  # windows before the displacement filter

    @property
    def size(self) -> int:
        return len(self.starts)

    @property
    def first(self) -> np.ndarray:
        return self.observations[self.starts]

    @property
    def last(self) -> np.ndarray:
        return self.observations[self.starts + self.horizon - 1]

    def states(self, windows: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Observations of windows [...] at in-window offsets [O] -> [..., O, obs]."""
        return self.observations[self.starts[windows][..., None] + offsets]


def build_pool(dataset: Dataset, embed_fn: EmbedFn, horizon: int, cfg: StitchConfig, seed: int) -> WindowPool:
    starts = dataset.window_starts(horizon)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9001]))
    starts = starts[rng.permutation(len(starts))]
    obs = dataset.observations
    disp = dataset.window_displacement(starts, horizon)
    kept = starts[disp >= cfg.min_xy_displacement][: cfg.max_pool]
    if len(kept) < cfg.k_neighbours:
        raise ValueError(
            f"only {len(kept)} windows move >= {cfg.min_xy_displacement} in xy; need >= k_neighbours "
            f"({cfg.k_neighbours}): lower stitch.min_xy_displacement or give more data"
        )
    return WindowPool(
        observations=obs,
        starts=kept,
        horizon=horizon,
        phi_first=embed_fn(obs[kept]).astype(np.float32),
        phi_last=embed_fn(obs[kept + horizon - 1]).astype(np.float32),
        candidates_total=len(starts),
    )


class KnnIndex(Protocol):
    """Exact K nearest neighbours over a fixed database (replaceable by a GPU index)."""

    def search(self, queries: np.ndarray, k: int) -> np.ndarray:
        """Indices [nq, k] of the nearest database rows, nearest first."""
        ...


def faiss_gpu_available() -> bool:
    """faiss was built with GPU support and sees a GPU (faiss-cpu wheels have no `StandardGpuResources`)."""
    return hasattr(faiss, "StandardGpuResources") and faiss.get_num_gpus() > 0


class FaissFlatIndex:
    """faiss IndexFlatL2 (exact) + a float64 re-rank of the top k + margin, ties broken by index.

    `device` CUDA puts the flat index on that GPU where faiss has GPU support (`faiss_gpu_available`), else the
    CPU index is used; the float64 re-rank on the CPU makes both return the same neighbours unless two database
    rows sit exactly at the k + margin boundary in float32."""

    def __init__(
        self,
        database: np.ndarray,
        margin: int = 10,
        threads: int | None = None,
        device: torch.device | None = None,
    ):
        if threads is not None:
            faiss.omp_set_num_threads(threads)
        self.database = np.ascontiguousarray(database, dtype=np.float32)
        self.index = faiss.IndexFlatL2(self.database.shape[1])
        self.gpu_resources: Any = None
        if device is not None and device.type == "cuda" and faiss_gpu_available():
            self.gpu_resources = faiss.StandardGpuResources()  # kept alive as long as the index
            self.index = faiss.index_cpu_to_gpu(self.gpu_resources, device.index or 0, self.index)
        self.index.add(self.database)
        self.margin = margin

    def search(self, queries: np.ndarray, k: int) -> np.ndarray:
        k_wide = min(k + self.margin, self.index.ntotal)
        _, idx = self.index.search(np.ascontiguousarray(queries, dtype=np.float32), k_wide)
        diff = self.database[idx].astype(np.float64) - queries[:, None, :].astype(np.float64)
        dist = np.einsum("qkd,qkd->qk", diff, diff)
        order = np.lexsort((idx, dist), axis=-1)[:, :k]
        return np.take_along_axis(idx, order, axis=1)


class KDTreeIndex:
    """Exact KNN with a k-d tree (scipy cKDTree): same answers as the flat index (tested), but it prunes by
    the data's intrinsic dimension, which is ~2 for maze embeddings: ~50x faster per query than a flat scan
    on a 354k-window pool here. Each query is answered independently, so results do not depend on batching."""

    def __init__(self, database: np.ndarray, margin: int = 10, threads: int | None = None):
        from scipy.spatial import cKDTree

        self.database = np.ascontiguousarray(database, dtype=np.float64)
        self.tree = cKDTree(self.database, leafsize=32)
        self.margin = margin
        self.workers = threads or 1

    def search(self, queries: np.ndarray, k: int) -> np.ndarray:
        k_wide = min(k + self.margin, len(self.database))
        dist, idx = self.tree.query(np.asarray(queries, dtype=np.float64), k=k_wide, workers=self.workers)
        idx = np.asarray(idx, dtype=np.int64).reshape(len(queries), k_wide)
        dist = np.asarray(dist).reshape(len(queries), k_wide)
        order = np.lexsort((idx, dist), axis=-1)[:, :k]
        return np.take_along_axis(idx, order, axis=1)


def make_index(
    backend: str, database: np.ndarray, margin: int, threads: int | None = None, device: torch.device | None = None
) -> KnnIndex:
    """`device` CUDA: faiss builds a GPU index where it can (else the CPU one); the k-d tree is CPU-only."""
    if backend == "faiss":
        return FaissFlatIndex(database, margin, threads, device)
    if backend == "kdtree":
        return KDTreeIndex(database, margin, threads)
    raise ValueError(f"unknown knn backend '{backend}' (expected faiss or kdtree)")


def standardise(x: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per row over the last axis: (x - mean) / std, all zeros where std < 1e-8. With `mask` (same shape), the
    mean and std are those of the row's entries where it is True (the others come out 0)."""
    if mask is None:
        mean = x.mean(axis=-1, keepdims=True)
        std = x.std(axis=-1, keepdims=True)
        return np.where(std < 1e-8, 0.0, (x - mean) / np.where(std < 1e-8, 1.0, std))
    n = np.maximum(mask.sum(axis=-1, keepdims=True), 1)
    mean = np.where(mask, x, 0.0).sum(axis=-1, keepdims=True) / n
    std = np.sqrt(np.where(mask, (x - mean) ** 2, 0.0).sum(axis=-1, keepdims=True) / n)
    out = np.where(std < 1e-8, 0.0, (x - mean) / np.where(std < 1e-8, 1.0, std))
    return np.where(mask, out, 0.0)


def novelty(ends: np.ndarray, memory: np.ndarray, k_density: int) -> np.ndarray:
    """Mean distance from each candidate end [B, K, d] to its k_density nearest of memory [B, M, d].

    Squared distances as |e|² + |m|² - 2 e·m with one float64 matmul per row (no [B, K, M, d] temporary);
    each row is its own product, so a row's result does not depend on the others in the batch."""
    e = ends.astype(np.float64, copy=False)
    m = memory.astype(np.float64, copy=False)
    d2 = (e * e).sum(-1)[:, :, None] + (m * m).sum(-1)[:, None, :] - 2.0 * np.matmul(e, m.transpose(0, 2, 1))
    dist = np.sqrt(np.maximum(d2, 0.0))
    kd = min(k_density, memory.shape[1])
    if kd < memory.shape[1]:
        dist = np.partition(dist, kd - 1, axis=-1)[..., :kd]
    return dist.mean(axis=-1)


def score_candidates(
    progress: np.ndarray, novel: np.ndarray, alpha: float, beta: float, mask: np.ndarray | None = None
) -> np.ndarray:
    """S = α·standardise(P) + β·standardise(N), [B, K]; with `mask`, standardised over the allowed candidates
    only and -inf elsewhere."""
    score = alpha * standardise(progress, mask) + beta * standardise(novel, mask)
    return score if mask is None else np.where(mask, score, -np.inf)


@dataclass
class StitchResult:
    """Chosen windows of trajectories [first, first + count) of one chunk."""

    first: int
    initial_window: np.ndarray  # [B] w0 (only its first state is used, as the first query)
    windows: np.ndarray  # [B, N] chosen pool windows, in order
    info: dict[str, float] = field(default_factory=dict)


def segments_for(cfg: StitchConfig, horizon: int) -> int:
    return cfg.segments if cfg.segments is not None else cfg.episode_steps // (horizon - 1)


def trajectory_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 0x5717C4, index]))


def stitch_chunk(
    pool: WindowPool,
    index: KnnIndex,
    cfg: StitchConfig,
    seed: int,
    first: int,
    count: int,
    embed_fn: EmbedFn | None = None,
) -> StitchResult:
    """Grow trajectories first..first+count-1 in lockstep: one KNN query and one score per step for all."""
    h, n_seg, b = pool.horizon, segments_for(cfg, pool.horizon), count
    latent = cfg.score_space == "latent"
    dim = pool.phi_first.shape[1] if latent else pool.observations.shape[1]
    w0 = np.empty(b, dtype=np.int64)
    z = np.empty((b, dim))
    for r in range(b):
        rng = trajectory_rng(seed, first + r)
        w0[r] = rng.integers(pool.size)
        v = rng.standard_normal(dim)
        z[r] = v / np.linalg.norm(v)
    beg_all = pool.phi_first if latent else pool.first
    end_all = pool.phi_last if latent else pool.last
    if cfg.novelty_memory == "all_states" and latent and embed_fn is None:
        raise ValueError("novelty_memory='all_states' in latent space needs embed_fn")

    per_step = 1 if cfg.novelty_memory == "endpoints" else h - 1
    memory = np.empty((b, 1 + n_seg * per_step, dim), dtype=np.float64)
    memory[:, 0] = beg_all[w0]
    filled = 1
    query = pool.phi_first[w0]
    here = pool.observations[pool.starts[w0], :2]  # xy of each trajectory's current end (the gap gate's origin)
    chosen = np.empty((b, n_seg), dtype=np.int64)
    rows = np.arange(b)
    fallbacks = 0
    for n in range(n_seg):
        if cfg.max_junction_gap > 0:
            cand, inside = gated_candidates(pool, index, query, here, cfg)
        else:
            cand, inside = index.search(query, cfg.k_neighbours), None  # [B, K]
        end = end_all[cand]
        progress = np.einsum("bkd,bd->bk", end.astype(np.float64) - beg_all[cand], z)
        novel = novelty(end, memory[:, :filled], cfg.k_density)
        allowed = None
        if inside is not None:
            none = ~inside.any(axis=1)  # gated_candidates put the window starting nearest in xy first there
            fallbacks += int(none.sum())
            allowed = inside | (none[:, None] & (np.arange(cand.shape[1]) == 0))
        score = score_candidates(progress, novel, cfg.alpha, cfg.beta, allowed)
        pick = cand[rows, np.argmax(score, axis=1)]
        chosen[:, n] = pick
        query = pool.phi_last[pick]
        here = pool.observations[pool.starts[pick] + h - 1, :2]
        if cfg.novelty_memory == "endpoints":
            memory[:, filled] = end_all[pick]
        else:
            states = pool.states(pick, np.arange(1, h)).reshape(b * (h - 1), -1)
            memory[:, filled : filled + h - 1] = (embed_fn(states) if latent else states).reshape(b, h - 1, dim)  # type: ignore[misc]
        filled += per_step
    info = {"stitch/steps": float(b * n_seg)}
    if cfg.max_junction_gap > 0:
        info["stitch/gap_fallbacks"] = float(fallbacks)  # steps where no candidate started within the gap
    return StitchResult(first=first, initial_window=w0, windows=chosen, info=info)


def gated_candidates(
    pool: WindowPool, index: KnnIndex, query: np.ndarray, here: np.ndarray, cfg: StitchConfig
) -> tuple[np.ndarray, np.ndarray]:
    """`stitch.max_junction_gap`: of the gap_candidates·K nearest windows in φ, the K nearest (in φ order) whose
    first state lies within the gap of `here` [B, 2] in xy, and a mask of which do, [B, K] each. A row with fewer
    than K inside is filled with the nearest in φ outside it; a row with none inside gets its candidates in xy
    order (the first is the window starting nearest, taken by the caller)."""
    k = cfg.k_neighbours
    wide = index.search(query, k * cfg.gap_candidates)  # [B, K'] nearest first
    gap = np.linalg.norm(pool.observations[pool.starts[wide], :2] - here[:, None, :], axis=-1)
    inside = gap <= cfg.max_junction_gap
    order = np.argsort(~inside, axis=1, kind="stable")  # inside first, each group in φ order
    none = ~inside.any(axis=1)
    order[none] = np.argsort(gap[none], axis=1, kind="stable")
    order = order[:, :k]
    return np.take_along_axis(wide, order, axis=1), np.take_along_axis(inside, order, axis=1)


def compose(pool: WindowPool, windows: np.ndarray) -> np.ndarray:
    """Unrefined trajectories [B, H + (N-1)(H-1), obs]: first window whole, then each minus its first state."""
    h = pool.horizon
    head = pool.states(windows[:, 0], np.arange(h))  # [B, H, obs]
    if windows.shape[1] == 1:
        return head
    tail = pool.states(windows[:, 1:], np.arange(1, h))  # [B, N-1, H-1, obs]
    return np.concatenate([head, tail.reshape(len(windows), -1, head.shape[-1])], axis=1)


def junction_rows(segments: int, horizon: int) -> np.ndarray:
    """Row offsets t (within one trajectory) where t -> t+1 crosses from one chosen window to the next."""
    return np.arange(1, segments) * (horizon - 1)
