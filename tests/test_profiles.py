"""The profile table (`scots_core.profiles`): one `resolve()` over declarative rules, and the configs it gives
are the ones every cell, stage folder and service job was named by (their hashes pinned)."""

from __future__ import annotations

import pytest

from scots_core import profiles
from scots_core.agents import agent_config
from scots_core.config import augment_spec, config_hash
from scots_core.envs import parse_dataset_name

# config hashes of shipped cells (the reproduction's exports and stopped runs' stage folders are named by them)
PINS = {
    ("hd", "cpu", "pointmaze-medium-stitch-v0"): "adab071c50c9df2e",
    ("hd", "cpu", "pointmaze-large-stitch-v0"): "ca70de057d03c05d",
    ("hd", "cpu", "pointmaze-giant-stitch-v0"): "e9335453027bf53d",
    ("hd", "cpu", "antmaze-large-stitch-v0"): "708d667ee6a5d1ed",
    ("crl", "cpu", "antmaze-large-stitch-v0"): "bc45fd6c0dfaf9ac",
    ("hiql", "cpu", "antmaze-large-stitch-v0"): "41b700a543ac9210",
    ("gciql", "cpu", "antmaze-large-explore-v0"): "9ab6a14d08aaf21d",
    ("qrl", "smoke", None): "8449d6114fab1768",
    ("augment", "cpu", "antmaze-large-stitch-v0"): "e2129104a77609df",
    ("augment", "cpu", "antmaze-large-explore-v0"): "57d6624942476b5f",
}


@pytest.mark.parametrize("key", sorted(PINS, key=str))
def test_the_table_resolves_to_the_pinned_configs(key):
    agent, profile, dataset = key
    path = f"{dataset}.npz" if dataset else None
    cfg = augment_spec(profile, 0, None, path) if agent == "augment" else agent_config(agent, profile, path)
    assert config_hash(cfg)[:16] == PINS[key]


def test_rules_apply_from_general_to_specific_and_overrides_win():
    large = parse_dataset_name("pointmaze-large-stitch-v0")
    medium = parse_dataset_name("pointmaze-medium-stitch-v0")
    ant = parse_dataset_name("antmaze-large-explore-v0")
    # (cpu, *, *, *) then (cpu, pointmaze, *, *) then (cpu, pointmaze, large, *)
    high = profiles.resolve("hd.high", "cpu", large)
    assert high["denoiser"] == "mlp" and high["input_fourier"] == 4 and high["mask_fraction"] == 0.5
    assert "mask_fraction" not in profiles.resolve("hd.high", "cpu", medium)
    assert profiles.resolve("hd.planning", "cpu", large)["plan_select"] == "arrival"
    assert profiles.resolve("hd.planning", "cpu", medium) == {"plan_samples": 16, "project_support": "all"}
    # a deep merge: the explore rule changes φ's steps and keeps the profile's other φ fields and the family's
    aug = profiles.resolve("augment", "cpu", ant)
    assert aug["embed"]["steps"] == 10_000 and aug["embed"]["batch_size"] == 512
    assert aug["stitcher"]["steps"] == 12_000 and aug["stitcher"]["d_model"] == 128
    assert profiles.resolve("augment", "paper", ant) == {"stitcher": {"steps": 1_000_000}}
    assert profiles.resolve("augment", "paper", None) == {}
    # the config: profile, then OGBench's dataset values, then overrides
    cfg = agent_config("hd", "cpu", "pointmaze-large-stitch-v0.npz", {"high": {"mask_fraction": 0.25}})
    assert cfg.high.mask_fraction == 0.25 and cfg.high.input_fourier == 4
    assert cfg.high.horizon == int(20 * 1.5) + 1  # the large maze's subgoal scale on HD's 21 subgoals
    assert agent_config("crl", "smoke").latent_dim == 16 and agent_config("crl", "cpu").latent_dim == 256


