from __future__ import annotations

import numpy as np
import pytest

from scots_core.config import StitchConfig
from scots_core.datasets import Dataset
from scots_core.stitching import (
    FaissFlatIndex,
    WindowPool,
    build_pool,
    compose,
    gated_candidates,
    make_index,
    novelty,
    score_candidates,
    standardise,
    stitch_chunk,
)


def test_standardise_and_score_by_hand():
    p = np.array([[1.0, 2.0, 3.0], [5.0, 5.0, 5.0]])
    z = standardise(p)
    np.testing.assert_allclose(z[0], [-1.224744871, 0.0, 1.224744871])
    np.testing.assert_array_equal(z[1], [0.0, 0.0, 0.0])  # std < 1e-8 -> zeros
    s = score_candidates(p, np.array([[3.0, 2.0, 1.0], [0.0, 1.0, 0.0]]), alpha=1.0, beta=2.0)
    np.testing.assert_allclose(s[0], [1.224744871, 0.0, -1.224744871])


def test_standardise_and_score_over_the_allowed_candidates_only():
    x = np.array([[1.0, 2.0, 3.0, 100.0]])
    mask = np.array([[True, True, True, False]])
    np.testing.assert_allclose(standardise(x, mask), [[-1.224744871, 0.0, 1.224744871, 0.0]])  # 100 ignored
    s = score_candidates(x, -x, alpha=1.0, beta=0.5, mask=mask)
    np.testing.assert_allclose(s[0, :3], 0.5 * np.array([-1.224744871, 0.0, 1.224744871]))
    assert s[0, 3] == -np.inf
    np.testing.assert_array_equal(standardise(x, np.ones_like(mask)), standardise(x))  # all allowed: as before


def _blind_phi_pool(seed: int = 0) -> tuple[WindowPool, Dataset]:
    """Random walks whose third coordinate is noise; φ sees mostly that noise, barely the xy: its nearest
    windows start anywhere in xy (antmaze's φ on the 29-d state, in miniature)."""
    rng = np.random.default_rng(seed)
    ep, length = 40, 50
    xy = np.cumsum(rng.normal(0, 0.2, size=(ep, length, 2)), axis=1)
    noise = rng.normal(0, 1.0, size=(ep, length, 1))
    obs = np.concatenate([xy, noise], axis=2).reshape(-1, 3).astype(np.float32)
    terminals = np.zeros(len(obs), bool)
    terminals[length - 1 :: length] = True
    ds = Dataset(observations=obs, actions=np.zeros((len(obs), 2), np.float32), terminals=terminals)
    cfg = StitchConfig(min_xy_displacement=0.0)
    pool = build_pool(ds, lambda x: x * np.array([0.05, 0.05, 1.0], np.float32), 6, cfg, seed=0)
    return pool, ds


def test_the_junction_gap_gate_keeps_every_junction_within_the_gap_or_takes_the_nearest():
    pool, _ = _blind_phi_pool()
    index = make_index("faiss", pool.phi_first, margin=0)
    gap_of = lambda prev_end, w: float(np.linalg.norm(pool.observations[pool.starts[w], :2] - prev_end))  # noqa: E731
    off = StitchConfig(min_xy_displacement=0.0, segments=8, k_neighbours=5, rerank_margin=0)
    on = off.model_copy(update={"max_junction_gap": 0.3, "gap_candidates": 8})
    res_off = stitch_chunk(pool, index, off, 3, 0, 20)
    res_on = stitch_chunk(pool, index, on, 3, 0, 20)
    assert "stitch/gap_fallbacks" in res_on.info and "stitch/gap_fallbacks" not in res_off.info

    def gaps(res: object) -> list[float]:
        out = []
        for r in range(20):
            end = pool.observations[pool.starts[res.initial_window[r]], :2]  # type: ignore[attr-defined]
            for w in res.windows[r]:  # type: ignore[attr-defined]
                out.append(gap_of(end, w))
                end = pool.observations[pool.starts[w] + pool.horizon - 1, :2]
        return out

    g_off, g_on = np.array(gaps(res_off)), np.array(gaps(res_on))
    assert np.median(g_off) > 0.3  # φ alone picks windows that start away from the current end
    fallbacks = int(res_on.info["stitch/gap_fallbacks"])
    assert (g_on > 0.3).sum() == fallbacks < len(g_on) // 4  # only steps with no candidate inside jump
    # a fallback takes, of the gap_candidates x K nearest in φ, the one starting nearest in xy
    q = pool.phi_first[res_on.initial_window]
    here = pool.observations[pool.starts[res_on.initial_window], :2]
    cand, inside = gated_candidates(pool, index, q, here, on)
    wide = index.search(q, 5 * 8)
    wide_gap = np.linalg.norm(pool.observations[pool.starts[wide], :2] - here[:, None], axis=-1)
    for r in range(20):
        ok = wide_gap[r] <= 0.3
        if ok.any():  # the K nearest in φ among those inside, in φ order
            k = min(5, int(ok.sum()))
            np.testing.assert_array_equal(cand[r, :k], wide[r, ok][:k])
            assert inside[r, :k].all() and not inside[r, k:].any()
        else:
            assert cand[r, 0] == wide[r, np.argmin(wide_gap[r])] and not inside[r].any()


