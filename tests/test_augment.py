from __future__ import annotations

import hashlib
import json

import numpy as np
import ogbench
import pytest
from typer.testing import CliRunner

from scots_core import provenance
from scots_core.agents.hd import HDConfig
from scots_core.cli import app
from scots_core.config import augment_spec, config_hash, identity, parse_overrides
from scots_core.datasets import save_npz

runner = CliRunner()


def test_profiles_and_overrides():
    paper = augment_spec("paper")
    assert paper.embed.hidden == (512, 512, 512) and paper.embed.steps == 1_000_000
    assert paper.stitcher.d_model == 256 and paper.stitcher.depth == 8 and paper.stitcher.ema == 0.9999
    assert (paper.stitch.k_neighbours, paper.stitch.k_density, paper.stitch.alpha, paper.stitch.beta) == (10, 30, 1, 2)
    assert augment_spec("paper", dataset="pointmaze-giant-stitch-v0.npz").embed.discount == 0.995
    spec = augment_spec("cpu", overrides=parse_overrides(["stitch.beta=4", "embed.hidden=[32, 32]"]))
    assert spec.stitch.beta == 4.0 and spec.embed.hidden == (32, 32)
    assert config_hash(spec) != config_hash(augment_spec("cpu"))
    assert config_hash(augment_spec("cpu")) == config_hash(augment_spec("cpu"))
    # a field added later is left out of the hash at its legacy value: the hash is the one of the dump without it
    # (what a config saved before the field existed dumps to), and at any other value it is another config
    dump = spec.model_dump(mode="json")
    del dump["stitcher"]["input_fourier"], dump["stitcher"]["mask_fraction"]
    assert (
        config_hash(spec)
        == hashlib.sha256(json.dumps(dump, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    )
    assert config_hash(type(spec).model_validate(dump)) == config_hash(spec)
    fourier = augment_spec(
        "cpu", overrides=parse_overrides(["stitch.beta=4", "embed.hidden=[32, 32]", "stitcher.input_fourier=4"])
    )
    assert config_hash(fourier) != config_hash(spec)
    assert identity(fourier)["stitcher"]["input_fourier"] == 4 and "input_fourier" not in identity(spec)["stitcher"]
    # HD's config and its nested stitcher configs each leave out their own legacy fields
    hd = HDConfig()
    hd_dump = hd.model_dump(mode="json")
    for level in ("high", "low"):
        del hd_dump[level]["input_fourier"], hd_dump[level]["mask_fraction"]
    del hd_dump["cut_at_goal"], hd_dump["arrive_tol"]
    assert identity(hd) == hd_dump
    assert identity(hd.model_copy(update={"cut_at_goal": True}))["cut_at_goal"] is True
    assert identity(hd.model_copy(update={"arrive_tol": 2.0}))["arrive_tol"] == 2.0
    with pytest.raises(ValueError, match="betta"):
        augment_spec("cpu", overrides=parse_overrides(["stitch.betta=4"]))
    with pytest.raises(ValueError, match="must look like"):
        parse_overrides(["stitch.beta"])

    # junction refinement: the stitcher checkpoint is the same model on J-state windows of any displacement
    cpu = augment_spec("cpu")
    assert cpu.refine.junction_horizon == 0 and cpu.denoiser_config() == cpu.stitcher
    junction = augment_spec("cpu", overrides={"refine": {"junction_horizon": 9}})
    model = junction.denoiser_config()
    assert (model.horizon, model.min_xy_displacement, junction.stitcher.horizon) == (9, 0.0, 26)
    assert model.model_copy(update={"horizon": 26, "min_xy_displacement": 2.0}) == cpu.stitcher
    for bad in (1, 2):
        with pytest.raises(ValueError, match="junction_horizon must be 0"):
            augment_spec("cpu", overrides={"refine": {"junction_horizon": bad}})
    with pytest.raises(ValueError, match=r"refine.junction_horizon \(30\) must be below stitcher.horizon \(26\)"):
        augment_spec("cpu", overrides={"refine": {"junction_horizon": 30}})


def test_augment_smoke_through_the_cli(tmp_path, stitch_small):
    _, ds = stitch_small
    src = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    out = tmp_path / "aug"
    args = ["augment", str(src), "--out", str(out), "--profile", "smoke", "--seed", "1", "--replay-samples", "300"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    train = out / "pointmaze-medium-stitch-v0-augmented.npz"
    loaded = ogbench.load_dataset(str(train), compact_dataset=True)
    spec = augment_spec("smoke", seed=1)
    length = 6 + 3 * 5  # smoke: H = 26 default? no: smoke keeps H = 26 and 4 segments
    length = 26 + (spec.stitch.segments - 1) * 25
    assert loaded["observations"].shape == (spec.stitch.num_train * length, 2)
    assert (out / "pointmaze-medium-stitch-v0-augmented-val.npz").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config_hash"] == config_hash(spec)
    assert manifest["machine"] == provenance.machine()  # the CPU whose float kernels made these bytes
    for rel, entry in manifest["files"].items():
        assert hashlib.sha256((out / rel).read_bytes()).hexdigest() == entry["sha256"], rel
    assert {"checkpoints/phi.pt", "checkpoints/invdyn.pt", "checkpoints/stitcher.pt"} <= set(manifest["files"])
    m = manifest["metrics"]
    assert m["augmented"]["data/length_mean"] == length
    assert "data/junction_error_mean" in m["stitched (unrefined)"]
    assert "original" in res.output and "augmented" in res.output
    assert not list(out.glob(".augment-*"))  # staging folder removed

    # reuse all three checkpoints: same stitch -> same unrefined trajectories, no training
    out2 = tmp_path / "aug2"
    ck = out / "checkpoints"
    res = runner.invoke(
        app,
        [
            *args[:3],
            str(out2),
            *args[4:],
            "--phi",
            str(ck / "phi.pt"),
            "--invdyn",
            str(ck / "invdyn.pt"),
            "--stitcher",
            str(ck / "stitcher.pt"),
        ],
    )
    assert res.exit_code == 0, res.output
    a = np.load(train)["observations"]
    b = np.load(out2 / train.name)["observations"]
    np.testing.assert_allclose(a, b, atol=1e-5)

    # junction refinement: the same φ and inverse dynamics, a stitcher trained on 7-state windows; only the 5
    # states around each junction are generated, every other state is one of the dataset's own, bit for bit
    out3 = tmp_path / "aug3"
    junction = [*args[:3], str(out3), *args[4:], "--phi", str(ck / "phi.pt"), "--invdyn", str(ck / "invdyn.pt")]
    # (no redraws: the smoke stitcher's draws rarely stay inside the 12 episodes' 0.1-unit support grid)
    res = runner.invoke(app, [*junction, "--set", "refine.junction_horizon=7", "--set", "refine.resample_invalid=0"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((out3 / "manifest.json").read_text())
    assert manifest["spec"]["refine"]["junction_horizon"] == 7 and manifest["spec"]["stitcher"]["horizon"] == 26
    from scots_core.checkpoints import load_stitcher

    assert load_stitcher(out3 / "checkpoints" / "stitcher.pt").cfg.horizon == 7
    obs = np.load(out3 / train.name)["observations"].reshape(spec.stitch.num_train, length, 2)
    generated = np.zeros(length, bool)
    for j in range(25, length - 1, 25):
        generated[j - 2 : j + 3] = True
    real = {tuple(r) for r in ds.observations.tolist()}
    assert all(tuple(r) in real for r in obs[:, ~generated].reshape(-1, 2).tolist())
    assert not any(tuple(r) in real for r in obs[:, generated].reshape(-1, 2).tolist())
    assert manifest["metrics"]["augmented"]["data/unrefined_window_fraction"] == 0
    # a stitcher trained for whole windows cannot refine junction windows: a clear error, nothing written
    out4 = tmp_path / "aug4"
    reuse = [*args[:3], str(out4), *args[4:], "--phi", str(ck / "phi.pt"), "--stitcher", str(ck / "stitcher.pt")]
    res = runner.invoke(app, [*reuse, "--set", "refine.junction_horizon=7"])
    assert res.exit_code == 2 and "--stitcher: the reused stitcher samples 26-state windows" in res.output, res.output
    assert "junction_horizon" in res.output and "invdyn" not in res.output  # failed before training anything
    assert not (out4 / "manifest.json").exists()
    res = runner.invoke(app, [*args[:3], str(out4), *args[4:], "--set", "refine.junction_horizon=26"])
    assert res.exit_code == 2 and "junction_horizon (26) must be below stitcher.horizon (26)" in res.output


def test_augment_bad_input_leaves_nothing(tmp_path):
    bad = tmp_path / "pointmaze-medium-stitch-v0.npz"
    bad.write_bytes(b"\x00" * 100)
    out = tmp_path / "aug"
    res = runner.invoke(app, ["augment", str(bad), "--out", str(out), "--profile", "smoke"])
    assert res.exit_code == 2 and "not a readable npz archive" in res.output
    assert not out.exists() or not any(out.iterdir())
    res = runner.invoke(app, ["augment", str(bad), "--out", str(out), "--profile", "smokey"])
    assert res.exit_code == 2 and "unknown profile 'smokey'" in res.output
    res = runner.invoke(app, ["augment", str(bad), "--out", str(out), "--set", "stitch.k_neighbours=0"])
    assert res.exit_code == 2 and "k_neighbours" in res.output


def test_augment_stopped_midway_resumes_where_it_stopped_and_gives_the_same_files(tmp_path, stitch_small, monkeypatch):
    """A run stopped during refinement (a kill, a session's end) leaves its stage folder; the same call again
    reuses the trained models and the finished parts, and writes the bytes an uninterrupted run writes. A
    failure (an exception) leaves nothing."""
    from scots_core import augment as aug

    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", stitch_small[1])
    spec = augment_spec("smoke", 0, parse_overrides(["stitch.chunk_trajectories=3"]))  # 8 trajectories: 3 parts
    assert aug.chunk_ranges(spec) == [(0, 3), (3, 3), (6, 2)]
    clean = aug.augment(data, tmp_path / "clean", spec)

    real_refine, calls, stopping = aug.refine_part, [], [True]

    def stop_at_the_second(part, models, spec_, first, stats=None):
        calls.append(first)
        if stopping[0] and len(calls) == 2:
            raise SystemExit(143)  # a stop (a SIGTERM handler's exit), not a failure
        return real_refine(part, models, spec_, first, stats)

    monkeypatch.setattr(aug, "refine_part", stop_at_the_second)
    out = tmp_path / "resumed"
    with pytest.raises(SystemExit):
        aug.augment(data, out, spec)
    (stage,) = out.glob(".augment-*")
    assert sorted(p.name for p in (stage / "checkpoints").iterdir()) == ["invdyn.pt", "phi.pt", "stitcher.pt"]
    assert sorted(p.name for p in (stage / "parts").iterdir()) == [
        "refined-0-3.json", "refined-0-3.npy", "stitched-0-3.npy", "stitched-3-3.npy", "stitched-6-2.npy"
    ]  # fmt: skip
    assert not (out / "manifest.json").exists()  # no artefact yet

    calls.clear()
    stopping[0] = False
    trained = []
    monkeypatch.setattr(aug, "train_models", lambda *a, **k: trained.append(1) or {})
    resumed = aug.augment(data, out, spec)
    assert calls == [3, 6] and trained == []  # only the parts left, nothing trained again
    for f in ("pointmaze-medium-stitch-v0-augmented.npz", "pointmaze-medium-stitch-v0-augmented-val.npz"):
        assert (out / f).read_bytes() == (tmp_path / "clean" / f).read_bytes()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["resumed"] == {"checkpoints": ["invdyn", "phi", "stitcher"], "stitched_parts": 3,
                                            "refined_parts": 1}  # fmt: skip
    assert not list(out.glob(".augment-*")) and resumed.train_path.exists() and clean.train_path.exists()

    def fail(*a, **k):
        raise RuntimeError("disk full")

    other = tmp_path / "failed"
    monkeypatch.undo()
    monkeypatch.setattr(aug, "refine_part", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        aug.augment(data, other, spec)
    assert not any(other.iterdir())  # a failure leaves no stage folder and no artefact


def test_config_hashes_of_the_shipped_profiles_are_pinned():
    """The hashes name stage folders (a stopped augmentation resumes by them), cells and service jobs: a change
    here orphans every stopped run and idempotency key made before it. When a profile's values change, that is
    intended: update the pin. When only a field was added, give it a `LEGACY` value instead (config.identity).
    The first pin is the hash of the spec recorded in the pointmaze manifests made before input_fourier existed."""
    pins = {
        ("cpu", "pointmaze-medium-stitch-v0.npz", 1): "466f197836eab12d",
        ("cpu", "pointmaze-medium-stitch-v0.npz", 2): "67a8a48e16151231",
        ("paper", "antmaze-large-stitch-v0.npz", 2): "bd089c7ad766171e",
    }
    got = {key: config_hash(augment_spec(key[0], dataset=key[1], overrides={"threads": key[2]}))[:16] for key in pins}
    assert got == pins
