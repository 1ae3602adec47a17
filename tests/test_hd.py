"""Hierarchical Diffuser: horizons, plan shape and endpoints, the subgoal pointer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from scots_core.agents import agent_config
from scots_core.agents.common import GCAgent
from scots_core.agents.hd import (
    HDPlanner,
    arrival_index,
    cut_plans_at_goal,
    fitted_high_horizon,
    train_hd_diffusers,
    with_planning,
)
from scots_core.datasets import Dataset, XYSupport


@pytest.fixture(scope="module")
def hd_models(stitch_small):
    _, ds = stitch_small
    cfg = agent_config("hd", "smoke", "pointmaze-medium-stitch-v0.npz")
    return ds, *train_hd_diffusers(ds, cfg, seed=0)


def test_high_horizon_fits_the_longest_episode():
    cfg = agent_config("hd", "paper", "pointmaze-medium-stitch-v0.npz")
    for rows, expected in ((201, 9), (1001, 21), (2001, 21), (60, 3)):
        terms = np.zeros(rows, bool)
        terms[-1] = True
        ds = Dataset(np.zeros((rows, 2), np.float32), np.zeros((rows, 2), np.float32), terms)
        assert fitted_high_horizon(ds, cfg) == expected


def test_plan_has_dense_length_and_exact_endpoints(hd_models):
    _ds, high, low, cfg = hd_models
    assert cfg.high.horizon == 9  # 201-row stitch episodes hold 9 subgoals 25 apart
    planner = HDPlanner(high, low, _Recorder(), cfg)
    start, goal = np.array([1.3, 0.7]), np.array([18.2, 19.9])
    plan = planner.plan(start, goal, np.random.default_rng(0))
    assert plan.shape == (8 * 25 + 1, 2)
    np.testing.assert_allclose(plan[0], start, atol=1e-6)
    np.testing.assert_allclose(plan[-1], goal, atol=1e-6)
    again = planner.plan(start, goal, np.random.default_rng(0))
    np.testing.assert_array_equal(plan, again)  # the episode's rng decides the plan
    one = planner.plan_batch(start[None], goal[None], np.random.default_rng(0))
    np.testing.assert_array_equal(one[0], plan)  # a batch of one draws what `plan` draws
    starts, goals = np.array([start, goal, [5.0, 5.0]]), np.array([goal, start, [9.0, 1.0]])
    many = planner.plan_batch(starts, goals, np.random.default_rng(1))
    assert many.shape == (3, 8 * 25 + 1, 2)
    np.testing.assert_allclose(many[:, 0], starts, atol=1e-6)
    np.testing.assert_allclose(many[:, -1], goals, atol=1e-6)


class _Recorder(GCAgent):
    """Records the goals the planner hands its controller; steps towards them."""

    name = "recorder"

    def __init__(self) -> None:
        super().__init__()
        self.goals: list[np.ndarray] = []

    @torch.no_grad()
    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        self.goals.append(goals[0].numpy().copy())
        return torch.zeros_like(observations)


def test_pointer_advances_by_pointer_step_and_replans(hd_models):
    _, high, low, cfg = hd_models
    rec = _Recorder()
    planner = HDPlanner(high, low, rec, cfg)
    line = np.stack([np.arange(101.0), np.zeros(101)], -1)  # a straight 101-point plan along x
    calls = []

    def fake_plan_many(xy, goal_xy, rngs, obs):
        calls.append(xy.copy())
        return [line] * len(xy)

    planner.plan_many = fake_plan_many  # type: ignore[method-assign]
    planner.reset(np.array([100.0, 0.0]), np.random.default_rng(0))
    planner.act(np.array([0.0, 0.0]))  # step 0: plan, pointer = 10
    assert rec.goals[-1][0] == 10
    planner.act(np.array([5.0, 0.0]))  # 5 away from plan[10]: keep it
    assert rec.goals[-1][0] == 10
    planner.act(np.array([9.5, 0.0]))  # within goal_tol = 1: advance by 10
    assert rec.goals[-1][0] == 20
    for _ in range(47):
        planner.act(rec.goals[-1].astype(np.float64))  # reach each subgoal in turn; clamped at the plan's end
    assert rec.goals[-1][0] == 100
    planner.act(np.array([99.5, 0.0]))  # step 50: replan, pointer back to 10
    assert len(calls) == 2 and rec.goals[-1][0] == 10


def test_skip_outside_sends_the_controller_past_plan_points_outside_the_support(hd_models):
    _, high, low, cfg = hd_models
    # a support of the strip 0 <= x < 101 along y in [0, 1), with the squares of x in [12, 27) left empty (a wall)
    xs = np.concatenate([np.arange(0.0, 12.0, 0.1), np.arange(27.0, 101.0, 0.1)])
    support = XYSupport.fit(np.stack([xs, np.full(len(xs), 0.5)], -1), resolution=0.5)
    line = np.stack([np.arange(101.0), np.full(101, 0.5)], -1)  # the plan walks x = 0, 1, ..., 100
    assert not support.contains(line[12:27]).any() and support.contains(line[:12]).all()
    for skip, first, second in ((False, 10, 20), (True, 10, 27)):
        rec = _Recorder()
        planner = HDPlanner(high, low, rec, cfg.model_copy(update={"skip_outside": skip}))
        planner.high = dataclasses.replace(high, support=support)  # the trained high level, with this support
        planner.plan_many = lambda xy, goal_xy, rngs, obs: [line] * len(xy)  # type: ignore[method-assign]
        planner.reset(np.array([100.0, 0.5]), np.random.default_rng(0))
        planner.act(np.array([0.0, 0.5]))  # step 0: pointer 10, inside the support
        assert rec.goals[-1][0] == first
        planner.act(np.array([9.5, 0.5]))  # reached: pointer 20, in the wall; skip_outside moves on to 27
        assert rec.goals[-1][0] == second
        planner.act(np.array([second - 0.5, 0.5]))  # reached: advance pointer_step from where it points
        assert rec.goals[-1][0] == second + 10
    with pytest.raises(ValueError, match=r"skip_outside.*high\.support_resolution"):
        agent_config(
            "hd", "smoke", "pointmaze-medium-stitch-v0.npz", {"skip_outside": True, "high": {"support_resolution": 0}}
        )
    no_support = cfg.model_copy(update={"high": cfg.high.model_copy(update={"support_resolution": 0})})
    with pytest.raises(ValueError, match="trained without one"):
        with_planning(no_support, {"skip_outside": True})
    assert with_planning(cfg, {"skip_outside": True}).skip_outside


def test_project_support_keeps_sampled_plans_inside_the_data_support(hd_models):
    ds, high, low, cfg = hd_models
    # the smoke planner (20 steps per level) draws plans that leave the data; projected, its subgoals cannot
    xy = ds.observations[:, :2]
    start, goal = xy[0].astype(np.float64), xy[len(xy) // 2].astype(np.float64)
    support = high.support
    assert support is not None
    starts, goals = np.repeat(start[None], 8, 0), np.repeat(goal[None], 8, 0)
    free = {}
    for mode in ("none", "subgoals", "all"):
        planner = HDPlanner(high, low, _Recorder(), cfg.model_copy(update={"project_support": mode}))
        plans = planner.plan_batch(starts, goals, np.random.default_rng(3))
        sub = plans[:, ::25]  # the subgoals: every 25th dense point
        np.testing.assert_allclose(plans[:, 0], starts, atol=1e-5)
        np.testing.assert_allclose(plans[:, -1], goals, atol=1e-5)
        free[mode] = (support.contains(sub).mean(), support.contains(plans).mean())
    assert free["none"][0] < 1.0  # the unprojected smoke planner leaves the support ...
    assert free["subgoals"][0] == 1.0 and free["all"] == (1.0, 1.0)  # ... the projected one does not
    with pytest.raises(ValueError, match=r"project_support.*high\.support_resolution"):
        agent_config(
            "hd",
            "smoke",
            "pointmaze-medium-stitch-v0.npz",
            {"project_support": "subgoals", "high": {"support_resolution": 0}},
        )
    no_support = cfg.model_copy(update={"high": cfg.high.model_copy(update={"support_resolution": 0})})
    with pytest.raises(ValueError, match="trained without one"):
        with_planning(no_support, {"project_support": "all"})
    assert with_planning(cfg, {"project_support": "all"}).project_support == "all"


class _ValueOf(GCAgent):
    """A controller whose V(s, g) is minus the xy distance, plus 10 per crossing of the wall x = 2; records
    the states it was asked about."""

    name = "value"

    def __init__(self) -> None:
        super().__init__()
        self.asked: list[torch.Tensor] = []

    def v(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        self.asked.append(s)
        crosses = ((s[:, 0] < 2) != (g[:, 0] < 2)).float()
        return -torch.linalg.norm(g[:, :2] - s[:, :2], dim=-1) - 10.0 * crosses

    def act(self, observations: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return torch.zeros(len(observations), 2)


def test_plan_select_value_follows_the_plan_the_controllers_value_rates_easiest(hd_models):
    _ds, high, low, cfg = hd_models
    ctrl = _ValueOf()
    planner = HDPlanner(high, low, ctrl, cfg.model_copy(update={"plan_select": "value", "plan_samples": 3}))
    planner.obs = np.array([0.0, 0.0, 7.0])  # a 3-d observation: the states keep its third entry
    t = 8 * 25 + 1
    line = np.linspace(0.0, 1.0, t)[:, None]
    straight = np.concatenate([line * 4.0, np.zeros((t, 1))], 1)  # 0 -> 4 along x: across the wall once
    detour = np.concatenate([line * 1.5, line * 3.0], 1)  # never crosses, and shorter
    zigzag = straight.copy()
    zigzag[1::2, 0] = 3.0  # across the wall at every step
    values = planner.plan_values(np.stack([straight, detour, zigzag]))
    # summed over the 8 pairs of consecutive subgoals (every 25th of the 201 points): the path's length, and
    # 10 per pair across the wall
    np.testing.assert_allclose(values[1], -np.linalg.norm([1.5, 3.0]), rtol=1e-5)
    np.testing.assert_allclose(values[0], -4.0 - 10.0, rtol=1e-5)
    assert planner.best(np.stack([straight, detour, zigzag])) == 1
    asked = ctrl.asked[0]
    assert asked.shape == (3 * 8, 3) and torch.all(asked[:, 2] == 7.0)
    with pytest.raises(ValueError, match="plan_select=value reads the controller's V"):
        agent_config(
            "hd", "smoke", "antmaze-medium-stitch-v0.npz", {"plan_select": "value", "controller": {"agent": "crl"}}
        )
    assert with_planning(cfg, {"plan_select": "value"}).plan_select == "value"


def test_path_outside_fraction_counts_the_length_of_a_jump_across_empty_squares():
    # data fills two 1 x 1 rooms, [0, 1) and [3, 4) along x, with an empty gap (a wall) between them
    g = np.arange(0.0, 1.0, 0.05)
    room = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    support = XYSupport.fit(np.concatenate([room, room + np.array([3.0, 0.0])]), resolution=0.5)
    inside = np.stack([np.linspace(0.1, 0.9, 20), np.full(20, 0.5)], -1)
    # 0.5 -> 3.5 along y = 0.5 (10 repeated points, one leap, 10 more): 1 of the 3 units is over occupied
    # squares ([0.5, 1) and [3, 3.5])
    jump = np.array([[0.5, 0.5], [3.5, 0.5]])
    dense = np.stack([np.linspace(0.5, 3.5, 61), np.full(61, 0.5)], -1)
    out = support.path_outside_fraction(np.stack([inside, np.repeat(jump, 10, 0)]))
    assert out[0] == 0.0
    assert abs(out[1] - 2 / 3) < 0.07  # read every 0.25 units along the path
    # a two-point leap is judged like the dense walk through the same squares
    np.testing.assert_allclose(support.path_outside_fraction(jump[None]), support.path_outside_fraction(dense[None]))


def test_plan_selection_follows_the_drawn_plan_least_outside_the_support(hd_models):
    ds, high, low, cfg = hd_models
    assert high.support is not None and high.support.resolution == 0.25  # fitted on the dense xy
    assert high.support.contains(ds.observations[:, :2]).all()
    cfg = cfg.model_copy(update={"plan_samples": 6})
    planner = HDPlanner(high, low, _Recorder(), cfg)
    start, goal = np.array([1.3, 0.7]), np.array([18.2, 19.9])
    drawn = planner.plan_batch(np.repeat(start[None], 6, 0), np.repeat(goal[None], 6, 0), np.random.default_rng(3))
    scores = high.support.path_outside_fraction(drawn)
    assert len(set(scores.round(6))) > 1  # the draws differ, so the choice means something
    chosen = planner.plan(start, goal, np.random.default_rng(3))
    np.testing.assert_array_equal(chosen, drawn[int(np.argmin(scores))])
    assert high.support.path_outside_fraction(chosen[None])[0] == scores.min()


def test_cut_at_goal_makes_a_plan_arrive_at_its_first_point_near_the_goal_and_stay(hd_models):
    # two 21-point plans to the goal (10, 0): one walks x = 0..14 through it and comes back to x = 9 (a loop),
    # one comes near it only at its end
    loop = np.stack([np.r_[np.arange(0.0, 15.0), np.arange(14.0, 8.0, -1.0)], np.zeros(21)], -1)
    late = np.stack([np.linspace(0.0, 10.0, 21), np.full(21, 3.0)], -1)
    late[-1] = [10.0, 0.0]
    goals = np.array([[10.0, 0.0], [10.0, 0.0]])
    cut = cut_plans_at_goal(np.stack([loop, late]), goals, 1.0)
    # loop: points 9, 10, 11 are within 1.0 of x = 10; from 9 on every point is the goal
    np.testing.assert_array_equal(cut[0, :9], loop[:9])
    np.testing.assert_array_equal(cut[0, 9:], np.repeat(goals[:1], 12, 0))
    np.testing.assert_array_equal(cut[1], late)  # only its last point is near: unchanged
    np.testing.assert_array_equal(loop[:, 0], np.r_[np.arange(0.0, 15.0), np.arange(14.0, 8.0, -1.0)])  # no aliasing
    # the planner cuts what it samples (so selection judges the cut plans) only when asked to
    _, high, low, cfg = hd_models
    start, goal = np.array([1.3, 0.7]), np.array([4.0, 1.0])
    cfg = with_planning(cfg, {"goal_tol": 5.0})  # the smoke planner's plans leap about: a wide enough tolerance
    plain = HDPlanner(high, low, _Recorder(), cfg).plan_batch(start[None], goal[None], np.random.default_rng(0))
    cutting = HDPlanner(high, low, _Recorder(), with_planning(cfg, {"cut_at_goal": True}))
    got = cutting.plan_batch(start[None], goal[None], np.random.default_rng(0))
    np.testing.assert_array_equal(got, cut_plans_at_goal(plain, goal[None], cfg.goal_tol))
    near = np.linalg.norm(plain[0] - goal, axis=-1) <= cfg.goal_tol
    assert near[:-1].any()  # the smoke plan passes near the goal early, so the cut changes something
    first = int(near.argmax())
    np.testing.assert_allclose(got[0, first:], np.repeat(goal[None], len(got[0]) - first, 0), atol=1e-6)


def test_plan_select_arrival_follows_the_plan_that_arrives_soonest_for_the_least_support(hd_models):
    # data fills a 10 x 1 corridor; the goal is at its far end. 21-point plans along it:
    g = np.arange(0.0, 10.0, 0.05)
    corridor = np.stack(np.meshgrid(g, np.arange(0.0, 1.0, 0.05)), -1).reshape(-1, 2)
    support = XYSupport.fit(corridor, resolution=0.5)
    t, goal = 21, np.array([9.5, 0.5])
    late = np.stack([np.linspace(0.5, 9.5, t), np.full(t, 0.5)], -1)  # walks there: x >= 8.5 from point 18
    looped = late.copy()  # within 1 by point 9 (x = 8.6), there at 10, back to x = 5.9 and returns
    looped[:11, 0] = np.linspace(0.5, 9.5, 11)
    looped[11:, 0] = np.r_[np.linspace(9.1, 5.9, 5), np.linspace(6.3, 9.5, 5)]
    leap = np.repeat(goal[None], t, 0)  # there by point 5, over a 2-unit-high wall it has no data above
    leap[0], leap[1:5] = late[0], [5.0, 3.0]
    plans = np.stack([late, looped, leap])
    np.testing.assert_array_equal(arrival_index(plans, 1.0), [18, 9, 5])
    np.testing.assert_array_equal(arrival_index(plans, 0.1), [20, 10, 5])
    outside = support.path_outside_fraction(plans)
    assert outside[0] == outside[1] == 0.0 and outside[2] > 0.5
    _, high, low, cfg = hd_models
    high = dataclasses.replace(high, support=support)
    pick = {
        sel: HDPlanner(high, low, _Recorder(), with_planning(cfg, {"plan_select": sel, "plan_samples": 3}))
        for sel in ("support", "arrival")
    }
    # support alone ties the two corridor plans and keeps the first drawn; arrival takes the loop's earlier
    # arrival (9 vs 18) and not the leap's (5, but more outside than the median of the three: 0)
    assert pick["support"].best(plans) == 0 and pick["arrival"].best(plans) == 1
    assert pick["arrival"].best(plans[[0, 2]]) == 0  # the median of two: halfway, and only the walk is below
    # among equal arrivals the one less outside: the loop, drawn after a copy of it with one point off the corridor
    bent = looped.copy()
    bent[15, 1] = 1.8
    both = np.stack([bent, looped, leap, leap])
    assert 0 < support.path_outside_fraction(bent[None])[0] < np.median(support.path_outside_fraction(both))
    assert arrival_index(both[:2], 1.0).tolist() == [9, 9] and pick["arrival"].best(both) == 1
    # a wider arrival radius (not the pointer's goal_tol) decides both the score and the cut
    wide = HDPlanner(high, low, _Recorder(), with_planning(cfg, {"plan_select": "arrival", "arrive_tol": 4.0}))
    assert (wide.arrive_radius, wide.cfg.goal_tol) == (4.0, cfg.goal_tol)
    assert arrival_index(plans, 4.0)[0] == 12  # x >= 5.5
    assert wide.best(plans[[0, 2]]) == 0  # the leap still lies above the median
    start, goal2 = np.array([1.3, 0.7]), np.array([4.0, 1.0])
    plain = HDPlanner(high, low, _Recorder(), cfg).plan_batch(start[None], goal2[None], np.random.default_rng(0))
    cutting = HDPlanner(high, low, _Recorder(), with_planning(cfg, {"cut_at_goal": True, "arrive_tol": 5.0}))
    got = cutting.plan_batch(start[None], goal2[None], np.random.default_rng(0))
    np.testing.assert_array_equal(got, cut_plans_at_goal(plain, goal2[None], 5.0))
    with pytest.raises(ValueError, match="plan_select=arrival weighs plans by the data's xy support"):
        bare = cfg.model_copy(update={"high": cfg.high.model_copy(update={"support_resolution": 0})})
        with_planning(bare, {"plan_select": "arrival"})


def test_plan_selection_needs_a_support():
    with pytest.raises(ValueError, match=r"high\.support_resolution"):
        agent_config(
            "hd", "smoke", "pointmaze-medium-stitch-v0.npz", {"plan_samples": 4, "high": {"support_resolution": 0}}
        )
    cfg = agent_config("hd", "smoke", "pointmaze-medium-stitch-v0.npz", {"plan_samples": 4})
    assert cfg.plan_samples == 4 and cfg.high.support_resolution == 0.25
    assert cfg.low.support_resolution == 0  # the low level is never scored
    assert with_planning(cfg, {"plan_samples": 8, "replan_every": 25}).replan_every == 25
    with pytest.raises(ValueError, match=r"high\.horizon: not a planning setting"):
        with_planning(cfg, {"high.horizon": 5})
    with pytest.raises(ValueError, match="plan_samples"):
        with_planning(cfg, {"plan_samples": "many"})  # a clear validation error, not a TypeError
    with pytest.raises(ValueError, match="trained without one"):
        bare_high = cfg.high.model_copy(update={"support_resolution": 0})
        no_support = cfg.model_copy(update={"plan_samples": 1, "high": bare_high})
        with_planning(no_support, {"plan_samples": 2})
    # the cpu profile follows the best of 16 plans, sampled projected onto the data's support (measured,
    # docs/results/hd-plans.md); smoke and paper draw one plan, unprojected
    for profile, n, projected in (("cpu", 16, "all"), ("smoke", 1, "none"), ("paper", 1, "none")):
        resolved = agent_config("hd", profile, "pointmaze-medium-stitch-v0.npz")
        assert resolved.plan_samples == n and resolved.high.support_resolution == 0.25
        assert resolved.project_support == projected
    assert agent_config("hd", "cpu", "pointmaze-medium-stitch-v0.npz", {"plan_samples": 1}).plan_samples == 1


def test_the_cpu_profile_runs_both_levels_on_the_mlp_denoiser_and_paper_keeps_the_dit():
    cpu = agent_config("hd", "cpu", "pointmaze-medium-stitch-v0.npz")
    for level, steps in ((cpu.high, 20_000), (cpu.low, 10_000)):
        shape = (level.denoiser, level.d_model, level.depth, level.batch_size, level.steps)
        assert shape == ("mlp", 256, 3, 256, steps)
    # on pointmaze the cpu high level also reads Fourier features of its subgoals; on large and giant it is also
    # masked on half its batches, and on large over 1.5x the paper's subgoal intervals; antmaze and paper do neither
    assert (cpu.high.horizon, cpu.low.horizon) == (21, 26)
    assert (cpu.high.input_fourier, cpu.low.input_fourier, cpu.high.mask_fraction, cpu.cut_at_goal) == (
        4,
        0,
        1.0,
        False,
    )
    large = agent_config("hd", "cpu", "pointmaze-large-stitch-v0.npz")
    assert (large.high.horizon, large.high.input_fourier, large.high.mask_fraction, large.low.mask_fraction) == (
        31,
        4,
        0.5,
        1.0,
    )
    giant = agent_config("hd", "cpu", "pointmaze-giant-stitch-v0.npz")
    ant = agent_config("hd", "cpu", "antmaze-large-explore-v0.npz")
    assert (giant.high.horizon, giant.high.input_fourier, giant.high.mask_fraction) == (41, 4, 0.5)
    # large and giant follow the soonest of their plans to arrive within half a cell of the goal, cut there
    for arriving in (large, giant):
        assert (arriving.plan_select, arriving.cut_at_goal, arriving.arrive_tol, arriving.goal_tol) == (
            "arrival",
            True,
            2.0,
            1.0,
        )
    for other in (cpu, ant, agent_config("hd", "paper", "pointmaze-giant-stitch-v0.npz")):
        assert (other.plan_select, other.cut_at_goal, other.arrive_tol) == ("support", False, None)
    assert (ant.high.horizon, ant.high.input_fourier, ant.high.mask_fraction, ant.cut_at_goal) == (41, 0, 1.0, False)
    assert agent_config("hd", "cpu", "antmaze-large-stitch-v0.npz").high.horizon == 21
    paper_point = agent_config("hd", "paper", "pointmaze-large-stitch-v0.npz")
    assert (paper_point.high.horizon, paper_point.high.input_fourier, paper_point.high.mask_fraction) == (21, 0, 1.0)
    assert not paper_point.cut_at_goal
    assert cpu.low.support_resolution == 0  # still never scored
    paper = agent_config("hd", "paper", "pointmaze-giant-stitch-v0.npz")
    assert (paper.high.denoiser, paper.low.denoiser, paper.high.horizon) == ("dit", "dit", 41)
    # an override still wins over the profile
    dit_low = agent_config("hd", "cpu", "pointmaze-medium-stitch-v0.npz", {"low": {"denoiser": "dit", "steps": 3000}})
    assert (dit_low.low.denoiser, dit_low.low.steps, dit_low.high.denoiser) == ("dit", 3000, "mlp")


def test_the_plan_support_survives_a_checkpoint_round_trip_in_both_formats(hd_models):
    from scots_core.checkpoints import stitcher_from_state, stitcher_state

    _, high, _, _ = hd_models
    state = stitcher_state(high, 2)
    assert isinstance(state["support"]["occupied_bits"], bytes)  # not a tensor: stays on the CPU on any device
    back = stitcher_from_state(state, "cpu").support
    assert back is not None and high.support is not None
    np.testing.assert_array_equal(back.occupied, high.support.occupied)
    old = {k: v for k, v in state["support"].items() if not k.startswith("occupied_")}
    old["occupied"] = torch.from_numpy(high.support.occupied.astype(np.uint8))  # checkpoints before the bits
    legacy = stitcher_from_state({**state, "support": old}, "cpu").support
    assert legacy is not None
    np.testing.assert_array_equal(legacy.occupied, high.support.occupied)


def _weights(model) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.ema.parameters()]


def test_training_at_several_strides_leaves_out_those_no_episode_fits(stitch_small):
    from scots_core.datasets import Normalizer
    from scots_core.diffusion import train_stitcher

    _, ds = stitch_small
    xy = Dataset(ds.observations[:, :2].copy(), ds.actions, ds.terminals)
    norm = Normalizer.fit(xy.observations)
    cfg = agent_config("hd", "smoke", "pointmaze-medium-stitch-v0.npz").high.model_copy(update={"horizon": 9})
    # 201-row episodes: 9 subgoals fit at stride 25 (201 rows), not at 30 (241 rows)
    one = train_stitcher(xy, norm, cfg, seed=0, stride=25).model
    listed = train_stitcher(xy, norm, cfg, seed=0, stride=[25]).model
    left_out = train_stitcher(xy, norm, cfg, seed=0, stride=[25, 30]).model
    for a, b, c in zip(_weights(one), _weights(listed), _weights(left_out), strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)  # the same draws: one stride is the int
    short = cfg.model_copy(update={"horizon": 4})  # 76 / 91 rows: both strides fit, so batches differ
    both = train_stitcher(xy, norm, short, seed=0, stride=[25, 30]).model
    single = train_stitcher(xy, norm, short, seed=0, stride=25).model
    assert any(not torch.equal(a, b) for a, b in zip(_weights(both), _weights(single), strict=True))
    with pytest.raises(ValueError, match="no episode has 241 rows"):
        train_stitcher(xy, norm, cfg, seed=0, stride=[30, 35])
    with pytest.raises(ValueError, match="strides must be >= 1"):
        train_stitcher(xy, norm, cfg, seed=0, stride=[0, 25])


def test_hd_strides_are_validated_and_reach_both_levels(stitch_small, monkeypatch):
    import scots_core.agents.hd as hd

    with pytest.raises(ValueError, match="high_strides: the smallest must be subgoal_stride"):
        agent_config("hd", "smoke", "pointmaze-medium-stitch-v0.npz", {"high_strides": [30, 50]})
    with pytest.raises(ValueError, match="low_strides: the smallest must be 1"):
        agent_config("hd", "smoke", "pointmaze-medium-stitch-v0.npz", {"low_strides": [2]})
    cfg = agent_config(
        "hd", "smoke", "pointmaze-medium-stitch-v0.npz", {"high_strides": [25, 50], "low_strides": [1, 2]}
    )
    seen = {}
    real = hd.train_stitcher

    def spy(dataset, normalizer, level_cfg, seed, on_log=None, stride=1, prefix="", device=None, resume=None):
        seen[prefix] = stride
        return real(
            dataset, normalizer, level_cfg, seed, on_log, stride=stride, prefix=prefix, device=device, resume=resume
        )

    monkeypatch.setattr(hd, "train_stitcher", spy)
    train_hd_diffusers(stitch_small[1], cfg, seed=0)
    assert seen == {"hd_high": (25, 50), "hd_low": (1, 2)}
    paper = agent_config("hd", "paper", "pointmaze-medium-stitch-v0.npz")
    assert paper.high_strides == () and paper.low_strides == ()  # the paper: one stride per level


def test_episodes_replanning_together_draw_the_plans_each_draws_alone(hd_models):
    _ds, high, low, cfg = hd_models
    planner = HDPlanner(high, low, _Recorder(), cfg.model_copy(update={"plan_samples": 3}))
    starts = np.array([[1.3, 0.7], [5.0, 5.0], [9.0, 1.0]])
    goals = np.array([[18.2, 19.9], [1.0, 9.0], [17.0, 3.0]])
    together = planner.plan_many(starts, goals, [np.random.default_rng(k) for k in range(3)], np.zeros((3, 2)))
    for k in range(3):
        np.testing.assert_array_equal(together[k], planner.plan(starts[k], goals[k], np.random.default_rng(k)))
    # the rows a network forward runs on do not change a row's output from ROW_FLOOR rows on (what makes
    # lockstep episodes equal to lone ones): checked on this machine's kernels, for the controller's forward
    from scots_core.agents.policy import ROW_FLOOR, floor_rows

    net = torch.nn.Sequential(torch.nn.Linear(4, 64), torch.nn.GELU(), torch.nn.Linear(64, 2))
    x = torch.randn(3 * ROW_FLOOR, 4)
    with torch.inference_mode():
        full = net(x)
        for n in (1, 2, 3, ROW_FLOOR, 2 * ROW_FLOOR + 1):
            assert torch.equal(floor_rows(net, x[:n]), full[:n])
