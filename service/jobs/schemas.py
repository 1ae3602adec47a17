"""Pydantic request/response schemas. Job specs reuse the core's config models, so the REST schema, the
client's YAML files, the DB's JSON column and artefact provenance all come from one source."""

from __future__ import annotations

import itertools
import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from scots_core.agents import AGENTS, agent_config
from scots_core.agents.registry import config_model
from scots_core.config import AugmentSpec, Profile, augment_spec, canonical_hash, identity
from scots_core.envs import parse_dataset_name, parse_env_id
from scots_core.experiment import plan_cells
from scots_core.generate import default_generate_config
from scots_core.suites import PROTOCOLS


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


def _known_dataset(cls: type, v: str) -> str:
    parse_dataset_name(v)  # raises UnknownNameError (a ValueError) naming the accepted forms
    return v


class GenerateJob(_Spec):
    """Generate an OGBench-protocol dataset (train + val npz)."""

    kind: Literal["generate"] = "generate"
    dataset: str = Field(description="Dataset name, e.g. pointmaze-medium-stitch-v0")
    episodes: int | None = Field(None, gt=0, description="Training episodes (default: OGBench's)")
    episode_length: int | None = Field(None, ge=2, description="Rows per episode (default: OGBench's)")
    seed: int = Field(0, ge=0, description="Root seed")
    chunk_episodes: int = Field(250, gt=0, description="Episodes per chunk task")

    _known = field_validator("dataset")(_known_dataset)

    def resolved(self) -> dict[str, Any]:
        cfg = default_generate_config(
            self.dataset, episodes=self.episodes, episode_length=self.episode_length, seed=self.seed
        )
        return {"kind": self.kind, "generate": cfg.model_dump(mode="json"), "chunk_episodes": self.chunk_episodes}


class AugmentJob(_Spec):
    """Run SCoTS on a stored dataset artefact."""

    kind: Literal["augment"] = "augment"
    dataset_id: str = Field(description="Artefact id of the training npz to augment (from upload or a generate job)")
    profile: Profile = Field("cpu", description="Config profile")
    seed: int = Field(0, ge=0, description="Root seed of every stage")
    overrides: dict[str, Any] = Field(
        default_factory=dict, description="Nested config overrides, e.g. {stitch: {beta: 4}}"
    )
    replay_samples: int = Field(20000, ge=0, description="Transitions replayed per dataset in the metrics")

    def resolved(self, dataset_name: str | None = None) -> dict[str, Any]:
        spec = augment_spec(self.profile, self.seed, self.overrides, dataset=dataset_name)
        return {
            "kind": self.kind,
            "dataset_id": self.dataset_id,
            "augment": spec.model_dump(mode="json"),
            "replay_samples": self.replay_samples,
        }


AgentName = Literal["gcbc", "gciql", "hiql", "crl", "qrl", "hd"]
assert set(AgentName.__args__) == set(AGENTS)  # type: ignore[attr-defined]


class TrainJob(_Spec):
    """Train a GCRL agent or the HD planner on one or more stored datasets (concatenated)."""

    kind: Literal["train"] = "train"
    agent: AgentName = Field(description="gcbc | gciql | hiql | crl | qrl | hd")
    dataset_ids: list[str] = Field(min_length=1, description="Dataset artefact ids (original and/or augmented)")
    profile: Profile = Field("cpu", description="Config profile")
    seed: int = Field(0, ge=0, description="Seed of the networks and batches")
    overrides: dict[str, Any] = Field(default_factory=dict, description="Config overrides, e.g. {alpha: 0.01}")
    controller_id: str | None = Field(
        None, description="hd only: checkpoint artefact of a trained GCIQL/CRL used as low-level controller"
    )

    def resolved(self, dataset_names: list[str]) -> dict[str, Any]:
        if self.controller_id is not None and self.agent != "hd":
            raise ValueError("controller_id is only for agent hd")
        cfg = agent_config(self.agent, self.profile, dataset_names[0], self.overrides)
        return {
            "kind": self.kind,
            "agent": self.agent,
            "dataset_ids": list(self.dataset_ids),
            "profile": self.profile,
            "seed": self.seed,
            "train": cfg.model_dump(mode="json"),
            "controller_id": self.controller_id,
        }