def test_the_profile_type_names_every_profile_of_the_table():
    """`config.Profile` (what the service's job specs accept) and `profiles.PROFILES` (what the CLI and the
    scripts offer) are one list, and every parent is a profile."""
    from typing import get_args

    from scots_core.config import Profile

    assert set(get_args(Profile)) == set(profiles.PROFILES)
    assert set(profiles.PARENTS) | set(profiles.PARENTS.values()) <= set(profiles.PROFILES)


def test_unknown_profiles_and_sections_are_named():
    with pytest.raises(ValueError, match="unknown profile 'fast'"):
        profiles.resolve("augment", "fast")
    with pytest.raises(ValueError, match=r"unknown profile section 'hd\.middle'"):
        profiles.resolve("hd.middle", "cpu")
    with pytest.raises(ValueError, match="unknown profile 'fast'"):
        agent_config("gciql", "fast")
    # every rule names a known profile and known sections, in the table's key shape
    for key, sections in profiles.TABLE:
        assert len(key) == 4 and key[0] in profiles.PROFILES
        assert all(s in profiles.SECTIONS for s in sections), key


def test_cpu_long_is_cpu_with_antmaze_training_budgets():
    """`cpu-long` extends `cpu`: the same configs everywhere but the antmaze training budgets it sets (its own
    rules apply after every `cpu` rule, however specific), and on antmaze the augmentation is `cpu`'s with the
    paper's 5000 + 500 trajectories (the same models: φ, inverse dynamics and stitcher configs unchanged)."""
    assert profiles.lineage("cpu-long") == ["cpu", "cpu-long"] and profiles.lineage("cpu") == ["cpu"]
    for dataset in ("pointmaze-large-stitch-v0", "pointmaze-giant-stitch-v0", None):
        path = f"{dataset}.npz" if dataset else None
        for agent in ("hd", "crl", "hiql", "gciql"):
            assert agent_config(agent, "cpu-long", path) == agent_config(agent, "cpu", path), (agent, dataset)
    for dataset in ("antmaze-large-stitch-v0", "antmaze-giant-stitch-v0", "antmaze-medium-explore-v0"):
        path = f"{dataset}.npz"
        for agent in ("crl", "hiql", "gciql"):
            assert agent_config(agent, "cpu-long", path) == agent_config(agent, "cpu", path, {"steps": 200_000})
        hd_long, hd = agent_config("hd", "cpu-long", path), agent_config("hd", "cpu", path)
        assert hd_long.controller == agent_config(hd.controller.agent, "cpu", path, {"steps": 200_000})
        # the high level's 100k steps (its curve on the SCoTS data); nothing else of HD changes
        assert hd_long.high.steps == 100_000 and hd.high.steps == 20_000
        assert hd_long == hd.model_copy(
            update={"controller": hd_long.controller, "high": hd.high.model_copy(update={"steps": 100_000})}
        )
        aug_long, aug = augment_spec("cpu-long", 0, None, path), augment_spec("cpu", 0, None, path)
        assert (aug_long.stitch.num_train, aug_long.stitch.num_val) == (5000, 500)
        paper_count = aug.stitch.model_copy(update={"num_train": 5000, "num_val": 500})
        assert aug_long.model_copy(update={"profile": "cpu"}) == aug.model_copy(update={"stitch": paper_count})
    for dataset in ("pointmaze-large-stitch-v0", "pointmaze-giant-stitch-v0"):
        path = f"{dataset}.npz"
        assert augment_spec("cpu-long", 0, None, path).model_copy(update={"profile": "cpu"}) == augment_spec(
            "cpu", 0, None, path
        )
    # the controller the budget curve measured at 200k steps is the cell `cpu-long` trains
    crl = agent_config("crl", "cpu-long", "antmaze-large-stitch-v0.npz")
    assert crl.steps == 200_000 and crl.hidden == (256, 256, 256) and crl.latent_dim == 256
