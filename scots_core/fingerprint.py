"""Protocol fingerprints: what an evaluation's number was measured under, as fields plus one hash.

Two success rates belong in one table cell only when they were measured the same way: the same goal suite
(and suite seed), evaluation seeds, episodes, step budget, HD planning settings and controller, on agents
trained from the same data (dataset sha256, augmentation config hash), with the same OGBench. The fields come
from the evaluation's settings and the checkpoint's config.json; the hash is the sha256 of their canonical
JSON, and tables group by it (`service.jobs.results`, `experiments/reproduce.py`'s export).

A cell's seeds share one fingerprint, so every field is the same for all seeds of one protocol: the evaluation
seeds as their offset from the training seed (`eval_seed_offset`: 1000 on the validation protocol, 7000 on the
test one), the controller by agent and config hash (not its seed), augmented training data by the data it
augmented (`dataset_sha256`) and the augmentation's config hash without its seed (`augment_config_hash`: the
three per-seed augmentations of one spec share it).
"""

from __future__ import annotations

import json
from importlib import metadata
from pathlib import Path
from typing import Any

from scots_core.config import canonical_hash

FINGERPRINT_FIELDS = (
    "suite",
    "suite_seed",
    "eval_seed_offset",
    "episodes",
    "tasks",
    "max_steps",
    "planning",
    "controller",
    "dataset_sha256",
    "augment_config_hash",
    "ogbench",
)


def ogbench_version() -> str:
    try:
        return metadata.version("ogbench")
    except metadata.PackageNotFoundError:
        return "absent"


def fingerprint_hash(fields: dict[str, Any]) -> str:
    return canonical_hash({k: fields.get(k) for k in FINGERPRINT_FIELDS})[:16]


def checkpoint_inputs(checkpoint: Path | None) -> dict[str, Any]:
    """The planning settings, controller, training data and training seed of a checkpoint directory (None: the
    oracle, seed 0)."""
    if checkpoint is None or not (Path(checkpoint) / "config.json").is_file():
        return {"planning": None, "controller": None, "dataset_sha256": None, "augment_config_hash": None, "seed": 0}
    saved = json.loads((Path(checkpoint) / "config.json").read_text())
    planning = controller = None
    if saved.get("agent") == "hd":
        from scots_core.agents.hd import PLANNING_FIELDS

        cfg = saved.get("config", {})
        planning = {k: cfg[k] for k in sorted(PLANNING_FIELDS) if k in cfg}
        own = saved.get("controller") or {"agent": cfg.get("controller", {}).get("agent")}
        controller = {"agent": own.get("agent"), "config_hash": own.get("config_hash")}
    shas = list(saved.get("dataset_sha256") or [])
    augmentations = saved.get("augmentation") or [None] * len(shas)
    return {
        "planning": planning,
        "controller": controller,
        "dataset_sha256": [a["input_sha256"] if a else sha for sha, a in zip(shas, augmentations, strict=False)]
        or None,
        "augment_config_hash": [a["recipe_hash"] if a else None for a in augmentations] if any(augmentations) else None,
        "seed": int(saved.get("seed", 0)),
    }


def eval_fingerprint(
    checkpoint: Path | None,
    suite: dict[str, Any],
    eval_seed: int,
    episodes: int,
    max_steps: int,
    planning: dict[str, Any] | None = None,
    controller: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """{"fields": ..., "hash": ...} of an evaluation of `checkpoint` (a directory, or None for the oracle) on
    `suite` (the record `evaluate.suite_plan` returns). `planning`: planning overrides of this evaluation;
    `controller`: the record of a controller that replaces the HD's own (`check_controller`)."""
    inputs = checkpoint_inputs(checkpoint)
    if planning and inputs["planning"] is not None:
        inputs["planning"] = dict(sorted({**inputs["planning"], **planning}.items()))
    if controller is not None:
        inputs["controller"] = {k: controller.get(k) for k in ("agent", "config_hash")}
    train_seed = inputs.pop("seed")
    heldout = suite.get("name") == "heldout"
    fields = {
        "suite": suite.get("name"),
        "suite_seed": suite.get("suite_seed") if heldout else None,
        "eval_seed_offset": int(eval_seed) - train_seed,
        "episodes": int(episodes),
        "tasks": None if heldout else list(suite.get("tasks", [])),
        "max_steps": int(max_steps),
        **inputs,
        "ogbench": ogbench_version(),
    }
    return {"fields": fields, "hash": fingerprint_hash(fields)}


def differing_fields(fingerprints: list[dict[str, Any]]) -> list[str]:
    """The fingerprint fields whose values are not all equal across `fingerprints` (each a `fields` dict)."""
    return [k for k in FINGERPRINT_FIELDS if len({json.dumps(f.get(k), sort_keys=True) for f in fingerprints}) > 1]