class EvaluateJob(_Spec):
    """MuJoCo success of a trained checkpoint on OGBench's evaluation tasks, in parallel episode chunks."""

    kind: Literal["evaluate"] = "evaluate"
    checkpoint_id: str = Field(description="Checkpoint artefact id (the agent.pt of a train job)")
    env: str | None = Field(None, description="Env id, e.g. pointmaze-medium-v0 (default: the training data's)")
    episodes: int = Field(50, gt=0, le=1000, description="Episodes per task (OGBench: 50)")
    tasks: list[int] = Field(default_factory=lambda: [1, 2, 3, 4, 5], min_length=1, description="Task ids, 1..5")
    seed: int = Field(0, ge=0, description="Seed of env resets and planner noise")
    max_steps: int = Field(1000, gt=0, description="Step budget per episode (OGBench: 1000)")
    chunk_episodes: int = Field(25, gt=0, description="Episodes per chunk task (one env per worker)")
    suite: Literal["ogbench", "heldout"] = Field(
        "ogbench",
        description="Goal suite: OGBench's tasks (`episodes` each), or `pairs` held-out start/goal pairs drawn "
        "with `suite_seed` at the tasks' median distance or more (one episode each)",
    )
    pairs: int = Field(50, gt=0, le=1000, description="heldout: start/goal pairs")
    suite_seed: int = Field(0, ge=0, description="heldout: the seed the pairs are drawn with")

    @field_validator("tasks")
    @classmethod
    def _task_ids(cls, v: list[int]) -> list[int]:
        bad = [t for t in v if not 1 <= t <= 5]
        if bad:
            raise ValueError(f"task ids must be in 1..5, got {bad}")
        return sorted(set(v))

    @field_validator("env")
    @classmethod
    def _env(cls, v: str | None) -> str | None:
        if v is not None:
            parse_env_id(v)
        return v

    def resolved(self, env: str) -> dict[str, Any]:
        return {**self.model_dump(mode="json"), "env": env}


class PipelineJob(_Spec):
    """The paper's experiment in one job: generate (or reuse) -> augment -> train on original and augmented
    -> evaluate. Expands into child jobs as each phase finishes; its result is the success table."""

    kind: Literal["pipeline"] = "pipeline"
    dataset: str = Field(description="Dataset name, e.g. pointmaze-medium-stitch-v0")
    dataset_id: str | None = Field(None, description="Reuse this stored dataset instead of generating it")
    episodes: int | None = Field(None, gt=0, description="Generated training episodes (default: OGBench's)")
    augment_profile: Profile = Field("cpu", description="Profile of the augment job")
    augment_overrides: dict[str, Any] = Field(default_factory=dict, description="Overrides of the augment job")
    agents: list[AgentName] = Field(
        default_factory=lambda: ["gciql"],  # type: ignore[arg-type]
        min_length=1,
        description="Agents to train",
    )
    train_profile: Profile = Field("cpu", description="Profile of the train jobs")
    train_overrides: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="Per-agent overrides, e.g. {gciql: {steps: 5000}}"
    )
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, description="Agent seeds")
    aug_only: bool = Field(True, description="Augmented runs train on augmented data only (SCoTS's default)")
    hd_controller: Literal["original", "gciql-original", "crl-original", "own"] = Field(
        "original",
        description="HD's low-level controller, trained on the original data with the same seed (even when it is "
        "not in agents): 'original' = the SCoTS release's choice for the dataset (CRL on antmaze stitch, GCIQL "
        "elsewhere), 'gciql-original' / 'crl-original' = that agent; 'own' = the dataset's controller trained on "
        "HD's own data",
    )
    protocol: Literal["validation", "test"] = Field(
        "validation",
        description="Evaluation protocol (scots_core.suites): validation (seed 1000 + s, 10 episodes per task, "
        "what settings are chosen on) or test (seed 7000 + s, 50 episodes, the held-out suite too: what a "
        "reported table holds)",
    )
    suites: list[Literal["ogbench", "heldout"]] | None = Field(
        None, min_length=1, description="Goal suites (default: ogbench under validation, both under test)"
    )
    eval_episodes: int | None = Field(
        None, gt=0, description="Evaluation episodes per task (default: the protocol's; test: 50 only)"
    )
    eval_tasks: list[int] = Field(default_factory=lambda: [1, 2, 3, 4, 5], min_length=1, description="Task ids")
    max_steps: int = Field(1000, gt=0, description="Evaluation step budget (OGBench: 1000)")
    hd_max_steps: int | None = Field(
        None,
        gt=0,
        description="HD's evaluation step budget; None = the SCoTS code's for the dataset (1000, or 2000 on giant "
        "mazes, antmaze large and explore)",
    )
    chunk_episodes: int = Field(25, gt=0, description="Evaluation episodes per chunk task")
    seed: int = Field(0, ge=0, description="Seed of generation and augmentation")

    _known = field_validator("dataset")(_known_dataset)

    def resolved(self) -> dict[str, Any]:
        bad = set(self.train_overrides) - set(self.agents)
        if bad:
            raise ValueError(f"train_overrides: {sorted(bad)} not in agents")
        augment_spec(self.augment_profile, self.seed, self.augment_overrides, dataset=self.dataset)
        for agent in self.agents:
            agent_config(agent, self.train_profile, f"{self.dataset}.npz", self.train_overrides.get(agent, {}))
        protocol = PROTOCOLS[self.protocol]
        if self.protocol != "validation" and self.eval_episodes not in (None, protocol.episodes):
            raise ValueError(f"eval_episodes: the {self.protocol} protocol evaluates {protocol.episodes} per task")
        plan_cells([self.dataset], self.agents, seeds=self.seeds, protocol=protocol, suites=self.suites)
        episodes = self.eval_episodes or protocol.episodes
        EvaluateJob(checkpoint_id="-", tasks=self.eval_tasks, episodes=episodes, max_steps=self.max_steps)
        return self.model_dump(mode="json")


