"""Hierarchical Diffuser (HD) as SCoTS runs it: two boundary-conditioned DiT diffusers on xy + a GC controller.

Training (both levels on the same xy data, each on its own window index, normaliser fitted on that xy):
    high level: H_h subgoals `subgoal_stride` (25) steps apart = windows of (H_h - 1)·25 + 1 dense rows
                subsampled every 25 rows;
    low level:  H_l = 26 dense xy states.
Both are the stitcher's model and loss (ε-prediction, endpoints fixed by inpainting, mask strategy, EMA).
When no episode is long enough for H_h subgoals (the original 201-row stitch episodes: at most 9), the
high horizon is lowered to what fits and the resolved config records it.

Planning, at step 0 and every `replan_every` steps: sample H_h subgoals from the current xy to the goal
xy, then one 26-state segment between each consecutive pair (one batch), and join the segments without
their duplicate joints: (H_h - 1)·25 + 1 dense xy points.
With `plan_samples` = N > 1, each replan samples N plans in the same two batched calls and follows the one
whose path lies least outside the training data's xy support (the high level's `support_resolution` grid,
fitted on the dense xy it was trained on; ties go to the first drawn). Only the data is consulted, never
the maze map: a plan through a wall crosses squares no training state ever occupied.
Execution: the controller (GCIQL for pointmaze and antmaze explore, CRL for antmaze stitch) is given the current
observation with its xy replaced by plan[p]; the pointer p starts at `pointer_step` (10 with GCIQL, 5 with CRL)
and advances by it, clamped to the plan's end, whenever ||xy - plan[p]|| <= `goal_tol` (1.0 GCIQL, 3.0 CRL).
With `skip_outside`, a p whose point lies outside the xy support moves on to the next point inside it: a
subgoal in a wall can never be reached, and the controller would push against the wall until the next replan.
With `project_support`, sampling itself is constrained (a projected diffusion sampler): at every DDIM step the
predicted clean plan's points outside the xy support are moved into the nearest supported square before the
next step, so the rest of the plan is denoised around them (the high level's subgoals, or both levels).
With `cut_at_goal`, every sampled plan arrives, then stays: from its first point within `arrive_tol` (else
`goal_tol`) of the goal on, every point is the goal itself. A planner trained without "arrive, then stay"
windows (high.mask_strategy off) spends a whole plan's length moving, so a goal nearer than that is passed and
reached again by a loop; the cut stops the controller there. Plan selection judges the cut plans. (Measured
on pointmaze large it changes little: such a planner's loops rarely pass the goal, and one trained with
high.mask_fraction = 0.5 already stops; docs/results/hd-plans.md.) `arrive_tol` widens the cut's
radius alone (the pointer keeps goal_tol): a plan that crosses the goal's cell off its centre has arrived too.
With plan_select=arrival, the followed plan is, among the drawn plans no more outside the xy support than their
median, the one whose first point within `arrive_tol` of the goal comes soonest (then the least outside). Near
the goal this takes the plan that goes there over one that fills its length with a loop; the median keeps out
the plans that arrive early by leaping through a wall (a score adding the outside length as delay let them in:
on giant they leap over walls 4 units thick, little length against hundreds of steps saved).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from scots_core.agents.common import GCAgent
from scots_core.agents.crl import CRLConfig
from scots_core.agents.gciql import GCIQLConfig
from scots_core.agents.policy import floor_rows
from scots_core.config import StitcherConfig
from scots_core.datasets import Dataset, Normalizer, XYSupport
from scots_core.device import DeviceLike, module_device, resolve_device, to_numpy, to_tensor
from scots_core.diffusion import StitcherModel, train_stitcher
from scots_core.resume import Resume

# planners never refine, so the low level keeps no xy support grid (StitcherConfig.support_resolution); the high
# level keeps one (HIGH_SUPPORT) for plan selection (plan_samples > 1), fitted on the dense xy it trains on
LEVEL_DEFAULTS: dict[str, Any] = {"steps": 1_000_000, "batch_size": 64, "support_resolution": 0.0}
HIGH_SUPPORT: dict[str, Any] = {"support_resolution": 0.25}  # maze units; a maze cell is 4 x 4
# the SCoTS release's controller settings (low_horizon, goal_tol) per controller agent
CONTROLLER_TRACKING: dict[str, dict[str, float]] = {
    "gciql": {"pointer_step": 10, "goal_tol": 1.0},
    "crl": {"pointer_step": 5, "goal_tol": 3.0},
}
# the fields that change how a trained planner acts, not what it learnt: evaluation may override them
PLANNING_FIELDS: tuple[str, ...] = (
    "plan_samples",
    "replan_every",
    "pointer_step",
    "goal_tol",
    "skip_outside",
    "project_support",
    "plan_select",
    "cut_at_goal",
    "arrive_tol",
)
ControllerConfig = Annotated[GCIQLConfig | CRLConfig, Field(discriminator="agent")]


class HDConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    # field -> the value that reproduces the behaviour from before the field was added (config.identity)
    LEGACY: ClassVar[dict[str, Any]] = {"cut_at_goal": False, "arrive_tol": None}  # 2026-12-23, 2026-12-24

    agent: Literal["hd"] = Field("hd", description="Agent name")
    high: StitcherConfig = Field(
        default_factory=lambda: StitcherConfig(horizon=21, **{**LEVEL_DEFAULTS, **HIGH_SUPPORT}),
        description="High-level diffuser over subgoals (horizon 21; 41 for giant)",
    )
    low: StitcherConfig = Field(
        default_factory=lambda: StitcherConfig(horizon=26, **LEVEL_DEFAULTS), description="Low-level diffuser, dense xy"
    )
    subgoal_stride: int = Field(25, gt=0, description="Dense steps between consecutive high-level subgoals")
    high_strides: tuple[int, ...] = Field(
        (),
        description="Train the high level on windows at these subgoal strides (one drawn per batch; the smallest "
        "must be subgoal_stride), so its plans learn to span more of an episode. () = subgoal_stride only (the paper)",
    )
    low_strides: tuple[int, ...] = Field(
        (),
        description="Train the low level on 26-state windows at these row strides (the smallest must be 1), so it "
        "can fill the longer gaps between subgoals of high_strides. () = stride 1 only (the paper)",
    )
    replan_every: int = Field(50, gt=0, description="Env steps between plans")
    pointer_step: int = Field(10, gt=0, description="Subgoal pointer start and advance (low_horizon; 5 for CRL)")
    goal_tol: float = Field(1.0, gt=0, description="Pointer advances when xy is this close to the subgoal (3 for CRL)")
    controller: ControllerConfig = Field(
        default_factory=GCIQLConfig,
        description="Low-level controller (GCIQL, or CRL on antmaze stitch), trained when none is given",
    )
    plan_samples: int = Field(
        1,
        ge=1,
        description="Plans sampled per replan; the one least outside the data's xy support is followed "
        "(needs high.support_resolution > 0). 1 = the paper",
    )
    skip_outside: bool = Field(
        False,
        description="Never send the controller to a plan point outside the data's xy support: the pointer moves on "
        "to the next point inside it (needs high.support_resolution > 0). False = the paper",
    )
    project_support: Literal["none", "subgoals", "all"] = Field(
        "none",
        description="Projected sampling: at every DDIM step, move the predicted clean plan's points that lie outside "
        "the data's xy support into the nearest supported square ('subgoals': the high level's; 'all': both "
        "levels'; needs high.support_resolution > 0). 'none' = the paper",
    )
    plan_select: Literal["support", "value", "arrival"] = Field(
        "support",
        description="Which of the plan_samples plans is followed: 'support', the one least outside the data's xy "
        "support; 'value', the one whose consecutive subgoals the controller's own value V(s, g) rates easiest "
        "to reach (summed over the plan; GCIQL controllers); 'arrival', of the plans no more outside the support "
        "than their median, the one that comes within arrive_tol of the goal soonest",
    )
    cut_at_goal: bool = Field(
        False,
        description="Cut every sampled plan at its first point within arrive_tol (else goal_tol) of the goal: from "
        "there on it stays at the goal (for a high level trained without the mask strategy). False = the paper",
    )
    arrive_tol: float | None = Field(
        None,
        gt=0,
        description="Radius around the goal within which a plan has arrived (cut_at_goal, plan_select=arrival); "
        "the pointer keeps goal_tol. None = goal_tol",
    )
    threads: int = Field(2, gt=0, description="torch threads while training")

    @model_validator(mode="after")
    def _plan_selection_needs_a_support(self) -> HDConfig:
        if self.plan_select == "arrival" and not self.high.support_resolution:
            raise ValueError(
                "plan_select=arrival weighs plans by the data's xy support: set high.support_resolution > 0"
            )
        if self.plan_select == "value" and self.controller.agent != "gciql":
            raise ValueError(
                f"plan_select=value reads the controller's V(s, g): GCIQL has one, {self.controller.agent} not"
            )
        if self.plan_samples > 1 and not self.high.support_resolution:
            raise ValueError("plan_samples > 1 scores plans on the data's xy support: set high.support_resolution > 0")
        if self.skip_outside and not self.high.support_resolution:
            raise ValueError("skip_outside reads the data's xy support: set high.support_resolution > 0")
        if self.project_support != "none" and not self.high.support_resolution:
            raise ValueError("project_support projects onto the data's xy support: set high.support_resolution > 0")
        if self.high_strides and min(self.high_strides) != self.subgoal_stride:
            raise ValueError(f"high_strides: the smallest must be subgoal_stride ({self.subgoal_stride})")
        if self.low_strides and min(self.low_strides) != 1:
            raise ValueError("low_strides: the smallest must be 1 (the dense plan's own spacing)")
        return self


def xy_dataset(dataset: Dataset) -> Dataset:
    """The dataset reduced to xy observations (the planner's state space)."""
    return Dataset(np.ascontiguousarray(dataset.observations[:, :2]), dataset.actions, dataset.terminals)


def fitted_high_horizon(dataset: Dataset, cfg: HDConfig) -> int:
    """The configured high horizon, lowered to the most subgoals one episode holds."""
    return fitted_config(cfg, int(dataset.episode_lengths.max())).high.horizon


def fitted_config(cfg: HDConfig, longest_episode: int) -> HDConfig:
    """`cfg` as training resolves it on data whose longest episode has `longest_episode` rows: the high horizon
    lowered to the most subgoals such an episode holds (what a trained checkpoint's config records)."""
    h = min(cfg.high.horizon, (longest_episode - 1) // cfg.subgoal_stride + 1)
    if h == cfg.high.horizon:
        return cfg
    return cfg.model_copy(update={"high": cfg.high.model_copy(update={"horizon": h})})


def train_hd_diffusers(
    dataset: Dataset,
    cfg: HDConfig,
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    device: DeviceLike = None,
    resume: Resume | None = None,
) -> tuple[StitcherModel, StitcherModel, HDConfig]:
    """(high, low, resolved cfg); both levels are trained on `dataset`'s xy, on `device`; `resume` keeps each
    level's loop state (stages "hd_high" and "hd_low", `scots_core.resume`)."""
    dev = resolve_device(device)
    torch.set_num_threads(cfg.threads)
    xy = xy_dataset(dataset)
    cfg = fitted_config(cfg, int(xy.episode_lengths.max()))
    if cfg.high.horizon < 3:
        raise ValueError(f"episodes too short for the high level: need >= {2 * cfg.subgoal_stride + 1} rows")
    norm = Normalizer.fit(xy.observations)
    high_stride = cfg.high_strides or cfg.subgoal_stride
    high = train_stitcher(
        xy, norm, cfg.high, seed, on_log, stride=high_stride, prefix="hd_high", device=dev, resume=resume
    ).model
    low_stride = cfg.low_strides or 1
    low = train_stitcher(
        xy, norm, cfg.low, seed + 1, on_log, stride=low_stride, prefix="hd_low", device=dev, resume=resume
    ).model
    return high, low, cfg


@dataclass
class _Episode:
    """One slot's episode in an `HDPlanner`: its goal, its noise generator, its steps so far, the dense xy plan
    it follows, the plan points inside the xy support (skip_outside) and the pointer into the plan."""

    goal: np.ndarray
    rng: np.random.Generator
    steps: int = 0
    plan: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    inside: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    pointer: int = 0


class HDPlanner:
    """Stateful policy for episodes in lockstep (`BatchPolicy`): `start(slot, goal, rng)` per episode, then
    `act_batch(slots, obs)` every step; `reset`/`act` are slot 0's. The episodes that replan at a step draw
    their plans in one batched call per level, each episode's noise from its own generator in the order one
    episode alone draws it, so an episode's plans do not depend on which episodes share its step. Each model
    runs on the device its weights are on (numpy in and out)."""

    def __init__(self, high: StitcherModel, low: StitcherModel, controller: GCAgent, cfg: HDConfig):
        self.high, self.low, self.controller, self.cfg = high, low, controller, cfg
        self.episodes: dict[int, _Episode] = {}  # slot -> its episode
        self.obs = np.zeros(2)  # the last observation act_batch saw (plan_values builds its states on it)

    @property
    def plan_xy(self) -> np.ndarray:
        """Slot 0's plan."""
        return self.episodes[0].plan

    @property
    def pointer(self) -> int:
        """Slot 0's pointer into its plan."""
        return self.episodes[0].pointer

    def plan(self, xy: np.ndarray, goal_xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Dense xy plan [(H_h - 1)·stride + 1, 2] from xy to goal_xy: the best of `plan_samples` drawn."""
        return self.plan_many(xy[None], goal_xy[None], [rng], np.asarray(self.obs)[None])[0]

    def plan_many(
        self, xy: np.ndarray, goal_xy: np.ndarray, rngs: list[np.random.Generator], obs: np.ndarray
    ) -> list[np.ndarray]:
        """One plan per episode (xy [E, 2] -> goal_xy [E, 2], episode e drawing from rngs[e]; obs [E, d] its last
        observations, which plan_select=value reads): the best of `plan_samples` drawn for each, all drawn in
        one batched call per level."""
        n = self.cfg.plan_samples
        plans = self._sample(np.repeat(xy, n, 0), np.repeat(goal_xy, n, 0), rngs, n)
        groups = plans.reshape(len(rngs), n, *plans.shape[1:])
        return [grp[self.best(grp, o)] if n > 1 else grp[0] for grp, o in zip(groups, obs, strict=True)]

    def support(self) -> XYSupport:
        """The high level's xy support (plan selection and skip_outside read it)."""
        if self.high.support is None:
            raise ValueError("this HD checkpoint has no xy support to read plans with (high.support_resolution = 0)")
        return self.high.support

    def best(self, plans: np.ndarray, obs: np.ndarray | None = None) -> int:
        """Index of the plan [N, T, 2] to follow (the first among equals): the least outside the high level's xy
        support, with plan_select=value the one the controller's value rates best (`plan_values`, from `obs`),
        with plan_select=arrival the soonest to arrive (`arrival_index`) of those no more outside than the median."""
        if self.cfg.plan_select == "value":
            return int(np.argmax(self.plan_values(plans, obs)))
        outside = self.support().path_outside_fraction(plans)
        if self.cfg.plan_select == "arrival":
            # the better-supported half (at or below the median), then the soonest arrival, then the least outside
            arrival = np.where(outside <= np.median(outside), arrival_index(plans, self.arrive_radius), plans.shape[1])
            return int(np.lexsort((outside, arrival))[0])
        return int(np.argmin(outside))

    @property
    def arrive_radius(self) -> float:
        """The distance from the goal at which a plan has arrived (arrive_tol, else goal_tol)."""
        return self.cfg.arrive_tol if self.cfg.arrive_tol is not None else self.cfg.goal_tol

    def plan_values(self, plans: np.ndarray, obs: np.ndarray | None = None) -> np.ndarray:
        """[N, T, 2] dense plans -> [N]: the controller's V(s, g) summed over each plan's consecutive subgoals
        (every subgoal_stride points, and the end). With rewards of -1 per step V(s, g) is minus the discounted
        steps from s to g, so the sum is highest for the plan the controller expects to follow fastest, and a
        pair across a wall (a long way round, or none) weighs heavily. States are `obs` (default: the last
        observation given to `act_batch`) with their xy replaced by the plan's, as the controller's goals are."""
        t = plans.shape[1]
        idx = np.unique(np.r_[np.arange(0, t, self.cfg.subgoal_stride), t - 1])
        n, k = plans.shape[0], len(idx)
        base = np.asarray(self.obs if obs is None else obs, np.float32)
        states = np.repeat(base[None, None], n, 0).repeat(k, 1)
        states[..., :2] = plans[:, idx]
        s, g = states[:, :-1].reshape(n * (k - 1), -1), states[:, 1:].reshape(n * (k - 1), -1)
        dev = module_device(self.controller)
        with torch.inference_mode():
            v = floor_rows(self.controller.v, to_tensor(s, dev), to_tensor(g, dev))  # type: ignore[attr-defined]
        return to_numpy(v).reshape(n, k - 1).sum(1).astype(np.float64)

    def plan_batch(self, xy: np.ndarray, goal_xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """B dense plans [B, (H_h - 1)·stride + 1, 2] from xy [B, 2] to goal_xy [B, 2], sampled in two batched
        calls (B = 1 draws exactly what `plan` draws with plan_samples = 1)."""
        return self._sample(xy, goal_xy, [rng], len(xy))

    def _sample(self, xy: np.ndarray, goal_xy: np.ndarray, rngs: list[np.random.Generator], rows: int) -> np.ndarray:
        """Dense plans for xy [len(rngs)·rows, 2] -> goal_xy: group g (rows g·rows ... ) draws its noise from
        rngs[g], the high level's first, then the low level's."""
        mode = self.cfg.project_support
        xy32, goal32 = xy.astype(np.float32), goal_xy.astype(np.float32)
        h_shape = (rows, self.high.cfg.horizon, xy.shape[1])
        noise = np.concatenate([r.standard_normal(h_shape).astype(np.float32) for r in rngs])
        sub = self.high.sample_with_noise(xy32, goal32, noise, project=mode != "none")
        b, h = sub.shape[:2]
        low = replace(self.low, support=self.support()) if mode == "all" else self.low  # the levels share one xy
        l_shape = (rows * (h - 1), low.cfg.horizon, xy.shape[1])
        noise = np.concatenate([r.standard_normal(l_shape).astype(np.float32) for r in rngs])
        seg = low.sample_with_noise(sub[:, :-1].reshape(-1, 2), sub[:, 1:].reshape(-1, 2), noise, project=mode == "all")
        seg = seg.reshape(b, h - 1, -1, 2)
        plans = np.concatenate([seg[:, :, :-1].reshape(b, -1, 2), sub[:, -1:]], axis=1)
        return cut_plans_at_goal(plans, goal_xy, self.arrive_radius) if self.cfg.cut_at_goal else plans

    def start(self, slot: int, goal: np.ndarray, rng: np.random.Generator) -> None:
        self.episodes[slot] = _Episode(np.asarray(goal, np.float64), rng)

    def reset(self, goal: np.ndarray, rng: np.random.Generator) -> None:
        self.start(0, goal, rng)

    def target(self, pointer: int, slot: int = 0) -> int:
        """The plan index the controller of `slot` is sent to for `pointer`: `pointer` itself, or with
        `skip_outside` the first index from it whose point lies inside the xy support (the plan's end if none)."""
        if not self.cfg.skip_outside:
            return pointer
        ep = self.episodes[slot]
        later = np.flatnonzero(ep.inside[pointer:])
        return pointer + int(later[0]) if len(later) else len(ep.plan) - 1

    def act_batch(self, slots: np.ndarray, obs: np.ndarray) -> np.ndarray:
        slots, obs = np.asarray(slots, np.int64), np.asarray(obs)
        self.obs = obs[-1]
        eps = [self.episodes[int(s)] for s in slots]
        replan = [i for i, ep in enumerate(eps) if ep.steps % self.cfg.replan_every == 0]
        if replan:
            goals = np.stack([eps[i].goal[:2] for i in replan])
            new = self.plan_many(obs[replan, :2], goals, [eps[i].rng for i in replan], obs[replan])
            for i, plan in zip(replan, new, strict=True):
                ep = eps[i]
                ep.plan = plan
                if self.cfg.skip_outside:
                    ep.inside = self.support().contains(plan)
                ep.pointer = self.target(min(self.cfg.pointer_step, len(plan) - 1), int(slots[i]))
        fresh = set(replan)
        for i, ep in enumerate(eps):
            if i not in fresh and np.linalg.norm(obs[i, :2] - ep.plan[ep.pointer]) <= self.cfg.goal_tol:
                ep.pointer = self.target(min(ep.pointer + self.cfg.pointer_step, len(ep.plan) - 1), int(slots[i]))
            ep.steps += 1
        sub_goals = np.array(obs, np.float32)
        sub_goals[:, :2] = np.stack([ep.plan[ep.pointer] for ep in eps])
        dev = module_device(self.controller)
        with torch.inference_mode():
            o = to_tensor(np.asarray(obs, np.float32), dev)
            return to_numpy(floor_rows(self.controller.act, o, to_tensor(sub_goals, dev))).astype(np.float64)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.act_batch(np.zeros(1, np.int64), np.asarray(obs)[None])[0]


def arrival_index(plans: np.ndarray, tol: float) -> np.ndarray:
    """[B, T, 2] plans -> [B]: the index of each plan's first point within `tol` of its goal, its last point (a
    sampled plan ends exactly there, so every plan arrives by index T - 1)."""
    near = np.linalg.norm(plans - plans[:, -1:], axis=-1) <= tol
    return near.argmax(1)


def cut_plans_at_goal(plans: np.ndarray, goal_xy: np.ndarray, tol: float) -> np.ndarray:
    """[B, T, 2] plans, [B, 2] goals -> the plans with every point from the first within `tol` of its goal on
    replaced by the goal (a plan that never comes that close is unchanged)."""
    plans = np.array(plans, copy=True)
    goal_xy = np.asarray(goal_xy, plans.dtype)
    near = np.linalg.norm(plans - goal_xy[:, None], axis=-1) <= tol  # [B, T]
    first = np.where(near.any(1), near.argmax(1), plans.shape[1])  # [B]; T = never
    after = np.arange(plans.shape[1])[None] >= first[:, None]
    plans[after] = np.broadcast_to(goal_xy[:, None], plans.shape)[after]
    return plans


def with_planning(cfg: HDConfig, planning: dict[str, Any]) -> HDConfig:
    """`cfg` with planning-time fields (`PLANNING_FIELDS`) replaced, validated; any other key is an error."""
    samples = planning.get("plan_samples", 1)  # a non-integer is left to the model's own validation error
    reads_support = {"plan_samples > 1": isinstance(samples, int) and samples > 1}
    reads_support["skip_outside"] = planning.get("skip_outside") is True
    reads_support["project_support"] = planning.get("project_support", "none") != "none"
    for name, on in reads_support.items():
        if on and not cfg.high.support_resolution:
            raise ValueError(
                f"{name} reads the data's xy support, and this HD was trained without one "
                "(high.support_resolution = 0): retrain it with high.support_resolution > 0"
            )
    unknown = sorted(set(planning) - set(PLANNING_FIELDS))
    if unknown:
        raise ValueError(
            f"{', '.join(unknown)}: not a planning setting of a trained HD (expected {', '.join(PLANNING_FIELDS)})"
        )
    return HDConfig.model_validate({**cfg.model_dump(), **planning})
