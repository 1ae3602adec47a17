from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from scots_core.checkpoints import stitcher_from_state, stitcher_state
from scots_core.config import RefineConfig, StitcherConfig
from scots_core.datasets import Normalizer, XYSupport
from scots_core.device import native_bf16, use_bf16
from scots_core.diffusion import (
    StartFrame,
    StitcherModel,
    alpha_sigma,
    apply_mask_strategy,
    build_dit,
    ddim_inpaint,
    diffusion_loss,
    train_stitcher,
)
from scots_core.refine import refine_trajectories

TINY = StitcherConfig(horizon=6, d_model=16, depth=1, heads=2, steps=20, batch_size=8, ema=0.5, sample_steps=3)


def test_linear_vp_schedule_values():
    t = torch.tensor([0.0, 0.5, 1.0])
    alpha, sigma = alpha_sigma(t)
    expected = [math.exp(-(19.9) * v**2 / 4 - 0.1 * v / 2) for v in (0.0, 0.5, 1.0)]
    np.testing.assert_allclose(alpha.numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose((alpha**2 + sigma**2).numpy(), 1.0, rtol=1e-6)


def test_mask_strategy_arrives_then_stays():
    x = torch.arange(12, dtype=torch.float32).reshape(1, 6, 2)
    y = apply_mask_strategy(x, 2)
    np.testing.assert_array_equal(y[0, :3], x[0, :3])
    np.testing.assert_array_equal(y[0, 3:], x[0, 2:3].expand(3, 2))


def test_mask_fraction_masks_that_share_of_the_batches(monkeypatch):
    """At 1 every batch is masked and the draws are the paper's; below 1 one uniform per batch decides."""
    import scots_core.diffusion as diffusion
    from scots_core.datasets import Dataset

    obs = np.random.default_rng(0).normal(size=(60, 2)).astype(np.float32)
    terminals = np.zeros(60, np.float32)
    terminals[29::30] = 1
    ds = Dataset(obs, np.zeros_like(obs), terminals)
    norm = Normalizer.fit(obs)
    masked: list[int] = []
    real = diffusion.apply_mask_strategy

    def counting(x0, m):
        masked.append(m)
        return real(x0, m)

    monkeypatch.setattr(diffusion, "apply_mask_strategy", counting)
    cfg = TINY.model_copy(update={"steps": 400})
    runs = {}
    for frac in (1.0, 0.25):
        masked.clear()
        runs[frac] = (train_stitcher(ds, norm, cfg.model_copy(update={"mask_fraction": frac}), seed=0), list(masked))
    assert len(runs[1.0][1]) == 400 and all(0 <= m < cfg.horizon - 1 for m in runs[1.0][1])
    assert 60 < len(runs[0.25][1]) < 140  # binomial(400, 0.25): 100 ± 8.7
    legacy = train_stitcher(ds, norm, cfg, seed=0)  # the field's default is the legacy behaviour, draw for draw
    for a, b in zip(legacy.model.ema.parameters(), runs[1.0][0].model.ema.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="mask_fraction"):
        StitcherConfig(mask_fraction=0.0)


def test_loss_only_counts_free_entries():
    torch.manual_seed(0)
    model = build_dit(2, TINY)
    x0 = torch.randn(4, 6, 2)
    t = torch.full((4,), 0.3)
    eps = torch.randn(4, 6, 2)
    base = diffusion_loss(model, x0, t, eps)
    eps2 = eps.clone()
    eps2[:, 0] += 100.0  # the fixed entries' noise is never used: xt there is clean x0, and no loss there
    eps2[:, -1] -= 100.0
    with torch.no_grad():
        np.testing.assert_allclose(float(diffusion_loss(model, x0, t, eps2)), float(base), rtol=1e-6)
    # zero-initialised output layer predicts 0 -> loss = mean of eps² over the free entries
    np.testing.assert_allclose(float(base), float((eps[:, 1:-1] ** 2).mean()), rtol=1e-5)


def test_inpainted_endpoints_are_exact():
    torch.manual_seed(0)
    model = build_dit(2, TINY)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)  # a non-trivial denoiser
    first, last = torch.randn(5, 2), torch.randn(5, 2)
    x = ddim_inpaint(model, first, last, 6, 3, 0.5, torch.randn(5, 6, 2))
    assert torch.equal(x[:, 0], first) and torch.equal(x[:, -1], last)
    norm = Normalizer(mean=np.array([3.0, -2.0], np.float32), std=np.array([2.0, 0.5], np.float32))
    sm = StitcherModel(model.eval(), norm, TINY)
    f, g = np.random.default_rng(0).normal(size=(2, 5, 2)).astype(np.float32)
    w = sm.sample(f, g, np.random.default_rng(1))
    assert np.array_equal(w[:, 0], f) and np.array_equal(w[:, -1], g)


