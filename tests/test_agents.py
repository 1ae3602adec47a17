"""Agent losses against hand computations on tiny batches; goal sampling; gradient isolation; configs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from scots_core.agents import GoalSampler, agent_config
from scots_core.agents.common import GaussianActor
from scots_core.agents.crl import CRL
from scots_core.agents.gcbc import GCBC
from scots_core.agents.gciql import GCIQL
from scots_core.agents.hiql import HIQL, length_normalize
from scots_core.agents.qrl import IQE, QRL, interval_union_length
from scots_core.agents.registry import build_agent
from scots_core.datasets import Dataset
from scots_core.errors import UnknownNameError

TINY = {"hidden": (8,), "batch_size": 5, "steps": 3}


def _batch(obs_dim: int = 2, b: int = 5, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    success = torch.tensor([1.0, 0, 0, 1, 0])[:b]
    return {
        "observations": r(b, obs_dim),
        "actions": torch.rand(b, 2, generator=g) * 2 - 1,
        "next_observations": r(b, obs_dim),
        "value_goals": r(b, obs_dim),
        "rewards": success - 1,
        "masks": 1 - success,
        "actor_goals": r(b, obs_dim),
        "low_goals": r(b, obs_dim),
        "high_targets": r(b, obs_dim),
    }


def _make(name: str, **over):
    torch.manual_seed(0)
    cfg = agent_config(name, "smoke", None, {**TINY, **over})
    return build_agent(cfg, 2, 2), cfg


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy()


def _log_normal(a: np.ndarray, mu: np.ndarray) -> float:
    return float(-0.5 * np.sum((a - mu) ** 2) - 0.5 * len(a) * math.log(2 * math.pi))


def _expectile(adv: float, diff: float, xi: float) -> float:
    return (xi if adv >= 0 else 1 - xi) * diff**2


def test_gaussian_log_prob_matches_torch_normal():
    mean, a = torch.randn(7, 3), torch.randn(7, 3)
    ref = torch.distributions.Normal(mean, 1.0).log_prob(a).sum(-1)
    assert torch.allclose(GaussianActor.log_prob(mean, a), ref, atol=1e-6)


def test_gcbc_loss_is_negative_log_likelihood():
    agent, _ = _make("gcbc")
    assert isinstance(agent, GCBC)
    b = _batch()
    loss, _ = agent.loss(b)
    loss = loss.detach()
    mu = _np(agent.actor(torch.cat([b["observations"], b["actor_goals"]], -1)))
    a = _np(b["actions"])
    ref = -np.mean([_log_normal(a[i], mu[i]) for i in range(5)])
    assert float(loss) == pytest.approx(ref, rel=1e-5)


def test_gciql_loss_by_hand():
    agent, _cfg = _make("gciql", alpha=0.7, expectile=0.9, discount=0.9)
    assert isinstance(agent, GCIQL)
    with torch.no_grad():  # make the target twins differ from the online twins
        for p in agent.target_critic.parameters():
            p.add_(0.3 * torch.randn_like(p))
    b = _batch()
    loss, info = agent.loss(b)
    s, a, s2, g, ga = (
        _np(b[k]) for k in ("observations", "actions", "next_observations", "value_goals", "actor_goals")
    )
    r, m = _np(b["rewards"]), _np(b["masks"])

    def V(x, y):
        return _np(agent.value(torch.tensor(np.concatenate([x, y], -1), dtype=torch.float32)))[..., 0]

    def Q(net, x, y, u):
        return _np(net(torch.tensor(np.concatenate([x, y, u], -1), dtype=torch.float32)))[..., 0]

    v, qt = V(s, g), Q(agent.target_critic, s, g, a)
    value = np.mean([_expectile(qt[:, i].min() - v[i], qt[:, i].min() - v[i], 0.9) for i in range(5)])
    y = r + 0.9 * m * V(s2, g)
    q = Q(agent.critic, s, g, a)
    critic = sum(np.mean((q[k] - y) ** 2) for k in range(2))
    mu = _np(agent.actor(torch.tensor(np.concatenate([s, ga], -1), dtype=torch.float32)))
    qpi = Q(agent.critic, s, ga, np.clip(mu, -1, 1)).min(0)
    actor = -qpi.mean() / np.abs(qpi).mean() - 0.7 * np.mean([_log_normal(a[i], mu[i]) for i in range(5)])
    assert info["value/loss"] == pytest.approx(value, rel=1e-4)
    assert info["critic/loss"] == pytest.approx(critic, rel=1e-4)
    assert info["actor/loss"] == pytest.approx(actor, rel=1e-4)
    assert float(loss) == pytest.approx(value + critic + actor, rel=1e-4)


@pytest.mark.parametrize("name", ["gciql", "crl"])
def test_actor_loss_sends_no_gradient_into_the_critic(name):
    """The critic's gradient from the total loss equals its gradient from its own loss alone."""
    agent, _ = _make(name)
    b = _batch()
    loss, _ = agent.loss(b)
    loss.backward()
    critic = agent.critic if name == "gciql" else agent.sa_encoder
    full = [p.grad.clone() for p in critic.parameters()]
    agent.zero_grad()
    # recompute the pure critic loss through the graph and compare gradients
    if name == "gciql":
        s, a, g = b["observations"], b["actions"], b["value_goals"]
        with torch.no_grad():
            y = b["rewards"] + agent.cfg.discount * b["masks"] * agent.v(b["next_observations"], g)
        ((agent.q(agent.critic, s, g, a) - y) ** 2).mean(-1).sum().backward()
    else:
        logits = agent.logits(b["observations"], b["actions"], b["value_goals"])
        torch.nn.functional.binary_cross_entropy_with_logits(logits, torch.eye(5).expand_as(logits)).backward()
    for f, p in zip(full, critic.parameters(), strict=True):
        assert torch.allclose(f, p.grad, atol=1e-6)