def test_novelty_is_mean_distance_to_k_nearest_visited():
    ends = np.array([[[0.0, 0.0], [10.0, 0.0]]])  # [B=1, K=2, d]
    memory = np.array([[[1.0, 0.0], [0.0, 2.0], [0.0, 5.0]]])  # [B=1, M=3, d]
    np.testing.assert_allclose(novelty(ends, memory, 2)[0, 0], (1 + 2) / 2)
    np.testing.assert_allclose(novelty(ends, memory, 30)[0, 0], (1 + 2 + 5) / 3)  # |V| < k_density: all of V
    np.testing.assert_allclose(novelty(ends, memory, 1)[0, 1], 9.0)


@pytest.mark.parametrize("backend", ["faiss", "kdtree"])
def test_knn_indexes_are_exact(backend):
    rng = np.random.default_rng(0)
    db = rng.normal(size=(2000, 8)).astype(np.float32)
    q = rng.normal(size=(50, 8)).astype(np.float32)
    got = make_index(backend, db, margin=5).search(q, 10)
    d = ((q[:, None, :].astype(np.float64) - db[None].astype(np.float64)) ** 2).sum(-1)
    np.testing.assert_array_equal(got, np.argsort(d, axis=1, kind="stable")[:, :10])
    # a query answered alone gets the same neighbours as inside a batch
    index = make_index(backend, db, margin=5)
    np.testing.assert_array_equal(index.search(q[7:8], 10), got[7:8])


def hand_pool() -> WindowPool:
    """Windows of H=3 on a line, embedding = identity: candidate set fully controlled by hand."""
    # window w: states (x_w, 0) -> (x_w + d_w / 2, 0) -> (x_w + d_w, 0)
    x = np.array([0.0, 0.1, -0.1, 0.05, 5.0, 5.1, 10.0, 10.2])
    d = np.array([5.0, -5.0, 3.0, 5.0, 5.0, 1.0, 2.0, -2.0])
    obs = np.stack([np.stack([x, x + d / 2, x + d], 1), np.zeros((8, 3))], axis=2).reshape(-1, 2)
    starts = np.arange(8) * 3
    return WindowPool(
        obs.astype(np.float32), starts, 3, obs[starts].astype(np.float32), obs[starts + 2].astype(np.float32)
    )


def test_chosen_candidate_maximises_the_score_on_a_hand_built_pool():
    pool = hand_pool()
    index = FaissFlatIndex(pool.phi_first, margin=0)
    cfg = StitchConfig(k_neighbours=4, k_density=30, alpha=1.0, beta=2.0, segments=1, rerank_margin=0)
    for seed in range(20):
        res = stitch_chunk(pool, index, cfg, seed, 0, 1)
        w0 = res.initial_window[0]
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5717C4, 0]))
        rng.integers(pool.size)
        z = rng.standard_normal(2)
        z /= np.linalg.norm(z)
        c = pool.phi_first[w0]
        cand = np.argsort(((pool.phi_first - c) ** 2).sum(1), kind="stable")[:4]
        prog = (pool.phi_last[cand] - pool.phi_first[cand]) @ z
        nov = np.linalg.norm(pool.phi_last[cand] - c, axis=1)  # V = {φ(c)}
        s = (prog - prog.mean()) / prog.std() + 2 * (nov - nov.mean()) / nov.std()
        assert res.windows[0, 0] == cand[np.argmax(s)]