def test_start_frame_coordinates_and_scale():
    g = torch.tensor([[[1.0, 2.0], [1.5, 2.0], [3.0, 1.0]], [[0.0, 0.0], [0.0, 1.0], [-1.0, 3.0]]])
    frame = StartFrame.fit(g)
    # RMS of the first-to-last displacement: dx (2, -1) -> sqrt(2.5), dy (-1, 3) -> sqrt(5)
    np.testing.assert_allclose(frame.scale.numpy(), [math.sqrt(2.5), math.sqrt(5.0)], rtol=1e-6)
    r, cond = frame.encode(g)
    np.testing.assert_allclose(r[:, 0].numpy(), 0.0)
    np.testing.assert_allclose(r[0, 2].numpy(), [2.0 / math.sqrt(2.5), -1.0 / math.sqrt(5.0)], rtol=1e-6)
    np.testing.assert_allclose(cond.numpy(), [[1.0, 2.0, 3.0, 1.0], [0.0, 0.0, -1.0, 3.0]])
    np.testing.assert_allclose(frame.decode(r, g[:, 0]).numpy(), g.numpy(), rtol=1e-6)


def test_conditioned_dit_refuses_a_missing_condition():
    model = build_dit(2, TINY.model_copy(update={"frame": "start"}))
    assert model.proj.in_features == 2 + 4
    with pytest.raises(ValueError, match="condition"):
        model(torch.zeros(1, 6, 2), torch.ones(1))


def test_stitcher_can_train_on_moving_windows_only(stitch_small):
    _, ds = stitch_small
    norm = Normalizer.fit(ds.observations)
    cfg = TINY.model_copy(update={"frame": "start", "steps": 2})
    disp = ds.window_displacement(ds.window_starts(6), 6)
    d = float(np.percentile(disp, 80))
    # the start frame's scale is the RMS displacement of the training windows: with the filter every one of them
    # moves >= d in xy, so the scale (in raw xy units) has norm >= d; without it, the scale is the data's RMS
    moving = train_stitcher(ds, norm, cfg.model_copy(update={"min_xy_displacement": d}), seed=0).model
    every = train_stitcher(ds, norm, cfg, seed=0).model
    assert moving.frame_scale is not None and every.frame_scale is not None
    raw = lambda scale: float(np.linalg.norm(scale[:2] * norm.std[:2]))  # noqa: E731
    assert raw(moving.frame_scale) >= d
    assert raw(every.frame_scale) == pytest.approx(float(np.sqrt(np.mean(disp**2))), rel=0.1)
    with pytest.raises(ValueError, match="min_xy_displacement"):
        train_stitcher(ds, norm, cfg.model_copy(update={"min_xy_displacement": float(disp.max()) + 1}), seed=0)


