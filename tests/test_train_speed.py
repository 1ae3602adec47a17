"""The fast training path computes what the straightforward one does: losses and gradients of every agent
against a direct formulation (separate forwards, requires_grad toggles, one sort per metric call), fused
Adam and the foreach Polyak update against their per-parameter loops, the frozen forwards, the unchanged
checkpoint layout, and bfloat16 autocast against float32 over a short run."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import resource

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from scots_core.agents import GoalSampler, agent_config, train_agent
from scots_core.agents.common import GaussianActor, awr_loss, ddpg_bc_loss, expectile_loss
from scots_core.agents.registry import build_agent
from scots_core.config import EmbedConfig, StitcherConfig
from scots_core.datasets import Dataset, Normalizer
from scots_core.diffusion import diffusion_loss, train_stitcher
from scots_core.embedding import train_embedding
from scots_core.nets import MLP, DiT1D, EnsembleMLP, polyak_, retain_freed_memory

SIZES = {"hidden": (32, 32), "batch_size": 16}
EXTRA = {"crl": {"latent_dim": 8}, "qrl": {"latent_dim": 8, "components": 2}, "hiql": {"rep_dim": 3}}


def _batch(b: int = 16, obs_dim: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    success = (torch.rand(b, generator=g) < 0.3).float()
    out = {k: torch.randn(b, obs_dim, generator=g) for k in ("observations", "next_observations", "value_goals")}
    out.update({k: torch.randn(b, obs_dim, generator=g) for k in ("actor_goals", "low_goals", "high_targets")})
    out.update(actions=torch.rand(b, 2, generator=g) * 2 - 1, rewards=success - 1, masks=1 - success)
    return out


def _agent(name: str, **over):
    torch.manual_seed(0)
    cfg = agent_config(name, "smoke", None, {**SIZES, **EXTRA.get(name, {}), **over})
    agent = build_agent(cfg, 3, 2)
    with torch.no_grad():  # targets that differ from the online nets, as after some training
        for p in agent.state_dict(keep_vars=True).values():
            if not p.requires_grad and p.is_floating_point():
                p.add_(0.2 * torch.randn_like(p))
    return agent


# ------------------------------------------------------------------ direct formulations (one forward per term)


def _set_grad(modules, flag: bool) -> None:
    for m in modules:
        m.requires_grad_(flag)


def ref_gciql(agent, b):
    s, a, s2, g, r, m = (
        b[k] for k in ("observations", "actions", "next_observations", "value_goals", "rewards", "masks")
    )
    with torch.no_grad():
        q_target = agent.target_critic(torch.cat([s, g, a], -1))[..., 0].min(0).values
    v = agent.value(torch.cat([s, g], -1))[..., 0]
    value_loss = expectile_loss(q_target - v, q_target - v, agent.cfg.expectile).mean()
    with torch.no_grad():
        y = r + agent.cfg.discount * m * agent.value(torch.cat([s2, g], -1))[..., 0]
    critic_loss = ((agent.critic(torch.cat([s, g, a], -1))[..., 0] - y) ** 2).mean(-1).sum()
    ga = b["actor_goals"]
    mean = agent.actor(torch.cat([s, ga], -1))
    _set_grad([agent.critic], False)
    q_pi = agent.critic(torch.cat([s, ga, mean.clamp(-1, 1)], -1))[..., 0].min(0).values
    _set_grad([agent.critic], True)
    actor_loss, _ = ddpg_bc_loss(q_pi, GaussianActor.log_prob(mean, a), agent.cfg.alpha)
    terms = {"value/loss": value_loss, "critic/loss": critic_loss, "actor/loss": actor_loss}
    return value_loss + critic_loss + actor_loss, terms


def ref_hiql(agent, b):
    s, a, s2, g, r, m = (
        b[k] for k in ("observations", "actions", "next_observations", "value_goals", "rewards", "masks")
    )
    cfg = agent.cfg
    with torch.no_grad():
        tv, tv_next = agent.target_value(s, g), agent.target_value(s2, g)
        adv = r + cfg.discount * m * tv_next.min(0).values - tv.mean(0)
        q = r + cfg.discount * m * tv_next
    v = agent.value(s, g)
    value_loss = expectile_loss(adv, q - v, cfg.expectile).mean(-1).sum()
    w, ga, t = b["low_goals"], b["actor_goals"], b["high_targets"]
    with torch.no_grad():
        low_adv = agent.value(s2, w).mean(0) - agent.value(s, w).mean(0)
        high_adv = agent.value(t, ga).mean(0) - agent.value(s, ga).mean(0)
        w_rep, t_rep = agent.value.rep(s, w), agent.value.rep(s, t)
    low_loss, _ = awr_loss(low_adv, GaussianActor.log_prob(agent.low_actor(torch.cat([s, w_rep], -1)), a), cfg.alpha)
    high_mean = agent.high_actor(torch.cat([s, ga], -1))
    high_loss, _ = awr_loss(high_adv, GaussianActor.log_prob(high_mean, t_rep), cfg.alpha)
    terms = {"value/loss": value_loss, "low_actor/loss": low_loss, "high_actor/loss": high_loss}
    return value_loss + low_loss + high_loss, terms


def ref_crl(agent, b):
    s, a, g, ga = (b[k] for k in ("observations", "actions", "value_goals", "actor_goals"))
    d = math.sqrt(agent.cfg.latent_dim)
    logits = agent.sa_encoder(torch.cat([s, a], -1)) @ agent.g_encoder(g).transpose(1, 2) / d
    critic_loss = F.binary_cross_entropy_with_logits(logits, torch.eye(len(s)).expand_as(logits))
    mean = agent.actor(torch.cat([s, ga], -1))
    _set_grad([agent.sa_encoder, agent.g_encoder], False)
    phi = agent.sa_encoder(torch.cat([s, mean.clamp(-1, 1)], -1))
    q_pi = ((phi * agent.g_encoder(ga)).sum(-1) / d).min(0).values
    _set_grad([agent.sa_encoder, agent.g_encoder], True)
    actor_loss, _ = ddpg_bc_loss(q_pi, GaussianActor.log_prob(mean, a), agent.cfg.alpha)
    return critic_loss + actor_loss, {"critic/loss": critic_loss, "actor/loss": actor_loss}


def ref_qrl(agent, b):
    s, a, s2, g, ga = (b[k] for k in ("observations", "actions", "next_observations", "value_goals", "actor_goals"))
    z, z2, zg = agent.encoder(s), agent.encoder(s2), agent.encoder(g)
    d_neg, d_pos = agent.metric(z, zg), agent.metric(z, z2)
    dist_loss = (100.0 * F.softplus(5.0 - d_neg / 100.0)).mean()
    c = (F.relu(d_pos - 1.0) ** 2).mean() - agent.cfg.eps**2
    lam = F.softplus(agent.raw_lam)
    lam_loss = lam.detach() * c - lam * c.detach()
    _set_grad([agent.metric], False)
    pred = z.detach() + agent.dynamics(torch.cat([z.detach(), a], -1))
    dyn_loss = (agent.metric(pred, z2.detach()) + agent.metric(z2.detach(), pred)).mean()
    mean = agent.actor(torch.cat([s, ga], -1))
    _set_grad([agent.dynamics], False)
    with torch.no_grad():
        zs, zga = agent.encoder(s), agent.encoder(ga)
    q_pi = -agent.metric(zs + agent.dynamics(torch.cat([zs, mean.clamp(-1, 1)], -1)), zga)
    _set_grad([agent.dynamics, agent.metric], True)
    actor_loss, _ = ddpg_bc_loss(q_pi, GaussianActor.log_prob(mean, a), agent.cfg.alpha)
    terms = {"value/dist_loss": dist_loss, "dynamics/loss": dyn_loss, "actor/loss": actor_loss}
    return dist_loss + lam_loss + dyn_loss + actor_loss, terms


def ref_gcbc(agent, b):
    mean = agent.actor(torch.cat([b["observations"], b["actor_goals"]], -1))
    loss = -GaussianActor.log_prob(mean, b["actions"]).mean()
    return loss, {"actor/loss": loss}


REFERENCES = {"gcbc": ref_gcbc, "gciql": ref_gciql, "hiql": ref_hiql, "crl": ref_crl, "qrl": ref_qrl}


def _grads(agent, loss: torch.Tensor) -> dict[str, torch.Tensor]:
    agent.zero_grad(set_to_none=True)
    loss.backward()
    return {k: p.grad.clone() if p.grad is not None else torch.zeros_like(p) for k, p in agent.named_parameters()}


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_losses_and_gradients_equal_the_direct_formulation(name):
    agent, batch = _agent(name), _batch()
    ref_total, ref_terms = REFERENCES[name](agent, batch)
    ref_grads = _grads(agent, ref_total)
    total, info = agent.losses(batch)
    grads = _grads(agent, total)
    assert float(total.detach()) == pytest.approx(float(ref_total.detach()), rel=1e-5, abs=1e-6)
    for k, v in ref_terms.items():
        assert float(info[k]) == pytest.approx(float(v.detach()), rel=1e-5, abs=1e-6), k
    for k, g in ref_grads.items():  # the same gradient reaches every parameter (and none reaches frozen ones)
        assert torch.allclose(grads[k], g, rtol=1e-4, atol=1e-6), k


# each agent's losses under OGBench's names, in the order its training loss sums them
NAMED = {
    "gcbc": ["actor_loss"],
    "gciql": ["value_loss", "critic_loss", "actor_loss"],
    "hiql": ["value_loss", "low_actor_loss", "high_actor_loss"],
    "crl": ["critic_loss", "actor_loss"],
    "qrl": ["value_loss", "dynamics_loss", "actor_loss"],
}


@pytest.mark.parametrize("name", sorted(NAMED))
def test_the_training_loss_is_the_sum_of_the_named_losses(name):
    """Each named loss called alone (recomputing the forwards `losses` shares) gives its part of the total,
    its own info keys, and together the same gradients."""
    agent, batch = _agent(name), _batch()
    parts = [getattr(agent, method)(batch) for method in NAMED[name]]
    named_total = sum((loss for loss, _ in parts), torch.zeros(()))
    named_grads = _grads(agent, named_total)
    total, info = agent.losses(batch)
    grads = _grads(agent, total)
    assert float(total.detach()) == pytest.approx(float(named_total.detach()), rel=1e-6, abs=1e-7)
    assert list(info) == [k for _, part in parts for k in part]
    for (loss, part), method in zip(parts, NAMED[name], strict=True):
        assert loss.requires_grad, method
        assert all(v.dim() == 0 and not v.requires_grad for v in part.values()), method
        assert float(info[next(iter(part))]) == pytest.approx(float(next(iter(part.values()))), rel=1e-6), method
    for k, g in named_grads.items():
        assert torch.allclose(grads[k], g, rtol=1e-5, atol=1e-7), k
    assert any(g.abs().sum() > 0 for g in grads.values())


def test_frozen_forwards_send_gradient_to_the_input_only():
    torch.manual_seed(0)
    for net in (MLP(3, (8, 8), 2), EnsembleMLP(2, 3, (8, 8), 2)):
        x = torch.randn(5, 3, requires_grad=True)
        y = net(x, frozen=True)
        assert torch.allclose(y, net(x))
        y.sum().backward()
        assert x.grad is not None and all(p.grad is None for p in net.parameters())


def test_ensemble_forward_equals_its_members():
    torch.manual_seed(0)
    ens = EnsembleMLP(2, 3, (16, 16), 4)
    with torch.no_grad():
        for p in ens.ln_w:
            p.add_(torch.randn_like(p))  # non-trivial LayerNorm affine
    x = torch.randn(7, 3)
    out = ens(x)
    for e in range(2):
        assert torch.allclose(out[e], ens.member(e)(x), atol=1e-5)


def test_polyak_equals_the_per_parameter_lerp():
    torch.manual_seed(0)
    online, target = EnsembleMLP(2, 3, (8,), 2), EnsembleMLP(2, 3, (8,), 2)
    expected = [
        tp.detach() + 0.05 * (p.detach() - tp.detach())
        for p, tp in zip(online.parameters(), target.parameters(), strict=True)
    ]
    polyak_(online.parameters(), target.parameters(), 0.05)
    for e, tp in zip(expected, target.parameters(), strict=True):
        assert torch.allclose(e, tp, atol=1e-7)
    with pytest.raises(ValueError, match="targets"):
        polyak_(list(online.parameters()), list(target.parameters())[:1], 0.1)


def test_fused_adam_follows_the_reference_adam():
    """What train_agent's optimiser does, against torch's per-parameter Adam, over a few steps of HIQL."""
    agent, batch = _agent("hiql"), _batch()
    twin = copy.deepcopy(agent)
    opts = [
        torch.optim.Adam([p for p in m.parameters() if p.requires_grad], lr=1e-3, **kw)
        for m, kw in ((agent, {"fused": True}), (twin, {"foreach": False}))
    ]
    for _ in range(5):
        for m, opt in zip((agent, twin), opts, strict=True):
            opt.zero_grad(set_to_none=True)
            m.losses(batch)[0].backward()
            opt.step()
            m.update_targets()
    for (k, p), q in zip(agent.state_dict().items(), twin.state_dict().values(), strict=True):
        assert torch.allclose(p, q, rtol=1e-4, atol=1e-6), k


# the checkpoint layout (state-dict keys and shapes) of the implementation before the fast path (commit
# d8c7b8a): sha256 of the sorted (key, shape) list, for obs_dim 3, act_dim 2 and the sizes below
LAYOUT = {
    "gcbc": (6, "339eeeff3496d8a4"),
    "gciql": (36, "aa2521595e225340"),
    "hiql": (52, "ff544d5a97215b8a"),
    "crl": (26, "40d4b126c971b3e0"),
    "qrl": (28, "c0f3555577e61fab"),
}


@pytest.mark.parametrize("name", sorted(LAYOUT))
def test_checkpoint_layout_is_unchanged(name):
    cfg = agent_config(name, "smoke", None, {"hidden": (8, 8), **EXTRA.get(name, {})})
    layout = sorted((k, list(v.shape)) for k, v in build_agent(cfg, 3, 2).state_dict().items())
    assert (len(layout), hashlib.sha256(json.dumps(layout).encode()).hexdigest()[:16]) == LAYOUT[name]


def _walk(episodes: int = 20, length: int = 101) -> Dataset:
    rng = np.random.default_rng(0)
    steps = rng.normal(0, 0.2, size=(episodes, length, 2))
    obs = np.cumsum(steps, axis=1).reshape(-1, 2).astype(np.float32)
    terminals = np.zeros(len(obs), bool)
    terminals[length - 1 :: length] = True
    return Dataset(obs, np.clip(steps.reshape(-1, 2) * 4, -1, 1).astype(np.float32), terminals)


# bfloat16 keeps 8 mantissa bits (relative rounding 2^-9 ≈ 0.2 % per operand) and the two runs' weights drift
# apart step by step; over 60 steps the logged losses of the bf16 run stay within BF16_RTOL (5 %) of the
# float32 run's, or within BF16_ATOL where a loss is near zero. Measured on an AMX CPU: at most 1.7 %
# (HIQL's actor losses), 0.7 % GCIQL, 0.9 % CRL, 0.1 % QRL, < 0.01 % GCBC, 0.5 % φ.
BF16_RTOL, BF16_ATOL = 0.05, 0.02
LOSS_KEYS = {
    "gcbc": ["actor/loss"],
    "gciql": ["value/loss", "critic/loss", "actor/loss"],
    "hiql": ["value/loss", "low_actor/loss", "high_actor/loss"],
    "crl": ["critic/loss", "actor/loss"],
    "qrl": ["value/dist_loss", "dynamics/loss", "actor/loss"],
}


@pytest.mark.parametrize("name", sorted(LOSS_KEYS))
def test_bf16_losses_track_float32_over_a_short_run(name):
    sampler = GoalSampler.from_dataset(_walk())
    runs = {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        over = {"hidden": (64, 64), "batch_size": 64, "steps": 60, "log_every": 20, "threads": 1, "bf16": bf16}
        cfg = agent_config(name, "smoke", None, {**over, **EXTRA.get(name, {})})
        runs[bf16] = train_agent(build_agent(cfg, 2, 2), sampler, cfg, 0).history
    assert [s for s, _ in runs[True]] == [s for s, _ in runs[False]] == [20, 40, 60]
    for (_, f32), (_, bf) in zip(runs[False], runs[True], strict=True):
        for k in LOSS_KEYS[name]:
            assert bf[k] == pytest.approx(f32[k], rel=BF16_RTOL, abs=BF16_ATOL), k


def test_training_steps_do_not_page_fault_their_activations_back_in():
    """With freed memory retained, a step reuses the last step's heap: few minor page faults per step."""
    if not retain_freed_memory():
        pytest.skip("not glibc malloc")
    sampler = GoalSampler.from_dataset(_walk())
    cfg = agent_config("gciql", "smoke", None, {"hidden": (256, 256), "batch_size": 256, "steps": 4, "threads": 1})
    agent = build_agent(cfg, 2, 2)
    train_agent(agent, sampler, cfg, 0)  # warm: the heap holds one step's working set
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    train_agent(agent, sampler, cfg.model_copy(update={"steps": 10}), 0)
    per_step = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10
    assert per_step < 250  # about 580 per step at this size with glibc's default thresholds