ChildSpec = GenerateJob | AugmentJob | TrainJob | EvaluateJob | PipelineJob


class SweepJob(_Spec):
    """A grid over config fields x seeds; expands into one child job per point."""

    kind: Literal["sweep"] = "sweep"
    base: Annotated[GenerateJob | AugmentJob | TrainJob | EvaluateJob | PipelineJob, Field(discriminator="kind")]
    grid: dict[str, list[Any]] = Field(
        default_factory=dict, description="Dotted field -> values, e.g. {'overrides.stitch.beta': [0, 1, 2]}"
    )
    seeds: list[int] = Field(default_factory=lambda: [0], description="Seeds; each grid point runs once per seed")

    def size(self) -> int:
        """Child jobs the sweep expands into: grid points x seeds."""
        return math.prod(len(v) for v in self.grid.values()) * len(self.seeds)

    def points(self) -> list[tuple[dict[str, Any], int]]:
        """(grid assignment, seed) of every child, in child order."""
        keys = list(self.grid)
        grid = itertools.product(*(self.grid[k] for k in keys))
        return [(dict(zip(keys, values, strict=True)), seed) for values in grid for seed in self.seeds]

    def child(self, point: dict[str, Any], seed: int) -> ChildSpec:
        """The base spec with `point`'s dotted fields set and `seed`; a ValueError names the bad key or field."""
        body = self.base.model_dump(mode="json")
        body["seed"] = seed
        for key, value in point.items():
            node = body
            parts = key.split(".")
            for part in parts[:-1]:
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    raise ValueError(f"grid key '{key}': '{part}' is not a mapping of fields")
            node[parts[-1]] = value
        return type(self.base).model_validate(body)

    def children(self) -> list[ChildSpec]:
        return [self.child(point, seed) for point, seed in self.points()]

    def resolved(self) -> dict[str, Any]:
        return {"kind": self.kind, **self.model_dump(mode="json")}


JobSpec = Annotated[
    GenerateJob | AugmentJob | TrainJob | EvaluateJob | PipelineJob | SweepJob, Field(discriminator="kind")
]


class JobRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    spec: JobSpec


def spec_hash(resolved: dict[str, Any]) -> str:
    """The config hash of a resolved job spec; its augmentation spec and agent config enter as their `identity`
    (a field added since, at its legacy value, leaves the hash of a job submitted before it unchanged)."""
    body = dict(resolved)
    if isinstance(body.get("augment"), dict):
        body["augment"] = identity(AugmentSpec.model_validate(body["augment"]))
    if isinstance(body.get("train"), dict):
        body["train"] = identity(config_model(body["train"]))
    return canonical_hash(body)


class StageProgress(BaseModel):
    total: int
    succeeded: int
    running: int
    pending: int
    failed: int


