"""The device plumbing (`scots_core.device`): resolution, checkpoints across devices, Ray's GPU requests, and
that naming the CPU changes nothing. The tests marked `cuda` run only where torch sees a GPU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scots_core import device as device_mod
from scots_core.agents import agent_config, save_checkpoint
from scots_core.agents import train as train_agent
from scots_core.agents.checkpoint import load_trained
from scots_core.checkpoints import (
    load_embedding,
    load_invdyn,
    load_stitcher,
    save_embedding,
    save_invdyn,
    save_stitcher,
)
from scots_core.config import EmbedConfig, InvDynConfig, StitcherConfig
from scots_core.datasets import Dataset, Normalizer
from scots_core.device import DEVICE_ENV, cpu_state, resolve_device
from scots_core.diffusion import train_stitcher
from scots_core.embedding import embed, train_embedding
from scots_core.invdyn import label_actions, train_inverse_dynamics
from workers import ray_tasks
from workers.tasks import GPU_TASKS, TASKS

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
EMBED = EmbedConfig(hidden=(16, 16), latent_dim=4, steps=6, batch_size=32, log_every=2)
INVDYN = InvDynConfig(hidden=16, steps=6, batch_windows=4, window=8, delta_input=True, log_every=2)
STITCHER = StitcherConfig(
    horizon=5,
    d_model=16,
    depth=1,
    heads=2,
    steps=6,
    batch_size=8,
    ema=0.9,
    frame="start",
    min_xy_displacement=0.0,
    clip_denoised=True,
    sample_steps=3,
    support_resolution=0.5,
    log_every=2,
)
TINY_AGENT = {"hidden": (16, 16), "batch_size": 16, "steps": 4, "log_every": 2}


def walk(episodes: int = 6, length: int = 60, seed: int = 0) -> Dataset:
    """2-D random walks in the box [0, 4]², unit-bounded actions = the step / 0.2."""
    rng = np.random.default_rng(seed)
    obs, act = [], []
    for _ in range(episodes):
        a = np.clip(rng.normal(0, 0.7, (length, 2)), -1, 1)
        xy = np.clip(rng.uniform(1, 3, 2) + np.cumsum(0.2 * a, axis=0), 0, 4)
        obs.append(xy)
        act.append(a)
    terminals = np.zeros(episodes * length, bool)
    terminals[length - 1 :: length] = True
    return Dataset(
        observations=np.concatenate(obs).astype(np.float32),
        actions=np.concatenate(act).astype(np.float32),
        terminals=terminals,
    )


@pytest.fixture
def no_cuda(monkeypatch):
    """auto resolves to the CPU, whatever the machine; no $SCOTS_DEVICE."""
    monkeypatch.delenv(DEVICE_ENV, raising=False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = cpu_state(a), cpu_state(b)
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


# --- resolution ---------------------------------------------------------------------------------------
def test_auto_and_cpu_resolve_without_a_gpu(no_cuda):
    assert resolve_device(None) == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device(torch.device("meta")) == torch.device("meta")  # a torch.device passes through


def test_auto_picks_cuda_when_torch_sees_a_gpu(monkeypatch):
    monkeypatch.delenv(DEVICE_ENV, raising=False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device(None) == torch.device("cuda")
    assert resolve_device("cuda:0") == torch.device("cuda:0")
    with pytest.raises(ValueError, match="only 1 CUDA device"):
        resolve_device("cuda:1")


def test_cuda_without_a_gpu_is_a_clear_error(no_cuda, monkeypatch):
    with pytest.raises(ValueError, match=r"--device cuda: CUDA is not available.*--device cpu"):
        resolve_device("cuda")
    monkeypatch.setenv(DEVICE_ENV, "cuda")
    with pytest.raises(ValueError, match=f"{DEVICE_ENV} cuda: CUDA is not available"):
        resolve_device(None)
    with pytest.raises(ValueError, match=r"unknown device 'tpu'.*auto, cpu, cuda"):
        resolve_device("tpu")


def test_the_environment_variable_sets_the_default(no_cuda, monkeypatch):
    monkeypatch.setenv(DEVICE_ENV, "cpu")
    assert resolve_device(None) == torch.device("cpu")
    monkeypatch.setenv(DEVICE_ENV, "gpu")
    with pytest.raises(ValueError, match=f"{DEVICE_ENV}: unknown device 'gpu'"):
        resolve_device(None)
    assert resolve_device("cpu") == torch.device("cpu")  # the argument wins over the variable


# --- checkpoints ----------------------------------------------------------------------------------------
def _storage_locations(path) -> set[str]:
    """Where the tensors of a checkpoint were when it was saved (map_location sees each storage's location)."""
    seen: set[str] = set()

    def record(storage, location):
        seen.add(location)
        return storage

    torch.load(path, map_location=record, weights_only=True)
    return seen


def test_checkpoints_hold_cpu_tensors_and_load_through_map_location(tmp_path, monkeypatch, no_cuda):
    ds = walk()
    norm = Normalizer.fit(ds.observations)
    encoder = train_embedding(ds, EMBED, seed=0).encoder
    invdyn = train_inverse_dynamics(ds, norm, INVDYN, seed=0).model
    stitcher = train_stitcher(ds, norm, STITCHER, seed=0).model
    save_embedding(tmp_path / "phi.pt", encoder, EMBED, ds.obs_dim)
    save_invdyn(tmp_path / "invdyn.pt", invdyn, INVDYN, norm, (ds.obs_dim, ds.act_dim))
    save_stitcher(tmp_path / "stitcher.pt", stitcher, ds.obs_dim)
    for name in ("phi.pt", "invdyn.pt", "stitcher.pt"):
        assert _storage_locations(tmp_path / name) == {"cpu"}

    # round trip on the CPU: the same weights, the same outputs
    enc2, _ = load_embedding(tmp_path / "phi.pt", "cpu")
    inv2, norm2 = load_invdyn(tmp_path / "invdyn.pt", "cpu")
    st2 = load_stitcher(tmp_path / "stitcher.pt", "cpu")
    assert _same_state(enc2, encoder) and _same_state(inv2, invdyn) and _same_state(st2.ema, stitcher.ema)
    np.testing.assert_array_equal(embed(enc2, ds.observations), embed(encoder, ds.observations))
    traj = ds.observations[:9][None]
    np.testing.assert_array_equal(label_actions(inv2, norm2, traj), label_actions(invdyn, norm, traj))
    first, last = ds.observations[:3], ds.observations[10:13]
    np.testing.assert_array_equal(
        st2.sample(first, last, np.random.default_rng(1)), stitcher.sample(first, last, np.random.default_rng(1))
    )

    # onto another device: torch.load gets map_location = that device and the modules end up there
    calls = []
    real_load = torch.load

    def spy(path, *args, **kwargs):
        calls.append(kwargs.get("map_location"))
        return real_load(path, *args, **kwargs)

    monkeypatch.setattr(device_mod.torch, "load", spy)
    meta = torch.device("meta")
    enc3, _ = load_embedding(tmp_path / "phi.pt", meta)
    inv3, _ = load_invdyn(tmp_path / "invdyn.pt", meta)
    assert calls == [meta, meta]
    assert {p.device for p in enc3.parameters()} == {meta} and {p.device for p in inv3.parameters()} == {meta}
    st3 = load_stitcher(tmp_path / "stitcher.pt", "cpu")  # "cpu" is resolved, then mapped
    assert calls[-1] == torch.device("cpu") and st3.support is not None


def test_agent_checkpoint_is_cpu_and_loads_onto_the_requested_device(tmp_path, no_cuda):
    ds = walk()
    for agent in ("gciql", "hd"):
        over = TINY_AGENT if agent != "hd" else {"high": {"steps": 4}, "low": {"steps": 4}, "controller": TINY_AGENT}
        cfg = agent_config(agent, "smoke", None, over)
        trained = train_agent(cfg, [ds], seed=0)
        out = tmp_path / agent
        save_checkpoint(out, trained)
        assert _storage_locations(out / "agent.pt") == {"cpu"}
        back = load_trained(out, "cpu")
        obs, goal = ds.observations[0], ds.observations[30]
        actions = []
        for t in (trained, back):
            policy = t.policy()
            policy.reset(goal, np.random.default_rng(0))
            actions.append(policy.act(obs))
        np.testing.assert_array_equal(actions[0], actions[1])
        on_meta = load_trained(out, torch.device("meta"))
        modules = [on_meta.agent] if agent != "hd" else [on_meta.hd[0].ema, on_meta.hd[1].ema, on_meta.hd[2]]
        assert all({p.device.type for p in m.parameters()} == {"meta"} for m in modules)


# --- Ray resource requests ---------------------------------------------------------------------------------
def test_gpu_tasks_are_tasks():
    assert GPU_TASKS <= set(TASKS)
    assert {"augment_train", "augment_refine", "agent_train"} <= GPU_TASKS
    assert not {"evaluate_chunk", "augment_finalize", "generate_chunk"} & GPU_TASKS


@pytest.mark.parametrize(
    ("task", "device", "cluster_gpus", "expected"),
    [
        ("augment_refine", "cuda", 1.0, {"num_cpus": 0.5, "num_gpus": 0.25}),
        ("agent_train", "auto", 2.0, {"num_cpus": 0.5, "num_gpus": 0.25}),
        ("augment_train", "cpu", 1.0, {"num_cpus": 0.5}),
        ("augment_refine", "auto", 0.0, {"num_cpus": 0.5}),
        ("augment_refine", "cuda", 0.0, {"num_cpus": 0.5}),  # the task's resolve_device reports it
        ("evaluate_chunk", "cuda", 1.0, {"num_cpus": 0.5}),
        ("generate_chunk", "auto", 1.0, {"num_cpus": 0.5}),
    ],
)
def test_task_options_ask_for_a_gpu_only_for_gpu_work(task, device, cluster_gpus, expected):
    assert ray_tasks.task_options(task, 0.5, device, cluster_gpus, 0.25) == expected


def test_submit_reads_the_device_and_the_gpu_share_from_the_environment(monkeypatch):
    seen: list[dict[str, float]] = []

    class FakeRemote:
        def options(self, **kwargs):
            seen.append(kwargs)
            return self

        def remote(self, task, kwargs):
            return task

    monkeypatch.setattr(ray_tasks, "_remote_run_task", FakeRemote())
    monkeypatch.setattr(ray_tasks, "cluster_gpus", lambda: 1.0)
    monkeypatch.setenv(DEVICE_ENV, "cuda")
    monkeypatch.setenv(ray_tasks.TASK_GPUS_ENV, "0.5")
    ray_tasks.submit("augment_refine", {}, 0.5)
    ray_tasks.submit("augment_refine", {}, 0.5, num_gpus=1.0)
    ray_tasks.submit("evaluate_chunk", {}, 0.5)
    monkeypatch.setenv(DEVICE_ENV, "cpu")
    ray_tasks.submit("augment_refine", {}, 0.5)
    assert seen == [
        {"num_cpus": 0.5, "num_gpus": 0.5},
        {"num_cpus": 0.5, "num_gpus": 1.0},
        {"num_cpus": 0.5},
        {"num_cpus": 0.5},
    ]
    monkeypatch.setenv(ray_tasks.TASK_GPUS_ENV, "2")
    with pytest.raises(ValueError, match="SCOTS_TASK_GPUS"):
        ray_tasks.default_task_gpus()
    monkeypatch.delenv(ray_tasks.TASK_GPUS_ENV)
    assert ray_tasks.default_task_gpus() == ray_tasks.DEFAULT_TASK_GPUS


# --- the CPU is what no argument gives ------------------------------------------------------------------
def test_naming_the_cpu_gives_exactly_the_losses_of_no_argument(no_cuda):
    ds = walk()
    norm = Normalizer.fit(ds.observations)
    runs = []
    for kwargs in ({}, {"device": "cpu"}):
        e = train_embedding(ds, EMBED, seed=3, **kwargs)
        i = train_inverse_dynamics(ds, norm, INVDYN, seed=3, **kwargs)
        s = train_stitcher(ds, norm, STITCHER, seed=3, **kwargs)
        runs.append((e, i, s))
    (e0, i0, s0), (e1, i1, s1) = runs
    assert e0.history == e1.history and i0.history == i1.history and s0.history == s1.history
    assert _same_state(e0.encoder, e1.encoder) and _same_state(i0.model, i1.model)
    assert _same_state(s0.model.ema, s1.model.ema)


@pytest.mark.parametrize("agent", ["gcbc", "gciql", "hiql", "crl", "qrl", "hd"])
def test_agent_training_on_the_cpu_matches_no_argument(no_cuda, agent):
    ds = walk()
    over = TINY_AGENT if agent != "hd" else {"high": {"steps": 4}, "low": {"steps": 4}, "controller": TINY_AGENT}
    cfg = agent_config(agent, "smoke", None, over)
    a = train_agent(cfg, [ds], seed=2)
    b = train_agent(cfg, [ds], seed=2, device="cpu")
    strip = [[(s, {k: v for k, v in i.items() if not k.endswith("steps_per_s")}) for s, i in t.history] for t in (a, b)]
    assert strip[0] == strip[1] and strip[0]


# --- on a GPU -------------------------------------------------------------------------------------------------
@cuda
def test_cuda_training_and_sampling_run_and_checkpoints_load_on_the_cpu(tmp_path):
    ds = walk()
    norm = Normalizer.fit(ds.observations)
    dev = torch.device("cuda")
    encoder = train_embedding(ds, EMBED, seed=0, device=dev).encoder
    invdyn = train_inverse_dynamics(ds, norm, INVDYN, seed=0, device=dev).model
    stitcher = train_stitcher(ds, norm, STITCHER, seed=0, device=dev).model
    assert next(stitcher.ema.parameters()).is_cuda and next(encoder.parameters()).is_cuda
    save_embedding(tmp_path / "phi.pt", encoder, EMBED, ds.obs_dim)
    save_invdyn(tmp_path / "invdyn.pt", invdyn, INVDYN, norm, (ds.obs_dim, ds.act_dim))
    save_stitcher(tmp_path / "stitcher.pt", stitcher, ds.obs_dim)
    assert _storage_locations(tmp_path / "stitcher.pt") == {"cpu"}
    enc_cpu, _ = load_embedding(tmp_path / "phi.pt", "cpu")
    np.testing.assert_allclose(embed(enc_cpu, ds.observations), embed(encoder, ds.observations), atol=1e-4)
    st_cpu = load_stitcher(tmp_path / "stitcher.pt", "cpu")
    first, last = ds.observations[:3], ds.observations[10:13]
    a = stitcher.sample(first, last, np.random.default_rng(1))
    b = st_cpu.sample(first, last, np.random.default_rng(1))
    np.testing.assert_allclose(a, b, atol=1e-3)
    inv_cpu, _ = load_invdyn(tmp_path / "invdyn.pt", "cpu")
    assert not next(inv_cpu.parameters()).is_cuda


@cuda
@pytest.mark.parametrize("agent", ["gcbc", "gciql", "hiql", "crl", "qrl", "hd"])
def test_cuda_agents_train_save_and_act_on_the_cpu(tmp_path, agent):
    ds = walk()
    over = TINY_AGENT if agent != "hd" else {"high": {"steps": 4}, "low": {"steps": 4}, "controller": TINY_AGENT}
    trained = train_agent(agent_config(agent, "smoke", None, over), [ds], seed=0, device="cuda")
    save_checkpoint(tmp_path / agent, trained)
    policy = load_trained(tmp_path / agent, "cpu").policy()
    policy.reset(ds.observations[30], np.random.default_rng(0))
    assert np.all(np.isfinite(policy.act(ds.observations[0])))


# --- the CLI option -------------------------------------------------------------------------------------------
def test_cli_device_option(tmp_path, no_cuda):
    from typer.testing import CliRunner

    from scots_core.cli import app
    from scots_core.datasets import save_npz

    runner = CliRunner()
    data = save_npz(tmp_path / "walk.npz", walk())
    ck = tmp_path / "gcbc"
    train = ["train", "gcbc", "--dataset", str(data), "--out", str(ck), "--profile", "smoke"]
    res = runner.invoke(app, [*train, "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "device cpu" in res.output and (ck / "agent.pt").is_file()
    failing = [
        [*train, "--device", "cuda"],
        ["augment", str(data), "--out", str(tmp_path / "aug"), "--env", "pointmaze-medium-v0", "--device", "cuda"],
        ["evaluate", str(ck), "--env", "pointmaze-medium-v0", "--device", "cuda"],
        [*train, "--device", "tpu"],
    ]
    for args in failing:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert "--device" in res.output, res.output