def test_phi_bf16_losses_track_float32_over_a_short_run():
    cfg = EmbedConfig(hidden=(64, 64), latent_dim=8, steps=60, batch_size=64, log_every=20)
    runs = {bf16: train_embedding(_walk(), cfg, 0, bf16=bf16).history for bf16 in (False, True)}
    for (_, f32), (_, bf) in zip(runs[False], runs[True], strict=True):
        assert bf["embed/loss"] == pytest.approx(f32["embed/loss"], rel=BF16_RTOL, abs=BF16_ATOL)


@pytest.mark.parametrize("frame", ["global", "start"])
def test_stitcher_bf16_losses_track_float32_over_a_short_run(frame):
    """The same windows, times and noise (one seed) through the float32 and the bf16 denoiser: the logged
    diffusion losses stay within the agents' tolerance."""
    data = _walk()
    cfg = StitcherConfig(horizon=6, d_model=32, depth=2, heads=2, steps=60, batch_size=32, log_every=20, frame=frame)
    runs = {
        bf16: train_stitcher(data, Normalizer.fit(data.observations), cfg.model_copy(update={"bf16": bf16}), 0).history
        for bf16 in (False, True)
    }
    assert [s for s, _ in runs[True]] == [s for s, _ in runs[False]] == [20, 40, 60]
    for (_, f32), (_, bf) in zip(runs[False], runs[True], strict=True):
        assert bf["stitcher/loss"] == pytest.approx(f32["stitcher/loss"], rel=BF16_RTOL, abs=BF16_ATOL)
        assert bf["stitcher/loss"] != f32["stitcher/loss"]  # the switch reached the matmuls


def test_fused_adamw_follows_the_reference_adamw_on_the_stitcher():
    """train_stitcher's optimiser (fused AdamW + weight decay) against the per-parameter AdamW, on a small DiT."""
    torch.manual_seed(0)
    model = DiT1D(2, 6, 32, 1, 2)
    twin = copy.deepcopy(model)
    opts = [
        torch.optim.AdamW(m.parameters(), lr=1e-3, weight_decay=1e-2, **kw)
        for m, kw in ((model, {"fused": True}), (twin, {"foreach": False}))
    ]
    x0, t, eps = torch.randn(8, 6, 2), torch.rand(8), torch.randn(8, 6, 2)
    for _ in range(5):
        for m, opt in zip((model, twin), opts, strict=True):
            opt.zero_grad(set_to_none=True)
            diffusion_loss(m, x0, t, eps).backward()
            opt.step()
    for p, q in zip(model.parameters(), twin.parameters(), strict=True):
        assert torch.allclose(p, q, rtol=1e-4, atol=1e-6)