def test_hiql_loss_by_hand():
    agent, _cfg = _make("hiql", alpha=2.0, expectile=0.7, discount=0.9, rep_dim=3)
    assert isinstance(agent, HIQL)
    with torch.no_grad():
        for p in agent.target_value.parameters():
            p.add_(0.3 * torch.randn_like(p))
    b = _batch()
    _, info = agent.loss(b)
    s, a, s2, g = (_np(b[k]) for k in ("observations", "actions", "next_observations", "value_goals"))
    w, ga, t = (_np(b[k]) for k in ("low_goals", "actor_goals", "high_targets"))
    r, m = _np(b["rewards"]), _np(b["masks"])

    def T(x):
        return torch.tensor(x, dtype=torch.float32)

    def V(net, x, y):
        return _np(net(T(x), T(y)))  # [2, B]

    def rep(x, y):
        z = _np(agent.value.rep.mlp(T(np.concatenate([x, y], -1))))
        return z / np.linalg.norm(z, axis=-1, keepdims=True) * math.sqrt(3)

    tv, tn = V(agent.target_value, s, g), V(agent.target_value, s2, g)
    v = V(agent.value, s, g)
    value = 0.0
    for k in range(2):
        value += np.mean(
            [
                _expectile(
                    r[i] + 0.9 * m[i] * tn[:, i].min() - tv[:, i].mean(), r[i] + 0.9 * m[i] * tn[k, i] - v[k, i], 0.7
                )
                for i in range(5)
            ]
        )
    low_adv = V(agent.value, s2, w).mean(0) - V(agent.value, s, w).mean(0)
    mu_l = _np(agent.low_actor(T(np.concatenate([s, rep(s, w)], -1))))
    low = -np.mean([min(math.exp(2.0 * low_adv[i]), 100) * _log_normal(a[i], mu_l[i]) for i in range(5)])
    high_adv = V(agent.value, t, ga).mean(0) - V(agent.value, s, ga).mean(0)
    mu_h = _np(agent.high_actor(T(np.concatenate([s, ga], -1))))
    target = rep(s, t)
    high = -np.mean([min(math.exp(2.0 * high_adv[i]), 100) * _log_normal(target[i], mu_h[i]) for i in range(5)])
    assert info["value/loss"] == pytest.approx(value, rel=1e-4)
    assert info["low_actor/loss"] == pytest.approx(low, rel=1e-4)
    assert info["high_actor/loss"] == pytest.approx(high, rel=1e-4)


