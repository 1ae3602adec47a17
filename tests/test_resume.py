"""Resumable trainings: every training loop stopped at an arbitrary step and resumed ends with the weights of
an uninterrupted run, byte for byte (smoke sizes, one thread, CPU)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from scots_core.agents import GoalSampler, agent_config
from scots_core.agents.common import train_agent
from scots_core.agents.registry import build_agent
from scots_core.config import augment_spec
from scots_core.datasets import Normalizer, save_npz
from scots_core.diffusion import train_stitcher
from scots_core.embedding import train_embedding
from scots_core.experiment import snapshot_dir, train_checkpoint
from scots_core.invdyn import train_inverse_dynamics
from scots_core.resume import Resume, ResumeMismatch


class Stop(Exception):
    """Stands for a kill: raised from the log callback at a chosen step."""


def _stopper(at: int):
    def on_log(step: int, info: dict[str, float]) -> None:
        if step == at:
            raise Stop(step)

    return on_log


def _bytes(state: dict[str, torch.Tensor]) -> bytes:
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in state.items()}, buf)
    return buf.getvalue()


def _stopped_then_resumed(run, tmp_path: Path, stop_at: int, every: int):
    """run(on_log, resume) -> state dict; the run stopped at `stop_at` (state saved every `every` steps), then
    run again with the same resume folder."""
    resume = Resume(tmp_path / "resume", every_steps=every)
    with pytest.raises(Stop):
        run(_stopper(stop_at), resume)
    saved = torch.load(resume.path(next(p.stem for p in resume.dir.glob("*.pt"))), weights_only=True)
    assert saved["step"] == (stop_at // every) * every  # the last due step before the stop
    return run(None, Resume(tmp_path / "resume", every_steps=every))


@pytest.fixture(scope="module")
def data(stitch_small):
    return stitch_small[1]


@pytest.mark.parametrize("agent_name", ["gciql", "crl", "hiql"])
def test_a_gcrl_agent_stopped_and_resumed_has_the_uninterrupted_weights(tmp_path, data, agent_name):
    cfg = agent_config(agent_name, "smoke", "pointmaze-medium-stitch-v0.npz", {"steps": 23, "log_every": 1})
    cfg = cfg.model_copy(update={"threads": 1})

    def run(on_log, resume):
        agent = build_agent(cfg, data.obs_dim, data.act_dim)
        torch.manual_seed(0)
        return train_agent(agent, GoalSampler.from_dataset(data), cfg, 5, on_log, "cpu", resume).agent.state_dict()

    torch.manual_seed(0)
    plain = run(None, None)
    resumed = _stopped_then_resumed(run, tmp_path, stop_at=17, every=5)
    assert _bytes(resumed) == _bytes(plain)


def test_phi_invdyn_and_stitcher_stopped_and_resumed_have_the_uninterrupted_weights(tmp_path, data):
    torch.set_num_threads(1)
    spec = augment_spec("smoke", overrides={"embed": {"steps": 14, "log_every": 1}})
    norm = Normalizer.fit(data.observations)

    def phi(on_log, resume):
        return train_embedding(data, spec.embed, 3, on_log, "cpu", resume=resume).encoder.state_dict()

    inv_cfg = spec.invdyn.model_copy(update={"steps": 14, "log_every": 1})

    def invdyn(on_log, resume):
        return train_inverse_dynamics(data, norm, inv_cfg, 3, on_log, "cpu", resume=resume).model.state_dict()

    st_cfg = spec.stitcher.model_copy(update={"steps": 14, "log_every": 1})

    def stitcher(on_log, resume):
        model = train_stitcher(data, norm, st_cfg, 3, on_log, device="cpu", resume=resume).model
        return model.ema.state_dict()

    for name, run in (("phi", phi), ("invdyn", invdyn), ("stitcher", stitcher)):
        plain = run(None, None)
        resumed = _stopped_then_resumed(run, tmp_path / name, stop_at=11, every=4)
        assert _bytes(resumed) == _bytes(plain), name


def test_hd_stopped_in_its_low_level_resumes_with_the_finished_high_level_and_writes_the_same_checkpoint(
    tmp_path, data
):
    """HD trains three loops in a row; a stop in the second keeps the first's final state (skipped on resume)."""
    path = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", data)
    cfg = agent_config("hd", "smoke", path, {"low": {"log_every": 1}, "threads": 1})
    plain = train_checkpoint(cfg, [path], 0, tmp_path / "plain")
    assert plain.hd is not None
    resume = Resume(tmp_path / "resume", every_steps=7)

    def stop_in_low(step: int, info: dict[str, float]) -> None:
        if "hd_low/loss" in info and step == 12:
            raise Stop(step)

    with pytest.raises(Stop):
        train_checkpoint(cfg, [path], 0, tmp_path / "resumed", on_log=stop_in_low, resume=resume)
    high_state = torch.load(resume.path("hd_high"), weights_only=True)
    assert high_state["step"] == cfg.high.steps  # finished, kept for the resume
    assert torch.load(resume.path("hd_low"), weights_only=True)["step"] == 7
    seen: list[str] = []
    train_checkpoint(
        cfg, [path], 0, tmp_path / "resumed", on_log=lambda s, i: seen.extend(i), resume=Resume(resume.dir)
    )
    assert not any(k.startswith("hd_high/") for k in seen)  # the high level was not trained again
    assert (tmp_path / "resumed" / "agent.pt").read_bytes() == (tmp_path / "plain" / "agent.pt").read_bytes()
    assert not resume.dir.exists()  # cleared once the checkpoint is written