def test_beta_zero_follows_the_direction():
    pool = hand_pool()
    index = FaissFlatIndex(pool.phi_first, margin=0)
    cfg = StitchConfig(k_neighbours=4, beta=0.0, segments=1, rerank_margin=0)
    for seed in range(10):
        res = stitch_chunk(pool, index, cfg, seed, 0, 1)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5717C4, 0]))
        rng.integers(pool.size)
        z = rng.standard_normal(2)
        chosen = res.windows[0, 0]
        progress = (pool.phi_last[chosen] - pool.phi_first[chosen]) @ z
        c = pool.phi_first[res.initial_window[0]]
        cand = np.argsort(((pool.phi_first - c) ** 2).sum(1), kind="stable")[:4]
        assert progress >= ((pool.phi_last[cand] - pool.phi_first[cand]) @ z).max() - 1e-9


def random_walk_dataset(episodes=30, length=60, seed=0) -> Dataset:
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, 0.3, size=(episodes, length, 2)) + np.array([0.1, 0.0])
    obs = np.cumsum(steps, axis=1).reshape(-1, 2).astype(np.float32)
    terminals = np.zeros(len(obs), bool)
    terminals[length - 1 :: length] = True
    return Dataset(observations=obs, actions=np.zeros_like(obs), terminals=terminals)


@pytest.mark.parametrize("backend", ["faiss", "kdtree"])
@pytest.mark.parametrize("memory", ["endpoints", "all_states"])
@pytest.mark.parametrize("space", ["latent", "raw"])
def test_any_chunking_gives_byte_identical_trajectories(memory, space, backend):
    ds = random_walk_dataset()
    proj = np.random.default_rng(1).normal(size=(2, 6)).astype(np.float32)

    def embed_fn(x):
        return np.tanh(x @ proj)

    cfg = StitchConfig(min_xy_displacement=0.5, segments=6, novelty_memory=memory, score_space=space)
    pool = build_pool(ds, embed_fn, 8, cfg, seed=0)
    index = make_index(backend, pool.phi_first, margin=cfg.rerank_margin)
    whole = stitch_chunk(pool, index, cfg, 7, 0, 24, embed_fn).windows
    parts = [stitch_chunk(pool, index, cfg, 7, a, b - a, embed_fn).windows for a, b in ((10, 24), (0, 1), (1, 10))]
    chunked = np.concatenate([parts[1], parts[2], parts[0]])
    assert compose(pool, whole).tobytes() == compose(pool, chunked).tobytes()
    assert len(np.unique(whole[:, -1])) > 5  # different directions -> different trajectories
    other = make_index("kdtree" if backend == "faiss" else "faiss", pool.phi_first, margin=cfg.rerank_margin)
    assert (stitch_chunk(pool, other, cfg, 7, 0, 24, embed_fn).windows == whole).all()  # backends agree


def test_compose_length_rule_and_junctions():
    pool = hand_pool()
    windows = np.array([[0, 4, 6]])
    traj = compose(pool, windows)
    assert traj.shape == (1, 3 + 2 * 2, 2)  # H + (N-1)(H-1)
    np.testing.assert_array_equal(traj[0, :3], pool.states(np.array(0), np.arange(3)))
    np.testing.assert_array_equal(traj[0, 3:5], pool.states(np.array(4), np.arange(1, 3)))
    assert StitchConfig().episode_steps // 25 == 40 and 26 + 39 * 25 == 1001


def test_pool_filters_by_xy_displacement():
    ds = random_walk_dataset()
    cfg = StitchConfig(min_xy_displacement=2.0, max_pool=100_000)
    pool = build_pool(ds, lambda x: x, 26, cfg, seed=0)
    disp = np.linalg.norm(pool.last[:, :2] - pool.first[:, :2], axis=1)
    assert (disp >= 2.0).all()
    all_starts = ds.window_starts(26)
    all_disp = np.linalg.norm(ds.observations[all_starts + 25] - ds.observations[all_starts], axis=1)
    assert pool.size == int((all_disp >= 2.0).sum()) and pool.candidates_total == len(all_starts)
    assert build_pool(ds, lambda x: x, 26, cfg.model_copy(update={"max_pool": 50}), seed=0).size == 50