def test_snapshots_are_the_ema_at_their_step_and_leave_training_unchanged(stitch_small):
    _, ds = stitch_small
    norm = Normalizer.fit(ds.observations)
    cfg = TINY.model_copy(update={"steps": 6, "support_resolution": 0.25})
    seen: dict[int, StitcherModel] = {}
    res = train_stitcher(ds, norm, cfg, seed=0, snapshot_steps=(2, 6), on_snapshot=lambda k, m: seen.setdefault(k, m))
    plain = train_stitcher(ds, norm, cfg, seed=0).model
    weights = lambda m: torch.cat([p.detach().flatten() for p in m.ema.parameters()])  # noqa: E731
    assert list(seen) == [2, 6]
    torch.testing.assert_close(weights(res.model), weights(plain), rtol=0, atol=0)  # the draws are the same
    torch.testing.assert_close(weights(seen[6]), weights(res.model), rtol=0, atol=0)  # the last step: the result
    assert not torch.equal(weights(seen[2]), weights(res.model))  # a copy then, not a view of the weights trained on
    assert seen[2].support is not None and seen[2].bounds[0].shape == res.model.bounds[0].shape
    with pytest.raises(ValueError, match=r"snapshot steps \[7\] lie outside 1..6"):
        train_stitcher(ds, norm, cfg, seed=0, snapshot_steps=(7,), on_snapshot=lambda k, m: None)


def test_refinement_redraws_windows_outside_the_support(stitch_small):
    _, ds = stitch_small
    norm = Normalizer.fit(ds.observations)
    cfg = TINY.model_copy(update={"frame": "start", "clip_denoised": True, "steps": 30})
    model = train_stitcher(ds, norm, cfg, seed=0).model
    trajs = np.stack([ds.episode(k)[:21] for k in range(3)])  # 4 windows of H = 6 each
    rc = RefineConfig(batch_windows=5)
    base = refine_trajectories(replace(model, support=None), trajs, rc, seed=0, first=0)
    # a support holding every state of the first pass except window 1 of trajectory 0's interior
    keep = np.ones(base.shape[:2], bool)
    keep[0, 6:10] = False
    sup = XYSupport.fit(base[keep][:, :2], 0.05)
    assert not sup.contains(base[0, 6:10, :2]).all()  # the held-out window is outside the support
    stats: dict[str, int] = {}
    rc2 = rc.model_copy(update={"resample_invalid": 3})
    out = refine_trajectories(replace(model, support=sup), trajs, rc2, seed=0, first=0, stats=stats)
    assert stats["windows"] == 12 and stats["redrawn"] == 1
    np.testing.assert_array_equal(np.delete(out[0], np.s_[6:10], 0), np.delete(base[0], np.s_[6:10], 0))
    np.testing.assert_array_equal(out[1:], base[1:])  # other windows: first-pass draws, untouched
    if stats["left_stitched"]:
        np.testing.assert_array_equal(out[0, 6:10], trajs[0, 6:10])
    else:
        assert sup.contains(out[0, 6:10, :2]).all() and not np.array_equal(out[0, 6:10], base[0, 6:10])
    # with a support holding nothing, every window keeps its stitched states
    empty = XYSupport(sup.origin, sup.resolution, np.zeros_like(sup.occupied))
    np.testing.assert_array_equal(refine_trajectories(replace(model, support=empty), trajs, rc2, 0, 0), trajs)
    with pytest.raises(ValueError, match="resample_invalid"):
        refine_trajectories(replace(model, support=None), trajs, rc2, seed=0, first=0)