def test_hiql_goal_representation_has_norm_sqrt_dim():
    z = length_normalize(torch.randn(6, 10) * 5)
    assert torch.allclose(z.norm(dim=-1), torch.full((6,), math.sqrt(10)), atol=1e-5)


def test_crl_loss_by_hand():
    agent, _ = _make("crl", alpha=0.4, latent_dim=4)
    assert isinstance(agent, CRL)
    b = _batch()
    _, info = agent.loss(b)
    s, a, g, ga = (_np(b[k]) for k in ("observations", "actions", "value_goals", "actor_goals"))

    def T(x):
        return torch.tensor(x, dtype=torch.float32)

    phi = _np(agent.sa_encoder(T(np.concatenate([s, a], -1))))  # [2, B, 4]
    psi = _np(agent.g_encoder(T(g)))
    total = 0.0
    for k in range(2):
        for i in range(5):
            for j in range(5):
                logit = phi[k, i] @ psi[k, j] / 2.0  # sqrt(latent_dim = 4)
                p = 1 / (1 + math.exp(-logit))
                total += -math.log(p) if i == j else -math.log(1 - p)
    assert info["critic/loss"] == pytest.approx(total / 50, rel=1e-4)
    mu = _np(agent.actor(T(np.concatenate([s, ga], -1))))
    phi_pi = _np(agent.sa_encoder(T(np.concatenate([s, np.clip(mu, -1, 1)], -1))))
    psi_g = _np(agent.g_encoder(T(ga)))
    logq = (np.einsum("kbd,kbd->kb", phi_pi, psi_g) / 2.0).min(0)
    actor = -logq.mean() / np.abs(logq).mean() - 0.4 * np.mean([_log_normal(a[i], mu[i]) for i in range(5)])
    assert info["actor/loss"] == pytest.approx(actor, rel=1e-4)


def _union_brute(x: np.ndarray, y: np.ndarray) -> float:
    ivs = sorted((lo, max(lo, hi)) for lo, hi in zip(x, y, strict=True))
    total, cur_lo, cur_hi = 0.0, None, None
    for lo, hi in ivs:
        if cur_hi is None or lo > cur_hi:
            if cur_hi is not None:
                total += cur_hi - cur_lo
            cur_lo, cur_hi = lo, hi
        else:
            cur_hi = max(cur_hi, hi)
    return total + (cur_hi - cur_lo if cur_hi is not None else 0.0)


def test_interval_union_length_matches_a_merge():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(50, 7)), rng.normal(size=(50, 7))
    got = interval_union_length(torch.tensor(x), torch.tensor(y)).numpy()
    assert np.allclose(got, [_union_brute(a, b) for a, b in zip(x, y, strict=True)], atol=1e-12)
    # a worked case: [0, 2] ∪ [1, 3] ∪ [5, 5] ∪ [4, 6] has length 3 + 2 = 5
    assert float(interval_union_length(torch.tensor([[0.0, 1, 5, 4]]), torch.tensor([[2.0, 3, 0, 6]]))) == 5.0


def test_iqe_is_a_quasimetric():
    torch.manual_seed(0)
    iqe = IQE(12, 3)
    x, y, z = (torch.randn(200, 12, dtype=torch.float64) for _ in range(3))
    assert torch.all(iqe(x, x) == 0)
    assert torch.all(iqe(x, z) <= iqe(x, y) + iqe(y, z) + 1e-9)
    assert not torch.allclose(iqe(x, y), iqe(y, x))  # asymmetric in general


