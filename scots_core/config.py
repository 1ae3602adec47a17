"""Stage configs of the SCoTS augmentation, composed into one `AugmentSpec` (`augment_spec`: a profile's values
from `scots_core.profiles`, then overrides).

Every model is frozen, forbids unknown fields and documents each field (units in the description). A
profile is only a set of defaults: `paper` is the authors' release's values exactly, `cpu` is reduced so the
whole pipeline on pointmaze-medium-stitch fits a 2-core machine in minutes, `smoke` runs in seconds for tests.
`config_hash` (sha256 of the canonical JSON of `identity`) identifies a resolved spec for idempotency, grouping
and the augmentation's resumable stage folder. A field added after configs were first hashed names, in its
model's `LEGACY` table, the value that reproduces the behaviour from before it existed; at that value it is left
out of the identity, so adding an option does not change the hash of every config made before it (and a stopped
run made then still resumes).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, ClassVar, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from scots_core.profiles import PROFILES, merge, resolve

Profile = Literal["smoke", "cpu", "cpu-long", "paper"]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    # field -> the value that reproduces the behaviour from before the field was added (see `identity`)
    LEGACY: ClassVar[dict[str, Any]] = {}


class EmbedConfig(_Frozen):
    """Temporal-distance embedding φ (HILP value V(s,g) = -||φ(s) - φ(g)||, two-member IVL expectile loss)."""

    hidden: tuple[int, ...] = Field((512, 512, 512), description="MLP hidden widths (GELU + LayerNorm each)")
    latent_dim: int = Field(32, gt=0, description="Embedding dimension")
    steps: int = Field(1_000_000, ge=0, description="Gradient steps")
    batch_size: int = Field(1024, gt=0, description="Transitions per step")
    lr: float = Field(3e-4, gt=0, description="Adam learning rate")
    discount: float = Field(0.99, gt=0, lt=1, description="γ (0.995 for giant mazes)")
    expectile: float = Field(0.95, gt=0, lt=1, description="Expectile ξ of the value regression")
    tau: float = Field(0.005, gt=0, le=1, description="Polyak rate of the target networks, per step")
    p_trajgoal: float = Field(0.625, ge=0, le=1, description="Probability of a geometric future goal")
    p_randomgoal: float = Field(0.375, ge=0, le=1, description="Probability of a uniformly random goal")
    log_every: int = Field(1000, gt=0, description="Steps between logged metric rows")


class InvDynConfig(_Frozen):
    """Inverse dynamics f(norm s_t, norm s_t+1) -> a_t (MLP with dropout, tanh output)."""

    hidden: int = Field(256, gt=0, description="Width of the two hidden layers")
    dropout: float = Field(0.1, ge=0, lt=1, description="Dropout after the first hidden layer")
    steps: int = Field(200_000, ge=0, description="Gradient steps (cosine-annealed to 0)")
    batch_windows: int = Field(64, gt=0, description="Windows of `window` rows per step; all pairs are used")
    window: int = Field(32, ge=2, description="Rows per training window")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate (the release's effective value)")
    delta_input: bool = Field(
        False, description="Feed (s' - s) / std instead of norm(s'): same model class, far faster to train"
    )
    log_every: int = Field(1000, gt=0, description="Steps between logged metric rows")


class StitcherConfig(_Frozen):
    """Boundary-conditioned DiT-1D diffusion over H normalised states (VP-SDE, ε-prediction, inpainting)."""

    LEGACY: ClassVar[dict[str, Any]] = {"input_fourier": 0, "mask_fraction": 1.0}  # both added 2026-12-23

    horizon: int = Field(26, ge=3, description="States per window H")
    denoiser: Literal["dit", "mlp"] = Field(
        "dit",
        description="ε-network: 'dit' = the DiT-1D over the window's states (the paper); 'mlp' = a residual MLP "
        "over the flattened window (d_model wide, depth blocks; ~8x the windows/s on a CPU core for short "
        "low-dimensional windows such as HD's subgoals)",
    )
    input_fourier: int = Field(
        0,
        ge=0,
        le=12,
        description="Also feed the denoiser each (noisy, normalised) state as sin/cos of 2^k·π·x, k < this "
        "(Fourier features: periods 2 down to 2^(1-k) normalised units), so it can resolve walls a fraction of "
        "the maze's spread apart; 0 = the raw states only (the paper)",
    )
    d_model: int = Field(256, gt=0, description="Transformer width (mlp: hidden width)")
    depth: int = Field(8, gt=0, description="DiT blocks (mlp: residual blocks)")
    heads: int = Field(4, gt=0, description="Attention heads")
    mlp_ratio: float = Field(4.0, gt=0, description="MLP hidden width / d_model")
    steps: int = Field(200_000, ge=0, description="Gradient steps (200k pointmaze, 1M antmaze)")
    batch_size: int = Field(64, gt=0, description="Windows per step")
    lr: float = Field(2e-4, gt=0, description="AdamW learning rate (cosine-annealed)")
    weight_decay: float = Field(1e-5, ge=0, description="AdamW weight decay")
    ema: float = Field(0.9999, ge=0, lt=1, description="EMA rate of the sampling weights, every step")
    mask_strategy: bool = Field(True, description="Arrive-then-stay augmentation: states after a random m := s_m")
    mask_fraction: float = Field(
        1.0,
        gt=0,
        le=1,
        description="With mask_strategy: the share of training batches masked (each batch drawn masked with this "
        "probability), so the model learns windows that keep moving at the data's pace as well as windows that "
        "arrive and stay; 1 = every batch (the paper)",
    )
    sample_steps: int = Field(20, gt=0, description="DDIM steps when sampling")
    temperature: float = Field(0.5, gt=0, description="Scale of the initial sampling noise")
    clip_denoised: bool = Field(
        False, description="Clamp x̂0 to the training data's box while sampling (needed by briefly trained models)"
    )
    clip_offsets: bool = Field(
        False,
        description="Start frame with clip_denoised: also clamp x̂0 at window position k to the range the training "
        "windows span k steps after their first state and H-1-k steps before their last (per dimension), so a "
        "briefly trained model cannot leap away from either fixed endpoint",
    )
    bf16: bool = Field(
        False,
        description="bfloat16 autocast for the denoiser's matmuls while training (GPUs, AVX512-BF16/AMX CPUs; "
        "float32 loss, weights and optimiser state)",
    )
    frame: Literal["global", "start"] = Field(
        "global",
        description="Coordinates the diffusion runs in: 'global' = the dataset-normalised states (the paper); "
        "'start' = displacement from the window's first state, scaled to unit spread, with both endpoints' "
        "global states as a per-window condition (resolves 1-step detail a briefly trained model blurs)",
    )
    min_xy_displacement: float = Field(
        0.0,
        ge=0,
        description="Train only on windows whose first and last state are >= this apart in xy (maze units); "
        "0 = every window (the paper). Set to stitch.min_xy_displacement to train on the kind of window "
        "refinement is asked to bridge",
    )
    support_resolution: float = Field(
        0.1,
        ge=0,
        description="Side (maze units) of the xy grid squares recording where the training states lie, saved "
        "with the model for refine.resample_invalid; 0 = none",
    )
    support_dims: tuple[int, ...] = Field(
        (),
        description="State dims besides xy whose training range is part of that support (antmaze: torso height 2 "
        "and the 8 joint angles 7-14); () = xy only",
    )
    support_quantile: float = Field(
        0.0, ge=0, lt=0.5, description="The support range of support_dims is the data's [q, 1 - q] quantiles"
    )
    log_every: int = Field(1000, gt=0, description="Steps between logged metric rows")


class StitchConfig(_Frozen):
    """Directional + novelty-driven stitching over the window pool."""

    min_xy_displacement: float = Field(2.0, ge=0, description="Keep windows moving >= this in xy (maze units)")
    max_pool: int = Field(1_000_000, gt=0, description="Cap on pool windows (dataset_size_limit)")
    k_neighbours: int = Field(10, gt=0, description="K nearest windows retrieved per step")
    k_density: int = Field(30, gt=0, description="Visited points in the novelty (particle entropy) estimate")
    alpha: float = Field(1.0, description="Weight α of standardised progress")
    beta: float = Field(2.0, description="Weight β of standardised novelty")
    segments: int | None = Field(None, gt=0, description="Segments N per trajectory; None = episode_steps // (H-1)")
    episode_steps: int = Field(1001, gt=1, description="Target length: N = episode_steps // (H-1) (1001 / 2001)")
    num_train: int = Field(5000, gt=0, description="Augmented training trajectories")
    num_val: int = Field(500, ge=0, description="Augmented validation trajectories (the -val file)")
    novelty_memory: Literal["endpoints", "all_states"] = Field(
        "endpoints",
        description="V holds segment endpoints (authors' code) or every stitched state (paper text)",
    )
    score_space: Literal["latent", "raw"] = Field("latent", description="Progress/novelty in φ space or raw obs")
    chunk_trajectories: int = Field(1000, gt=0, description="Trajectories advanced in lockstep per chunk")
    knn_backend: Literal["faiss", "kdtree"] = Field(
        "faiss", description="Exact KNN: faiss IndexFlatL2 (swap in a GPU index) or a k-d tree (fast on CPU)"
    )
    rerank_margin: int = Field(10, ge=0, description="Extra faiss candidates re-ranked in float64 (determinism)")
    max_junction_gap: float = Field(
        0.0,
        ge=0,
        description="Largest xy distance (maze units) from a trajectory's current end to the next window's first "
        "state: of the gap_candidates x k_neighbours nearest windows in φ, the k_neighbours nearest within it are "
        "scored (where none is, the one nearest in xy is taken). 0 = off (the paper: the K nearest in φ). For a φ "
        "that does not resolve xy at the scale of a step (antmaze's 29-d state: the 10 nearest in φ start 0.44 "
        "away at the median, a step is 0.17)",
    )
    gap_candidates: int = Field(4, ge=1, description="With max_junction_gap: windows retrieved, x k_neighbours")


class RefineConfig(_Frozen):
    """Regenerate every H-state window of every stitched trajectory with its two endpoints fixed."""

    enabled: bool = Field(True, description="False = the paper's no-refinement ablation (raw stitched states)")
    batch_windows: int = Field(200, gt=0, description="Windows per denoiser batch (CPU sweet spot ~100-200)")
    resample_invalid: int = Field(
        0,
        ge=0,
        description="Redraw a window (fresh noise) up to this many times while one of its states falls in an xy "
        "square no training state visits (inside a wall, across a corner); a window still outside then keeps its "
        "stitched states. 0 = off (the paper). Needs a stitcher trained with support_resolution > 0",
    )
    clamp_to_support: bool = Field(
        False,
        description="Clamp the stitcher's support_dims of every generated state into the support's range before "
        "the support check (antmaze: the joint angles into the ranges the data shows, i.e. the joint limits, "
        "which a briefly trained denoiser overshoots), so only the xy support can send a window back for a redraw",
    )
    unit_quaternion: tuple[int, ...] = Field(
        (),
        description="Four state dims holding a unit quaternion, renormalised in every refined state before the "
        "support check (antmaze: 3-6, the torso orientation; the denoiser does not keep |q| = 1); () = none",
    )
    bf16: bool | Literal["auto"] = Field(
        False,
        description="Run the denoiser's matmuls in bfloat16 (torch autocast) while sampling; the DDIM update and "
        "the fixed endpoints stay float32. Faster on CPUs with bf16 matrix units and on GPUs, with the same "
        "bridge replay error (docs/benchmarks.md, docs/results/refinement-error.md); 8x slower where a CPU emulates "
        "bf16 (AVX2 only). 'auto' = bf16 where the sampling device multiplies it natively (the manifest records "
        "what ran). Meant for the start frame with clip_denoised: unclamped, the bf16 rounding of ε is amplified "
        "~150x in x̂0 near t = 1. False = float32",
    )

    junction_horizon: int = Field(
        0,
        ge=0,
        description="0 = regenerate every H-state window (the paper). J >= 3 = regenerate only the J states centred "
        "on each junction (where one chosen window ends and the next begins), with its two endpoints real data "
        "states, by a stitcher trained on J-state windows; every other state stays the data's own, so it replays "
        "exactly. Needs J < stitcher.horizon",
    )

    @field_validator("junction_horizon")
    @classmethod
    def _a_window(cls, v: int) -> int:
        if v in (1, 2):
            raise ValueError(f"junction_horizon must be 0 (off) or >= 3 (a window with an interior), got {v}")
        return v

    @field_validator("unit_quaternion")
    @classmethod
    def _four_dims(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if v and (len(v) != 4 or min(v) < 0):
            raise ValueError(f"unit_quaternion needs 4 non-negative dims (or none), got {list(v)}")
        return v


class AugmentSpec(_Frozen):
    """The whole augmentation: one dataset in, an augmented OGBench npz (+ val) out."""

    profile: Profile = Field("cpu", description="Which profile the defaults came from")
    seed: int = Field(0, ge=0, description="Root seed of every stage")
    embed: EmbedConfig = Field(default_factory=EmbedConfig)
    invdyn: InvDynConfig = Field(default_factory=InvDynConfig)
    stitcher: StitcherConfig = Field(default_factory=StitcherConfig)
    stitch: StitchConfig = Field(default_factory=StitchConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    threads: int = Field(2, gt=0, description="torch/faiss threads per process")

    @model_validator(mode="after")
    def _junctions_inside_a_segment(self) -> AugmentSpec:
        j, h = self.refine.junction_horizon, self.stitcher.horizon
        if j and j >= h:
            raise ValueError(f"refine.junction_horizon ({j}) must be below stitcher.horizon ({h}), the segment length")
        return self

    def denoiser_config(self) -> StitcherConfig:
        """The config the stitcher checkpoint is trained with: `stitcher` itself, or with refine.junction_horizon
        = J the same model on J-state windows of any displacement (junction windows are short by construction;
        `stitcher.horizon` stays the segment length the stitching uses)."""
        j = self.refine.junction_horizon
        if not j:
            return self.stitcher
        return self.stitcher.model_copy(update={"horizon": j, "min_xy_displacement": 0.0})


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`["stitch.beta=4", "embed.hidden=[64,64]"]` -> nested dict; values are parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override '{item}' must look like stage.field=value")
        path, raw = item.split("=", 1)
        node = out
        parts = path.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def augment_spec(
    profile: Profile = "cpu",
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
    dataset: str | None = None,
) -> AugmentSpec:
    """Resolve the dataset's own defaults (γ, N; `scots_core.hyperparams`), then what the profile sets on that
    dataset (`scots_core.profiles`, section `augment`), then overrides."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile '{profile}' (expected one of {sorted(PROFILES)})")
    from scots_core.hyperparams import augment_defaults, dataset_kind

    values: dict[str, Any] = {"profile": profile, "seed": seed}
    kind = dataset_kind(dataset) if dataset is not None else None
    values = merge(values, augment_defaults(kind))
    values = merge(values, resolve("augment", profile, kind))
    values = merge(values, overrides or {})
    return AugmentSpec.model_validate(values)


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def canonical_json(model: BaseModel) -> str:
    return _canonical(model.model_dump(mode="json"))


def _strip_legacy(model: BaseModel, dump: dict[str, Any]) -> dict[str, Any]:
    legacy = getattr(type(model), "LEGACY", {})
    out: dict[str, Any] = {}
    for name, dumped in dump.items():  # the dump's keys: extra fields of a model that allows them included
        value = getattr(model, name, None)
        if name in legacy and value == legacy[name]:
            continue
        out[name] = _strip_legacy(value, dumped) if isinstance(value, BaseModel) else dumped
    return out


def identity(model: BaseModel) -> dict[str, Any]:
    """`model`'s JSON dump without the fields that hold their `LEGACY` value (nested models likewise): what
    `config_hash` hashes. Models without a `LEGACY` table dump whole."""
    return _strip_legacy(model, model.model_dump(mode="json"))


def canonical_hash(value: Any) -> str:
    """sha256 of the canonical JSON (sorted keys, no spaces) of a JSON value."""
    return hashlib.sha256(_canonical(value).encode()).hexdigest()


def config_hash(model: BaseModel) -> str:
    """sha256 of the canonical JSON of `identity(model)`."""
    return canonical_hash(identity(model))
