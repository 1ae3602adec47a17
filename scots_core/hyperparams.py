"""OGBench's per-dataset hyperparameters (impls/hyperparameters.sh, each agent's get_config), as one table.

Keyed by maze family (`pointmaze`, `antmaze`) and dataset type (`navigate`, `stitch`, `explore`); the maze
size adds the giant-maze rules (γ 0.995, HD's 41-subgoal high level). Every profile of every agent reads
its dataset defaults from here, and overrides still win over them.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from scots_core.envs import DatasetName, parse_dataset_name
from scots_core.errors import UnknownNameError


class DatasetHyperparams(BaseModel):
    """The values OGBench sets per dataset; `alpha` is the actor weight per agent (HIQL's: AWR temperature)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    alpha: dict[str, float] = Field(description="agent -> α (DDPG+BC weight; HIQL: AWR temperature)")
    actor_p_traj: float = Field(ge=0, le=1, description="Actor goals from the same trajectory's future")
    actor_p_random: float = Field(ge=0, le=1, description="Actor goals drawn uniformly from the dataset")


_NAVIGATE_GOALS = {"actor_p_traj": 1.0, "actor_p_random": 0.0}
_STITCH_GOALS = {"actor_p_traj": 0.5, "actor_p_random": 0.5}
_EXPLORE_GOALS = {"actor_p_traj": 0.0, "actor_p_random": 1.0}
_POINT = {"gciql": 0.003, "crl": 0.03, "qrl": 0.0003, "hiql": 3.0}
_ANT = {"gciql": 0.3, "crl": 0.1, "qrl": 0.003, "hiql": 3.0}

TABLE: dict[tuple[str, str], DatasetHyperparams] = {
    ("pointmaze", "navigate"): DatasetHyperparams(alpha=_POINT, **_NAVIGATE_GOALS),
    ("pointmaze", "stitch"): DatasetHyperparams(alpha=_POINT, **_STITCH_GOALS),
    ("pointmaze", "explore"): DatasetHyperparams(alpha={**_POINT, "hiql": 10.0}, **_EXPLORE_GOALS),
    ("antmaze", "navigate"): DatasetHyperparams(alpha=_ANT, **_NAVIGATE_GOALS),
    ("antmaze", "stitch"): DatasetHyperparams(alpha=_ANT, **_STITCH_GOALS),
    ("antmaze", "explore"): DatasetHyperparams(
        alpha={"gciql": 0.01, "crl": 0.003, "qrl": 0.001, "hiql": 10.0}, **_EXPLORE_GOALS
    ),
}
GIANT_DISCOUNT = 0.995  # OGBench's γ on giant mazes (0.99 elsewhere)
GIANT_HD_SUBGOALS = 41  # HD's high-level horizon on giant stitch and explore sets (21 elsewhere)


def dataset_kind(path: str | os.PathLike[str]) -> DatasetName | None:
    """The OGBench dataset a file holds, from its name (`…/pointmaze-large-stitch-v0-augmented.npz`)."""
    stem = re.sub(r"(-augmented)?(-val)?(\.npz)?$", "", Path(path).name)
    try:
        return parse_dataset_name(stem)
    except UnknownNameError:
        return None


def long_horizon(kind: DatasetName | None) -> bool:
    """Giant mazes and antmaze explore: 2001-state augmented trajectories and HD's 41-subgoal high level
    (the SCoTS release's task configs)."""
    return kind is not None and (kind.maze == "giant" or (kind.robot == "ant" and kind.dataset_type == "explore"))


def augment_defaults(kind: DatasetName | None) -> dict[str, dict[str, object]]:
    """The dataset's defaults for the augmentation: γ of φ on giant mazes, N = 80 segments where long."""
    out: dict[str, dict[str, object]] = {}
    if kind is not None and kind.maze == "giant":
        out["embed"] = {"discount": GIANT_DISCOUNT}
    if long_horizon(kind):
        out["stitch"] = {"episode_steps": 2001}
    return out


def hd_high_horizon(kind: DatasetName | None) -> int:
    """HD's high-level horizon: 41 subgoals on giant mazes and antmaze explore, 21 elsewhere."""
    return GIANT_HD_SUBGOALS if long_horizon(kind) else 21


def hd_controller(kind: DatasetName | None) -> str:
    """HD's low-level controller: CRL on antmaze stitch sets, GCIQL elsewhere (the SCoTS release)."""
    if kind is not None and kind.robot == "ant" and kind.dataset_type == "stitch":
        return "crl"
    return "gciql"


def hd_step_budget(kind: DatasetName | None) -> int:
    """HD's evaluation step budget in the SCoTS code (not OGBench's 1000): 1000 on medium/large pointmaze
    stitch and antmaze-medium-stitch, 2000 on giant mazes, antmaze large/giant stitch and both explore sets."""
    if kind is None:
        return 1000
    if kind.maze == "giant" or (kind.robot == "ant" and (kind.dataset_type == "explore" or kind.maze == "large")):
        return 2000
    return 1000


def agent_defaults(agent: str, kind: DatasetName | None) -> dict[str, object]:
    """The dataset's defaults for one agent's config (empty for an unknown dataset)."""
    if kind is None:
        return {}
    hp = TABLE[(kind.family, kind.dataset_type)]
    out: dict[str, object] = {"actor_p_traj": hp.actor_p_traj, "actor_p_random": hp.actor_p_random}
    if kind.maze == "giant":
        out["discount"] = GIANT_DISCOUNT
    if agent in hp.alpha:
        out["alpha"] = hp.alpha[agent]
    return out