def test_qrl_loss_by_hand():
    agent, _ = _make("qrl", alpha=0.2, latent_dim=6, components=2, eps=0.05)
    assert isinstance(agent, QRL)
    with torch.no_grad():
        agent.raw_lam.fill_(0.4)
    b = _batch()
    loss, info = agent.loss(b)
    s, s2, g = (b[k] for k in ("observations", "next_observations", "value_goals"))
    zs, z2, zg = (_np(agent.encoder(x)) for x in (s, s2, g))
    w = 1 / (1 + math.exp(-float(agent.metric.raw_weight)))

    def d(x, y):
        comps = [_union_brute(x[c * 3 : (c + 1) * 3], y[c * 3 : (c + 1) * 3]) for c in range(2)]
        return w * max(comps) + (1 - w) * np.mean(comps)

    d_neg = np.array([d(zs[i], zg[i]) for i in range(5)])
    d_pos = np.array([d(zs[i], z2[i]) for i in range(5)])
    dist = np.mean(100 * np.log1p(np.exp(5 - d_neg / 100)))
    c = np.mean(np.maximum(d_pos - 1, 0) ** 2) - 0.05**2
    assert info["value/dist_loss"] == pytest.approx(dist, rel=1e-5)
    assert info["value/constraint"] == pytest.approx(c, rel=1e-4, abs=1e-7)
    assert info["value/lambda"] == pytest.approx(math.log1p(math.exp(0.4)), rel=1e-6)
    a, ga = b["actions"], b["actor_goals"]
    pred = zs + _np(agent.dynamics(torch.cat([agent.encoder(s), a], -1)))
    dyn = np.mean([d(pred[i], z2[i]) + d(z2[i], pred[i]) for i in range(5)])
    assert info["dynamics/loss"] == pytest.approx(dyn, rel=1e-4)
    mu = _np(agent.actor(torch.cat([s, ga], -1)))
    z_ga = _np(agent.encoder(ga))
    mu_t = torch.tensor(np.clip(mu, -1, 1), dtype=torch.float32)
    pred_pi = zs + _np(agent.dynamics(torch.cat([agent.encoder(s), mu_t], -1)))
    q = -np.array([d(pred_pi[i], z_ga[i]) for i in range(5)])
    actor = -q.mean() / np.abs(q).mean() - 0.2 * np.mean([_log_normal(_np(a)[i], mu[i]) for i in range(5)])
    assert info["actor/loss"] == pytest.approx(actor, rel=1e-4)
    total = dist + dyn + actor  # the λ terms cancel in value (stopgrad(λ)·c - λ·stopgrad(c) = 0)
    assert float(loss.detach()) == pytest.approx(total, rel=1e-4)


def test_qrl_lambda_rises_when_the_constraint_is_violated():
    agent, _ = _make("qrl", latent_dim=6, components=2)
    b = _batch()
    with torch.no_grad():
        b["next_observations"] = b["observations"] + 50.0  # far apart: d(s, s') >> 1
    loss, info = agent.loss(b)
    assert info["value/constraint"] > 0
    loss.backward()
    assert agent.raw_lam.grad is not None and float(agent.raw_lam.grad) < 0  # gradient descent raises λ


def _corridor_dataset(lengths: tuple[int, ...] = (30, 50)) -> Dataset:
    obs, terms = [], []
    for k, n in enumerate(lengths):
        obs.append(np.stack([np.arange(n), np.full(n, k)], -1))  # x = time, y = trajectory
        t = np.zeros(n, bool)
        t[-1] = True
        terms.append(t)
    o = np.concatenate(obs).astype(np.float32)
    return Dataset(o, np.zeros_like(o), np.concatenate(terms))