@pytest.mark.parametrize("frame", ["global", "start"])
def test_training_reduces_loss_and_refinement_keeps_endpoints(stitch_small, frame):
    _, ds = stitch_small
    norm = Normalizer.fit(ds.observations)
    cfg = StitcherConfig(
        horizon=6, d_model=32, depth=1, heads=2, steps=150, batch_size=32, ema=0.9, sample_steps=4, log_every=25
    ).model_copy(update={"frame": frame, "clip_denoised": frame == "start"})
    res = train_stitcher(ds, norm, cfg, seed=0)
    assert (res.model.frame_scale is not None) == (frame == "start")
    losses = [i["stitcher/loss"] for _, i in res.history]
    assert np.mean(losses[-3:]) < losses[0]
    # refine 3 trajectories of 1 + 4*5 states made of dataset states
    trajs = np.stack([ds.episode(k)[:21] for k in range(3)])
    from scots_core.config import RefineConfig

    out = refine_trajectories(res.model, trajs, RefineConfig(batch_windows=5), seed=0, first=0)
    bounds = np.arange(5) * 5
    np.testing.assert_array_equal(out[:, bounds], trajs[:, bounds])
    assert not np.array_equal(out, trajs)
    # the same trajectories refined as part of a different chunk get the same noise, hence the same states
    again = refine_trajectories(res.model, trajs[1:], RefineConfig(batch_windows=4), seed=0, first=1)
    np.testing.assert_allclose(again, out[1:], rtol=1e-5)  # equal up to float32 GEMM rounding
    # bfloat16 matmuls: endpoints still exact. In the start frame with the x̂0 clamp (the cpu profile) the interior
    # stays within bf16 rounding of the float32 windows; unclamped, near t = 1 the ε rounding is amplified ~150x
    # in x̂0 and the draws diverge (measured 0.16 std here), so only the start frame is held to the bound
    half = refine_trajectories(res.model, trajs, RefineConfig(batch_windows=5, bf16=True), seed=0, first=0)
    np.testing.assert_array_equal(half[:, bounds], trajs[:, bounds])
    dev = np.abs(half - out) / ds.observations.std(axis=0)
    assert dev.max() > 0  # bf16 really ran
    if frame == "start":
        assert dev.max() < 0.01, dev.max()  # measured 0.0025
        again = refine_trajectories(res.model, trajs[1:], RefineConfig(batch_windows=4, bf16=True), seed=0, first=1)
        np.testing.assert_allclose(again, half[1:], rtol=1e-3, atol=1e-3)
    # 'auto' (the cpu profile) runs what this CPU multiplies natively: bit for bit the bf16 or the float32 run
    auto = refine_trajectories(res.model, trajs, RefineConfig(batch_windows=5, bf16="auto"), seed=0, first=0)
    np.testing.assert_array_equal(auto, half if native_bf16(torch.device("cpu")) else out)
    # a checkpoint round trip keeps the frame, the clip box and the xy support: the same noise, the same windows
    back = stitcher_from_state(stitcher_state(res.model, ds.obs_dim))
    assert back.support is not None and res.model.support is not None
    np.testing.assert_array_equal(back.support.occupied, res.model.support.occupied)
    assert res.model.support.contains(ds.observations[:, :2]).all()
    f, g = trajs[:, 0], trajs[:, 5]
    noise = np.random.default_rng(3).standard_normal((3, 6, 2)).astype(np.float32)
    np.testing.assert_allclose(back.sample_with_noise(f, g, noise), res.model.sample_with_noise(f, g, noise), rtol=1e-6)


MLP_TINY = TINY.model_copy(update={"denoiser": "mlp", "d_model": 32, "depth": 2})


def test_mlp_denoiser_starts_at_zero_and_keeps_endpoints_exact():
    torch.manual_seed(0)
    model = build_dit(2, MLP_TINY)
    x0, eps, t = torch.randn(4, 6, 2), torch.randn(4, 6, 2), torch.full((4,), 0.3)
    # zero-initialised output layer -> ε̂ = 0 -> the loss is the mean of ε² over the free entries
    np.testing.assert_allclose(float(diffusion_loss(model, x0, t, eps)), float((eps[:, 1:-1] ** 2).mean()), rtol=1e-5)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    first, last = torch.randn(5, 2), torch.randn(5, 2)
    x = ddim_inpaint(model, first, last, 6, 3, 0.5, torch.randn(5, 6, 2))
    assert torch.equal(x[:, 0], first) and torch.equal(x[:, -1], last)
    conditioned = build_dit(2, MLP_TINY.model_copy(update={"frame": "start"}))
    assert conditioned.inp.in_features == 6 * 2 + 128 + 4
    with pytest.raises(ValueError, match="condition"):
        conditioned(torch.zeros(1, 6, 2), torch.ones(1))