class JobOut(BaseModel):
    id: str
    kind: str
    status: str
    message: str
    spec: dict[str, Any]
    config_hash: str
    parent_id: str | None
    result: dict[str, Any] | None
    progress: dict[str, StageProgress] = Field(default_factory=dict)
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    children: list[str] = Field(default_factory=list)
    reused: list[str] = Field(
        default_factory=list, description="A sweep's cells answered by earlier succeeded jobs (not run again)"
    )


class PreviewCell(BaseModel):
    position: int = Field(description="The cell's place in the sweep's grid x seeds (0 for a single job)")
    kind: str
    point: dict[str, Any] = Field(description="The grid assignment and seed of a sweep's cell")
    config_hash: str
    action: Literal["reuse", "in_flight", "run"] = Field(
        description="reuse: a SUCCEEDED job of equal kind and config hash answers it; in_flight: such a job is "
        "PENDING or RUNNING (a single submission returns it); run: it would run"
    )
    job_id: str | None = Field(description="The job reused or in flight")
    estimate_core_hours: float | None = Field(
        description="Median measured core-hours of earlier jobs of the same kind and size; null: none exist"
    )
    estimate_from_jobs: int = Field(description="How many earlier jobs the estimate comes from")


class DryRunOut(BaseModel):
    """What a submission would do; nothing is stored."""

    dry_run: Literal[True] = True
    kind: str
    config_hash: str
    cells: list[PreviewCell]
    reuse: int
    in_flight: int
    run: int
    estimate_core_hours: float | None = Field(description="Total over the cells to run (null: no estimate at all)")
    estimate_note: str = Field(description="Which cells to run have no estimate")


class LineageNode(BaseModel):
    id: str
    missing: bool = Field(description="The artefact is referenced but no longer in the record")
    kind: str | None = None
    name: str | None = None
    sha256: str | None = None
    job_id: str | None = Field(None, description="The job that made it (null: uploaded)")
    job_kind: str | None = None
    job_status: str | None = None
    config_hash: str | None = None


class LineageEdge(BaseModel):
    source: str = Field(description="The input artefact")
    target: str = Field(description="The artefact computed from it")
    role: str = Field(description="source, phi, stitcher, invdyn, data, controller, agent")
    recorded_sha256: str | None = Field(description="The input's sha256 when it was used (null: not recorded)")
    sha256_matches: bool | None = Field(description="The input's current sha256 equals the recorded one")


class LineageOut(BaseModel):
    roots: list[str]
    nodes: list[LineageNode]
    edges: list[LineageEdge]
    truncated: bool


class ChunkOut(BaseModel):
    stage: str
    index: int
    status: str
    attempts: int
    error: str
    started_at: datetime | None
    finished_at: datetime | None
    seconds: float | None = Field(None, description="The task's own run time, as it reported it")
    node: str | None = Field(None, description="Ray node that ran the successful attempt")


class JobList(BaseModel):
    jobs: list[JobOut]
    next_page_token: str | None


class RunList(BaseModel):
    runs: list[dict[str, Any]] = Field(description="Succeeded runs, newest first: id, kind, status, params, metrics")
    next_page_token: str | None


class ArtifactOut(BaseModel):
    id: str
    job_id: str | None
    kind: str
    name: str
    sha256: str
    size_bytes: int
    meta: dict[str, Any]
    created_at: datetime
    verified: bool | None = Field(
        None, description="With ?verify=true: whether the file's sha256, recomputed now, equals `sha256`"
    )


class LogsOut(BaseModel):
    lines: list[dict[str, Any]]
    next_offset: int


class ErrorOut(BaseModel):
    """The body of every 4xx/5xx answer: a message (or, for a request that failed validation, FastAPI's list
    of the fields at fault)."""

    detail: str | list[Any]


# what a 4xx answer of the API looks like, in the schema (a 422 from FastAPI's own request validation lists the
# fields at fault; the service's own 422s say it in words)
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorOut, "description": text}
    for code, text in (
        (400, "A body that cannot be parsed (not JSON, not UTF-8)"),
        (401, "Missing or wrong bearer token"),
        (404, "No such job or artefact"),
        (409, "Conflict: a different body under the same Idempotency-Key, or the job already ended"),
        (410, "The artefact's file is gone"),
        (413, "Upload over the size limits"),
        (422, "A request, spec, filter or upload that is not valid"),
    )
}
