"""Pydantic request/response schemas. Job specs reuse the core's config models, so the REST schema, the
client's YAML files, the DB's JSON column and artefact provenance all come from one source."""

from __future__ import annotations

import itertools
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from scots_core.config import augment_spec, config_hash
from scots_core.envs import parse_dataset_name
from scots_core.generate import default_generate_config


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class GenerateJob(_Spec):
    """Generate an OGBench-protocol dataset (train + val npz)."""

    kind: Literal["generate"] = "generate"
    dataset: str = Field(description="Dataset name, e.g. pointmaze-medium-stitch-v0")
    episodes: int | None = Field(None, gt=0, description="Training episodes (default: OGBench's)")
    episode_length: int | None = Field(None, ge=2, description="Rows per episode (default: OGBench's)")
    seed: int = Field(0, ge=0, description="Root seed")
    chunk_episodes: int = Field(250, gt=0, description="Episodes per chunk task")

    @field_validator("dataset")
    @classmethod
    def _known(cls, v: str) -> str:
        parse_dataset_name(v)
        return v

    def resolved(self) -> dict[str, Any]:
        cfg = default_generate_config(
            self.dataset, episodes=self.episodes, episode_length=self.episode_length, seed=self.seed
        )
        return {"kind": self.kind, "generate": cfg.model_dump(mode="json"), "chunk_episodes": self.chunk_episodes}


class AugmentJob(_Spec):
    """Run SCoTS on a stored dataset artefact."""

    kind: Literal["augment"] = "augment"
    dataset_id: str = Field(description="Artefact id of the training npz to augment (from upload or a generate job)")
    profile: Literal["smoke", "cpu", "paper"] = Field("cpu", description="Config profile")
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


class SweepJob(_Spec):
    """A grid over config fields x seeds; expands into one child job per point."""

    kind: Literal["sweep"] = "sweep"
    base: Annotated[GenerateJob | AugmentJob, Field(discriminator="kind")]
    grid: dict[str, list[Any]] = Field(
        default_factory=dict, description="Dotted field -> values, e.g. {'overrides.stitch.beta': [0, 1, 2]}"
    )
    seeds: list[int] = Field(default_factory=lambda: [0], description="Seeds; each grid point runs once per seed")

    def children(self) -> list[GenerateJob | AugmentJob]:
        keys = list(self.grid)
        out: list[GenerateJob | AugmentJob] = []
        for values in itertools.product(*(self.grid[k] for k in keys)):
            for seed in self.seeds:
                body = self.base.model_dump(mode="json")
                body["seed"] = seed
                for key, value in zip(keys, values, strict=True):
                    node = body
                    parts = key.split(".")
                    for p in parts[:-1]:
                        node = node.setdefault(p, {})
                    node[parts[-1]] = value
                out.append(type(self.base).model_validate(body))
        return out

    def resolved(self) -> dict[str, Any]:
        return {"kind": self.kind, **self.model_dump(mode="json")}


JobSpec = Annotated[GenerateJob | AugmentJob | SweepJob, Field(discriminator="kind")]


class JobRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    spec: JobSpec


def spec_hash(resolved: dict[str, Any]) -> str:
    class _Wrap(BaseModel):
        model_config = ConfigDict(extra="allow")

    return config_hash(_Wrap(**resolved))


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


class JobList(BaseModel):
    jobs: list[JobOut]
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


class LogsOut(BaseModel):
    lines: list[dict[str, Any]]
    next_offset: int