def test_a_resume_folder_of_another_training_is_refused_by_name(tmp_path, data):
    cfg = agent_config("gciql", "smoke", "pointmaze-medium-stitch-v0.npz", {"steps": 6}).model_copy(
        update={"threads": 1}
    )
    sampler = GoalSampler.from_dataset(data)
    resume = Resume(tmp_path / "resume", every_steps=2)
    train_agent(build_agent(cfg, data.obs_dim, data.act_dim), sampler, cfg, 0, None, "cpu", resume)
    other = cfg.model_copy(update={"lr": 1e-3})
    with pytest.raises(ResumeMismatch, match="another training"):
        train_agent(build_agent(other, data.obs_dim, data.act_dim), sampler, other, 0, None, "cpu", resume)
    with pytest.raises(ValueError, match="every_s"):
        Resume(tmp_path / "r", every_s=3600)


def test_snapshots_are_the_checkpoints_of_shorter_trainings(tmp_path, data):
    """No schedule depends on the step count: the step-N snapshot of a long run is the N-step run's checkpoint."""
    path = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", data)
    long_cfg = agent_config("crl", "smoke", path, {"steps": 30, "threads": 1})
    train_checkpoint(long_cfg, [path], 1, tmp_path / "long", snapshot_steps=[12])
    train_checkpoint(long_cfg.model_copy(update={"steps": 12}), [path], 1, tmp_path / "short")
    snap = snapshot_dir(tmp_path / "long", 12)
    assert (snap / "agent.pt").read_bytes() == (tmp_path / "short" / "agent.pt").read_bytes()
    with pytest.raises(ValueError, match="outside"):
        train_checkpoint(long_cfg, [path], 1, tmp_path / "bad", snapshot_steps=[31])


def test_scots_train_killed_outright_and_rerun_writes_the_uninterrupted_checkpoint(tmp_path, data):
    """The real entry point, killed with SIGKILL once its first state is on disk, then run again."""
    path = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", data)
    scots = [str(Path(sys.executable).parent / "scots"), "train", "gciql", "--dataset", str(path), "--profile", "smoke"]
    args = ["--seed", "2", "--set", "steps=800", "--set", "threads=1", "--checkpoint-every", "0.3"]
    env = {**os.environ, "SCOTS_DEVICE": "cpu"}
    subprocess.run([*scots, "--out", str(tmp_path / "plain"), *args], check=True, env=env, capture_output=True)
    out = tmp_path / "killed"
    proc = subprocess.Popen([*scots, "--out", str(out), *args], env=env, stdout=subprocess.DEVNULL)
    state = out / "resume" / "agent.pt"
    deadline = time.monotonic() + 120
    while not state.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the training ended before its first state was written: raise steps"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "agent.pt").exists()
    done = subprocess.run([*scots, "--out", str(out), *args], check=True, env=env, capture_output=True, text=True)
    assert "resumed from step" in done.stdout
    assert (out / "agent.pt").read_bytes() == (tmp_path / "plain" / "agent.pt").read_bytes()
    assert not (out / "resume").exists()


def test_a_retried_train_chunk_resumes_the_training_its_lost_attempt_left(tmp_path, data):
    """The service's train chunk keeps its state beside the job's out folder: an attempt lost mid-training
    (here stopped at step 12) leaves it, and the retry ends with the uninterrupted checkpoint's bytes."""
    from workers import tasks

    path = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", data)
    cfg = agent_config("gciql", "smoke", path, {"steps": 25, "log_every": 1, "threads": 1})
    plain = tmp_path / "plain" / "out"
    tasks.agent_train(cfg.model_dump(mode="json"), [str(path)], 4, str(plain))
    out = tmp_path / "job" / "out"
    lost = tasks._resume(out, "agent_train")
    lost.every_steps = 5
    with pytest.raises(Stop):
        train_checkpoint(cfg, [path], 4, tmp_path / "lost-attempt", on_log=_stopper(12), resume=lost)
    assert torch.load(lost.path("agent"), weights_only=True)["step"] == 10
    result = tasks.agent_train(cfg.model_dump(mode="json"), [str(path)], 4, str(out))
    assert [s for s, _ in result["history"]] == list(range(1, 26))  # the resumed rows, restored with the state
    assert (out / "agent.pt").read_bytes() == (plain / "agent.pt").read_bytes()
    assert not lost.dir.exists()