def test_goal_sampler_mixture_and_ranges():
    sampler = GoalSampler.from_dataset(_corridor_dataset())
    rng = np.random.default_rng(0)
    idx = rng.integers(len(sampler), size=40_000)
    final = sampler.final_index[idx]
    g = sampler.goals(rng, idx, 0.2, 0.5, 0.3, geom=True, discount=0.9)
    # the current state with p_cur, plus future goals clipped at a last transition, plus random hits
    expected = 0.2 + 0.5 * np.mean(idx == final) + 0.3 / len(sampler)
    assert np.mean(g == idx) == pytest.approx(expected, abs=0.008)
    same = (g > idx) & (g <= final)
    # future goals are in the same trajectory; geometric offsets average 1/(1-γ) = 10 before clipping
    assert np.mean(same) > 0.45
    g_uniform = sampler.goals(rng, idx, 0.0, 1.0, 0.0, geom=False, discount=0.9)
    ok = final > idx
    assert np.all(g_uniform[ok] > idx[ok]) and np.all(g_uniform <= final)
    # uniform over idx+1 .. final: the mean offset is (final - idx + 1) / 2
    assert np.mean(g_uniform[ok] - idx[ok]) == pytest.approx(np.mean((final[ok] - idx[ok] + 1) / 2), rel=0.02)
    geo = sampler.goals(rng, np.zeros(40_000, np.int64), 0.0, 1.0, 0.0, geom=True, discount=0.9)
    assert np.mean(np.minimum(geo, 28)) == pytest.approx(np.mean(np.minimum(rng.geometric(0.1, 40_000), 28)), rel=0.03)


def test_goal_sampler_rewards_and_hiql_targets():
    sampler = GoalSampler.from_dataset(_corridor_dataset())
    cfg = agent_config("hiql", "smoke", None, {"batch_size": 2000, "subgoal_steps": 5})
    b = sampler.sample(np.random.default_rng(1), cfg)
    same_state = np.all(b["value_goals"] == b["observations"], -1)
    assert np.array_equal(b["rewards"] == 0, same_state) and np.array_equal(b["masks"], 1 - same_state)
    step = b["low_goals"][:, 0] - b["observations"][:, 0]  # the corridor's x is the time index
    assert step.min() >= 0 and step.max() == 5
    ahead = b["high_targets"][:, 0] - b["observations"][:, 0]
    assert ahead.min() >= 0 and ahead.max() <= 5


def test_agent_config_applies_the_dataset_hyperparameters():
    stitch = agent_config("gciql", "paper", "runs/pointmaze-medium-stitch-v0-augmented.npz")
    assert stitch.alpha == 0.003 and stitch.actor_p_traj == 0.5 and stitch.actor_p_random == 0.5
    assert stitch.hidden == (512, 512, 512) and stitch.batch_size == 1024 and stitch.steps == 1_000_000
    assert agent_config("crl", "paper", "pointmaze-large-stitch-v0.npz").alpha == 0.03
    assert agent_config("qrl", "paper", "pointmaze-large-navigate-v0.npz").alpha == 0.0003
    assert agent_config("hiql", "paper", "pointmaze-giant-stitch-v0.npz").discount == 0.995
    hd = agent_config("hd", "paper", "pointmaze-giant-stitch-v0-augmented.npz")
    assert hd.high.horizon == 41 and hd.low.horizon == 26 and hd.controller.alpha == 0.003
    assert agent_config("gciql", "paper", "pointmaze-medium-stitch-v0.npz", {"alpha": 0.1}).alpha == 0.1


def test_agent_config_rejects_unknown_names_and_fields():
    with pytest.raises(UnknownNameError, match="unknown agent 'sac'"):
        agent_config("sac")
    with pytest.raises(ValueError, match="bogus"):
        agent_config("gciql", "smoke", None, {"bogus": 1})
    with pytest.raises(ValueError, match="unknown profile"):
        agent_config("gciql", "huge")  # type: ignore[arg-type]