def test_mlp_stitcher_learns_straight_windows_and_round_trips():
    """Windows that are straight lines between their endpoints: the trained MLP denoiser bridges new endpoints
    close to the straight line (an untrained one does not), and its checkpoint samples the same windows."""
    from scots_core.datasets import Dataset

    rng = np.random.default_rng(0)
    ends = rng.uniform(-1, 1, size=(400, 2, 2)).astype(np.float32)
    line = np.linspace(0, 1, 6, dtype=np.float32)[None, :, None]
    obs = (ends[:, :1] + line * (ends[:, 1:] - ends[:, :1])).reshape(-1, 2)  # 400 episodes of 6 rows
    terminals = np.zeros(len(obs), np.float32)
    terminals[5::6] = 1
    ds = Dataset(obs, np.zeros((len(obs), 2), np.float32), terminals)
    norm = Normalizer.fit(ds.observations)
    cfg = MLP_TINY.model_copy(
        update={
            "d_model": 64,
            "steps": 600,
            "batch_size": 128,
            "lr": 2e-3,
            "ema": 0.9,
            "mask_strategy": False,
            "sample_steps": 20,
        }
    )
    f, g = rng.uniform(-1, 1, size=(2, 64, 2)).astype(np.float32)
    target = f[:, None] + line * (g - f)[:, None]
    trained = train_stitcher(ds, norm, cfg, seed=0).model
    untrained = train_stitcher(ds, norm, cfg.model_copy(update={"steps": 0}), seed=0).model
    err = lambda m: float(np.abs(m.sample(f, g, np.random.default_rng(1)) - target)[:, 1:-1].mean())  # noqa: E731
    assert err(trained) < 0.05 < 0.2 < err(untrained)
    loaded = stitcher_from_state(stitcher_state(trained, 2))
    assert isinstance(loaded.ema, type(trained.ema))
    np.testing.assert_array_equal(
        loaded.sample(f, g, np.random.default_rng(2)), trained.sample(f, g, np.random.default_rng(2))
    )


def test_fourier_features_are_the_octaves_of_pi_x():
    from scots_core.nets import fourier_features

    x = torch.tensor([[0.25, -0.5]])
    ang = np.pi * np.array([0.25, -0.5, 0.5, -1.0])  # k = 0 then k = 1, each over both dimensions
    np.testing.assert_allclose(fourier_features(x, 2)[0].numpy(), [0.25, -0.5, *np.sin(ang), *np.cos(ang)], atol=1e-6)
    assert fourier_features(x, 0) is x
    with pytest.raises(ValueError):
        StitcherConfig(input_fourier=-1)


@pytest.mark.parametrize("denoiser", ["dit", "mlp"])
def test_fourier_input_widens_the_first_layer_and_round_trips(denoiser):
    """input_fourier = K feeds every state also as 2K sin/cos features: the input layer grows by that, endpoints
    stay exact, and a saved model rebuilds the same network (its config carries K)."""
    cfg = (TINY if denoiser == "dit" else MLP_TINY).model_copy(update={"input_fourier": 3})
    torch.manual_seed(0)
    model, plain = build_dit(2, cfg), build_dit(2, cfg.model_copy(update={"input_fourier": 0}))
    first_in = (lambda m: m.proj.in_features) if denoiser == "dit" else (lambda m: m.inp.in_features)
    per_state = 2 * (1 + 2 * 3) - 2  # the extra features of one 2-d state
    assert first_in(model) - first_in(plain) == per_state * (1 if denoiser == "dit" else cfg.horizon)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    first, last = torch.randn(5, 2), torch.randn(5, 2)
    x = ddim_inpaint(model.eval(), first, last, 6, 3, 0.5, torch.randn(5, 6, 2))
    assert torch.equal(x[:, 0], first) and torch.equal(x[:, -1], last)
    norm = Normalizer(mean=np.zeros(2, np.float32), std=np.ones(2, np.float32))
    sm = StitcherModel(model, norm, cfg)
    back = stitcher_from_state(stitcher_state(sm, 2))
    f, g = first.numpy(), last.numpy()
    np.testing.assert_array_equal(
        back.sample(f, g, np.random.default_rng(0)), sm.sample(f, g, np.random.default_rng(0))
    )


