from __future__ import annotations

import numpy as np

from scots_core.config import InvDynConfig
from scots_core.datasets import Normalizer
from scots_core.generate import generate_episodes
from scots_core.invdyn import label_actions, train_inverse_dynamics


def test_inverse_dynamics_recovers_the_point_step_away_from_walls(stitch_small, medium_env):
    cfg_gen, ds = stitch_small
    norm = Normalizer.fit(ds.observations)
    cfg = InvDynConfig(hidden=128, steps=800, batch_windows=32, log_every=200, delta_input=True)
    model = train_inverse_dynamics(ds, norm, cfg, seed=0).model
    held_out = generate_episodes(cfg_gen, "val", 0, 4, env=medium_env)
    trajs = np.stack([held_out.episode(k) for k in range(4)])
    pred = label_actions(model, norm, trajs)[:, :-1].reshape(-1, 2)
    s, s2 = trajs[:, :-1].reshape(-1, 2), trajs[:, 1:].reshape(-1, 2)
    ideal = (s2 - s) / 0.2  # a point step is qpos += 0.2 a when no wall is touched
    free = np.abs(np.linalg.norm(ideal - held_out.regular_view()["actions"], axis=1)) < 1e-3
    assert free.mean() > 0.8
    err = np.abs(pred[free] - ideal[free])
    assert err.mean() < 0.08, err.mean()
