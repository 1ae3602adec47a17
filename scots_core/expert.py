"""The ant expert: a SAC policy that walks OGBench's ant in a commanded xy direction.

OGBench collects its antmaze datasets with such a policy (its data_gen_scripts/main_sac.py), but ships no checkpoint,
so the product trains its own with OGBench's recipe:
- env: OGBench's `online-ant-v0` (the maze ant's physics: frame skip 5 on a 0.02 s step, healthy torso
  height [0.2, 1.0], 1000-step episodes), observed as qpos[2:] (13) + qvel (14) + a unit direction z (2);
- z is redrawn every 100 steps; the reward is the step's xy displacement projected on z (m per step);
- SAC (stable-baselines3): lr 1e-4, batch 256, (256, 256) GELU MLPs, twin Q, γ 0.99, τ 0.005,
  target entropy −4, one update per env step after 10k random steps, 400k env steps.

What ships is not the SB3 zip but the deterministic actor (tanh of the Gaussian mean) as a small npz of
float32 weights, evaluated here in numpy (`AntExpert`): a data generator calls it once per env step, where a
torch module call costs more than the whole 29-256-256-8 forward pass.

Its actions are rounded to a grid of 2^-20 (`ACTION_GRID`) so that one observation gives one action on every CPU.
The matmuls run in whatever BLAS kernel the machine picks (OpenBLAS: Haswell on AVX2, SkylakeX on AVX-512), and
kernels sum in other orders, so the float64 result differs in its last bits. MuJoCo's contact dynamics turn such a
difference into another trajectory within a few hundred steps, so a generated dataset used to be other bytes on
another CPU. A last-bit difference moves the rounded action only when the exact value lies within ~1e-16 of a grid
midpoint (about 2e-10 per action entry); 2^-20 (~1e-6) is far below the data's action noise (σ 0.2 or 1.0).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from scots_core.atomic import atomic_write, atomic_write_json
from scots_core.errors import ExpertError

EXPERT_OBS_DIM = 29  # qpos[2:] (13) + qvel (14) + unit direction (2)
EXPERT_ACT_DIM = 8
DEFAULT_EXPERT_PATH = Path(__file__).resolve().parent / "assets" / "ant_expert.npz"
ACTION_GRID = 2.0**-20  # actions are multiples of this: the same on every BLAS kernel (module docstring)


def gelu_tanh(x: np.ndarray) -> np.ndarray:
    """GELU, tanh approximation (what flax's and `nn.GELU(approximate='tanh')` compute)."""
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


@dataclass(frozen=True)
class AntExpert:
    """The deterministic actor: a = tanh(W3 gelu(W2 gelu(W1 o + b1) + b2) + b3), o = (qpos[2:], qvel, z)."""

    weights: tuple[tuple[np.ndarray, np.ndarray], ...]  # (W (out, in), b (out,)) per layer
    meta: dict[str, Any]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs (..., 29) -> action (..., 8) in [-1, 1], float64, a multiple of `ACTION_GRID`."""
        h = np.asarray(obs, np.float64)
        for i, (w, b) in enumerate(self.weights):
            h = h @ w.T + b
            if i < len(self.weights) - 1:
                h = gelu_tanh(h)
        return np.round(np.tanh(h) / ACTION_GRID) * ACTION_GRID

    def act_towards(self, qpos: np.ndarray, qvel: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
        """The action that walks from the state (qpos, qvel) towards `target_xy`."""
        d = np.asarray(target_xy, np.float64) - qpos[:2]
        d = d / (np.linalg.norm(d) + 1e-6)
        return self.act(np.concatenate([qpos[2:], qvel, d]))


def save_expert(path: str | Path, expert: AntExpert) -> Path:
    """Write the actor's weights (float32) and its provenance (JSON string) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    for i, (w, b) in enumerate(expert.weights):
        arrays[f"w{i}"] = w.astype(np.float32)
        arrays[f"b{i}"] = b.astype(np.float32)
    arrays["meta"] = np.array(json.dumps(expert.meta, sort_keys=True))
    return atomic_write(path, lambda p: np.savez(p, **arrays), suffix=".npz")


def load_expert(path: str | Path | None = None) -> AntExpert:
    """Load an expert npz (default: the one shipped in `scots_core/assets`); shapes are checked."""
    path = Path(path) if path is not None else DEFAULT_EXPERT_PATH
    if not path.is_file():
        raise ExpertError(f"expert file '{path}' does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as exc:
        raise ExpertError(f"expert file '{path}' is not an npz weights file ({type(exc).__name__})") from None
    n = sum(1 for k in data if k.startswith("w"))
    if n < 1 or any(f"w{i}" not in data or f"b{i}" not in data for i in range(n)):
        raise ExpertError(f"expert file '{path}' has no layer weights w0.., b0.. (keys: {sorted(data)})")
    layers = []
    width = EXPERT_OBS_DIM
    for i in range(n):
        w, b = data[f"w{i}"], data[f"b{i}"]
        if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
            raise ExpertError(
                f"expert file '{path}': layer {i} has shapes w{w.shape} b{b.shape}, expected w(_, {width}) "
                f"and a matching bias (the ant expert reads {EXPERT_OBS_DIM} inputs)"
            )
        layers.append((w.astype(np.float64), b.astype(np.float64)))
        width = w.shape[0]
    if width != EXPERT_ACT_DIM:
        raise ExpertError(f"expert file '{path}' outputs {width} actions, the ant has {EXPERT_ACT_DIM}")
    meta = json.loads(str(data["meta"])) if "meta" in data else {}
    return AntExpert(tuple(layers), meta)


class AntDirectionEnv(gym.Env):
    """OGBench's `online-ant-v0` with a commanded direction z (its xy-direction task).

    z comes from this env's own generator (seeded through `reset(seed=...)`), not the global `np.random`."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, redraw_every: int = 100, max_episode_steps: int = 1000):
        import ogbench.online_locomotion  # noqa: F401  (registers online-ant-v0)

        self._env = gym.make("online-ant-v0", max_episode_steps=max_episode_steps)
        self._u = self._env.unwrapped
        self.redraw_every = redraw_every
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (EXPERT_OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (EXPERT_ACT_DIM,), np.float32)
        self._rng = np.random.default_rng(0)
        self._z = np.array([1.0, 0.0])
        self._t = 0
        self.fixed_direction: np.ndarray | None = None

    def _draw(self) -> None:
        if self.fixed_direction is not None:
            self._z = np.asarray(self.fixed_direction, np.float64)
        else:
            v = self._rng.normal(size=2)
            self._z = v / np.linalg.norm(v)

    def _obs(self, ob: np.ndarray) -> np.ndarray:
        return np.concatenate([ob, self._z]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        ob, info = self._env.reset(seed=None if seed is None else int(seed))
        self._t = 0
        self._draw()
        return self._obs(ob), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        before = self._u.data.qpos[:2].copy()
        ob, _, terminated, truncated, info = self._env.step(action)
        step_xy = self._u.data.qpos[:2] - before
        reward = float(step_xy @ self._z)
        info = {"progress": reward, "fell": bool(terminated)}
        self._t += 1
        if self._t % self.redraw_every == 0:
            self._draw()
        return self._obs(ob), reward, bool(terminated), bool(truncated), info

    def close(self) -> None:
        self._env.close()


def export_actor(model: Any, meta: dict[str, Any]) -> AntExpert:
    """The deterministic actor of an SB3 SAC model as numpy weights."""
    actor = model.policy.actor
    linears = [m for m in actor.latent_pi if hasattr(m, "weight")] + [actor.mu]
    weights = tuple(
        (m.weight.detach().cpu().numpy().astype(np.float64), m.bias.detach().cpu().numpy().astype(np.float64))
        for m in linears
    )
    return AntExpert(weights, meta)


# --- evaluation -------------------------------------------------------------------------------------------


def direction_speed(expert: AntExpert, directions: int = 8, steps: int = 1000, seed: int = 0) -> dict[str, float]:
    """Deterministic speed along a fixed direction (m per env step) and fall rate, over evenly spread z."""
    env = AntDirectionEnv(max_episode_steps=steps)
    speeds, falls, lengths = [], [], []
    try:
        for i in range(directions):
            angle = 2 * math.pi * i / directions
            env.fixed_direction = np.array([math.cos(angle), math.sin(angle)])
            obs, _ = env.reset(seed=seed + i)
            total, t, fell = 0.0, 0, False
            for t in range(1, steps + 1):  # noqa: B007
                obs, r, term, trunc, _ = env.step(expert.act(obs.astype(np.float64)).astype(np.float32))
                total += r
                if term:
                    fell = True
                    break
                if trunc:
                    break
            speeds.append(total / t)
            falls.append(float(fell))
            lengths.append(t)
    finally:
        env.close()
    return {
        "expert/speed": float(np.mean(speeds)),
        "expert/speed_min": float(np.min(speeds)),
        "expert/fall_rate": float(np.mean(falls)),
        "expert/episode_length": float(np.mean(lengths)),
    }


# --- training ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExpertTrainConfig:
    """OGBench's SAC recipe for the ant xy-direction task (docs/datasets.md, "Antmaze")."""

    steps: int = 400_000  # env steps = gradient updates after the warm-up
    learning_starts: int = 10_000  # uniformly random actions first
    learning_rate: float = 1e-4
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    tau: float = 0.005
    target_entropy: float = -4.0  # −|A| / 2
    redraw_every: int = 100  # env steps between direction draws
    checkpoint_every: int = 20_000
    seed: int = 0


def _sac_model(cfg: ExpertTrainConfig, env: gym.Env) -> Any:
    import torch
    from stable_baselines3 import SAC

    # flax's gelu is the tanh approximation; the numpy actor computes the same function.
    gelu = type("GELUTanh", (torch.nn.GELU,), {"__init__": lambda self: torch.nn.GELU.__init__(self, "tanh")})
    return SAC(
        "MlpPolicy",
        env,
        learning_rate=cfg.learning_rate,
        buffer_size=max(cfg.steps, 1),  # the buffer never wraps within one run (OGBench: 1M > 400k)
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size,
        tau=cfg.tau,
        gamma=cfg.gamma,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        target_entropy=cfg.target_entropy,
        policy_kwargs={"net_arch": list(cfg.hidden), "activation_fn": gelu},
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )


def train_expert(
    cfg: ExpertTrainConfig,
    out_dir: str | Path,
    threads: int = 1,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> Path:
    """Train (or resume from `out_dir/checkpoint/`) and write `out_dir/ant_expert.npz` + the learning curve.

    A checkpoint (SB3 model + replay buffer + curve) is written every `checkpoint_every` steps; a killed run
    resumes from the last one (the episode in progress restarts). Returns the expert's path."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(threads)
    out = Path(out_dir)
    ck = out / "checkpoint"
    out.mkdir(parents=True, exist_ok=True)
    env = AntDirectionEnv(redraw_every=cfg.redraw_every)
    env.reset(seed=cfg.seed)
    curve: list[dict[str, float]] = []
    if (ck / "model.zip").is_file():
        model = SAC.load(ck / "model.zip", env=env, device="cpu")
        model.load_replay_buffer(ck / "replay.pkl")
        curve = json.loads((ck / "curve.json").read_text())
    else:
        model = _sac_model(cfg, env)
    meta = {"config": {k: v for k, v in cfg.__dict__.items()}, "env": "online-ant-v0 + xy direction"}

    def write(step: int) -> None:
        tmp = out / "checkpoint.tmp"
        tmp.mkdir(exist_ok=True)
        model.save(tmp / "model.zip")
        model.save_replay_buffer(tmp / "replay.pkl")
        (tmp / "curve.json").write_text(json.dumps(curve))
        if ck.exists():
            old = out / "checkpoint.old"
            ck.replace(old)
            tmp.replace(ck)
            import shutil

            shutil.rmtree(old)
        else:
            tmp.replace(ck)
        save_expert(out / "ant_expert.npz", export_actor(model, {**meta, "steps": step}))
        write_curve(out, curve)

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.ep_return, self.ep_len = 0.0, 0
            self.window: list[tuple[float, int, bool]] = []

        def _on_step(self) -> bool:
            info = self.locals["infos"][0]
            self.ep_return += float(info["progress"])
            self.ep_len += 1
            if self.locals["dones"][0]:
                self.window.append((self.ep_return, self.ep_len, bool(info["fell"])))
                self.ep_return, self.ep_len = 0.0, 0
            step = int(self.num_timesteps)
            if step % 5000 == 0 and self.window:
                rets, lens, fell = zip(*self.window, strict=True)
                point = {
                    "step": step,
                    "return": float(np.mean(rets)),
                    "speed": float(np.sum(rets) / np.sum(lens)),
                    "fall_rate": float(np.mean(fell)),
                    "episodes": len(self.window),
                }
                curve.append(point)
                self.window = []
                if progress is not None:
                    progress(step, cfg.steps, point)
            elif progress is not None and step % 500 == 0:
                progress(step, cfg.steps, {})
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                write(step)
            return True

    remaining = cfg.steps - int(model.num_timesteps)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=Curve(), reset_num_timesteps=False)
    write(int(model.num_timesteps))
    env.close()
    return out / "ant_expert.npz"


def write_curve(out: Path, curve: list[dict[str, float]]) -> None:
    """Learning curve as JSON + PNG (return per episode, speed along the direction, fall rate)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    atomic_write_json(out / "learning_curve.json", curve, indent=1)
    if not curve:
        return
    steps = [p["step"] for p in curve]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, key, label in zip(
        axes,
        ("return", "speed", "fall_rate"),
        ("episode return (m along z)", "speed (m / step)", "fall rate"),
        strict=True,
    ):
        ax.plot(steps, [p[key] for p in curve])
        ax.set_xlabel("env steps")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=90)
    plt.close(fig)