def test_bf16_setting_resolves_per_device(monkeypatch):
    cpu = torch.device("cpu")
    assert use_bf16(True, cpu) and not use_bf16(False, cpu)
    for native in (True, False):  # the CPU probe torch offers decides 'auto'
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda n=native: n, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
        assert native_bf16(cpu) is native and use_bf16("auto", cpu) is native
    assert not use_bf16("auto", torch.device("meta"))
    assert RefineConfig(bf16="auto").bf16 == "auto"
    with pytest.raises(ValueError):
        RefineConfig(bf16="sometimes")


def test_refine_windows_places_every_segment_or_each_junction_window():
    from scots_core.refine import refine_windows

    starts, w = refine_windows(1001, 26)
    assert w == 26 and len(starts) == 40 and starts[0] == 0 and starts[-1] == 975
    starts, w = refine_windows(1001, 26, 7)
    # centred on the 39 junctions 25, 50, ..., 975: states 22..28 around 25, the first and last state real
    assert w == 7 and len(starts) == 39
    np.testing.assert_array_equal(starts, np.arange(1, 40) * 25 - 3)
    starts, w = refine_windows(1001, 26, 8)  # an even window takes one more state after the junction
    assert starts[0] == 22 and starts[0] + w - 1 == 29
    assert len(refine_windows(26, 26, 7)[0]) == 0  # one segment: no junction
    with pytest.raises(ValueError, match="1 \\+ n\\*\\(H-1\\)"):
        refine_windows(1000, 26, 7)
    with pytest.raises(ValueError, match="junction_horizon 26"):
        refine_windows(1001, 26, 26)


def test_junction_refinement_regenerates_only_the_states_around_each_junction(stitch_small):
    _, ds = stitch_small
    norm = Normalizer.fit(ds.observations)
    cfg = TINY.model_copy(update={"horizon": 5, "frame": "start", "clip_denoised": True, "steps": 30})
    model = train_stitcher(ds, norm, cfg, seed=0).model
    # 3 stitched trajectories of four 11-state segments (1 + 4*10 states), each segment from another episode, so
    # every junction at 10, 20, 30 jumps
    trajs = np.stack([np.concatenate([ds.episode(k + s)[:11][1 if s else 0 :] for s in range(4)]) for k in range(3)])
    assert trajs.shape[1] == 41
    rc = RefineConfig(batch_windows=4, junction_horizon=5)
    stats: dict[str, int] = {}
    out = refine_trajectories(model, trajs, rc, seed=0, first=0, stats=stats, segment_horizon=11)
    assert stats == {"windows": 9, "redrawn": 0, "left_stitched": 0}
    regenerated = np.zeros(41, bool)
    for j in (10, 20, 30):
        regenerated[j - 1 : j + 2] = True  # window j-2 .. j+2, endpoints j-2 and j+2 kept
    np.testing.assert_array_equal(out[:, ~regenerated], trajs[:, ~regenerated])  # the data's own states, bit for bit
    assert not np.isclose(out[:, regenerated], trajs[:, regenerated]).all(axis=-1).any()
    # chunk invariance: the same trajectories as part of another chunk get the same noise
    again = refine_trajectories(model, trajs[1:], rc, seed=0, first=1, segment_horizon=11)
    np.testing.assert_allclose(again, out[1:], rtol=1e-5, atol=1e-6)
    # the stitcher's horizon must be the window refinement needs
    with pytest.raises(ValueError, match="needs 5-state windows and this stitcher samples 11"):
        refine_trajectories(replace(model, cfg=model.cfg.model_copy(update={"horizon": 11})), trajs, rc, 0, 0, None, 11)
    with pytest.raises(ValueError, match="needs 11-state windows and this stitcher samples 5"):
        refine_trajectories(model, trajs, RefineConfig(), 0, 0, None, 11)
