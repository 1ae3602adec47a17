from __future__ import annotations

import numpy as np
import torch

from scots_core.config import EmbedConfig
from scots_core.datasets import Dataset
from scots_core.embedding import GoalSampler, embed, expectile_weight, ivl_loss, train_embedding, value
from scots_core.nets import EnsembleMLP


def corridor(episodes=40, length=60, seed=0) -> Dataset:
    """A 1-D corridor: x advances ~0.2 per step from a random start, y stays near 0."""
    rng = np.random.default_rng(seed)
    obs = []
    for _ in range(episodes):
        x0 = rng.uniform(0, 4)
        x = x0 + 0.2 * np.arange(length) + rng.normal(0, 0.01, length)
        obs.append(np.stack([x, rng.normal(0, 0.01, length)], axis=1))
    obs = np.concatenate(obs).astype(np.float32)
    terminals = np.zeros(len(obs), bool)
    terminals[length - 1 :: length] = True
    return Dataset(observations=obs, actions=np.zeros_like(obs), terminals=terminals)


def test_value_and_expectile_weight_by_hand():
    a = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    b = torch.tensor([[3.0, 4.0], [1.0, 1.0]])
    np.testing.assert_allclose(value(a, b).numpy(), [-5.0, -1e-3], rtol=1e-6)  # sqrt(max(0, 1e-6))
    w = expectile_weight(torch.tensor([0.5, -0.5, 0.0]), 0.95)
    np.testing.assert_allclose(w.numpy(), [0.95, 0.05, 0.95], rtol=1e-6)


def test_ivl_loss_matches_a_hand_computation():
    torch.manual_seed(0)
    cfg = EmbedConfig(hidden=(4,), latent_dim=3, discount=0.9, expectile=0.8)
    online = EnsembleMLP(2, 2, cfg.hidden, cfg.latent_dim)
    target = EnsembleMLP(2, 2, cfg.hidden, cfg.latent_dim)
    batch = {
        "observations": torch.randn(5, 2),
        "next_observations": torch.randn(5, 2),
        "goals": torch.randn(5, 2),
        "rewards": torch.tensor([-1.0, -1.0, 0.0, -1.0, -1.0]),
        "masks": torch.tensor([1.0, 1.0, 0.0, 1.0, 1.0]),
    }
    loss, info = ivl_loss(online, target, batch, cfg)
    # by hand, member by member, with plain loops
    s, s2, g, r, m = (batch[k].numpy() for k in ("observations", "next_observations", "goals", "rewards", "masks"))
    members = [online.member(e) for e in range(2)]
    targets = [target.member(e) for e in range(2)]

    def v(net, x, y):
        with torch.no_grad():
            d = net(torch.from_numpy(x)).numpy() - net(torch.from_numpy(y)).numpy()
        return -np.sqrt(np.maximum((d**2).sum(-1), 1e-6))

    tv = np.stack([v(t, s, g) for t in targets])
    tvn = np.stack([v(t, s2, g) for t in targets])
    adv = r + 0.9 * m * tvn.min(0) - tv.mean(0)
    total = 0.0
    for e in range(2):
        q = r + 0.9 * m * tvn[e]
        w = np.where(adv >= 0, 0.8, 0.2)
        total += np.mean(w * (q - v(members[e], s, g)) ** 2)
    np.testing.assert_allclose(float(loss), total, rtol=1e-5)
    assert set(info) >= {"embed/loss", "embed/v_mean"}


def test_goal_sampler_geometric_future_and_success():
    ds = corridor(episodes=3, length=10)
    sampler = GoalSampler.from_dataset(ds)
    assert sampler.final_index.tolist()[:9] == [8] * 9  # 9 transitions per episode
    rng = np.random.default_rng(0)
    b = sampler.sample(rng, 4000, discount=0.5, p_traj=1.0, p_random=0.0)
    # with p_traj = 1 every goal is a later state of the same episode (or the clipped last one)
    assert (b["rewards"] <= 0).all()
    dx = (b["goals"][:, 0] - b["observations"][:, 0]) / 0.2
    assert (dx > -0.5).all()
    # offset k ~ Geometric(0.5): P(k = 1) = 0.5 among goals not clipped at the end
    unclipped = b["observations"][:, 0] < 1.0  # early states: episodes start in [0, 4), so only episode-start rows
    assert 0.35 < np.mean(np.round(dx[unclipped]) == 1) < 0.65


def test_phi_distance_grows_with_temporal_distance_on_a_corridor():
    ds = corridor()
    cfg = EmbedConfig(hidden=(64, 64), latent_dim=8, steps=600, batch_size=256, discount=0.95, log_every=100)
    res = train_embedding(ds, cfg, seed=0)
    traj = ds.episode(0)
    phi = embed(res.encoder, traj)
    # within the discount's horizon (1 / (1 - γ) = 20 steps) distance must rank like time
    dist = np.linalg.norm(phi[1:25] - phi[0], axis=1)
    ranks = np.argsort(np.argsort(dist))
    spearman = np.corrcoef(ranks, np.arange(len(ranks)))[0, 1]
    assert spearman > 0.95
    assert dist[20] > 3 * dist[1]
    losses = [info["embed/loss"] for _, info in res.history]
    assert losses[-1] < losses[0]
