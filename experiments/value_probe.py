"""Does a goal-conditioned agent's value know the maze? Its goal score ranked against BFS distances.

    python experiments/value_probe.py runs/repro-ant/antmaze-medium-stitch-v0/{original,scots}/gciql-s0 \
        --data runs/data/antmaze-medium-stitch-v0.npz --env antmaze-medium-v0 \
        --out bench/results/ablations/value_probe.json

For each checkpoint, `--pairs` pairs of states (s, g) are drawn from `--data` (the same pairs for every
checkpoint: by default the original data, the states an agent meets in evaluation), and the agent's goal score
is compared with the BFS distance (in cells) between the cells of s and g:
    GCIQL  V(s, g)                       (a TD value: -steps to the goal, discounted)
    HIQL   mean of its twin values V(s, g)
    CRL    log Q(s, π(s, g), g)          (its twin contrastive critics at the actor's action, averaged)
A value that knows the maze ranks pairs by distance: the Spearman correlation of the score with minus the BFS
distance is near 1, within and across trajectories alike. It is reported over all pairs, over pairs at most
`--near` cells apart and over the rest, with the mean score per BFS distance. Pairs with a state in a wall
cell (the ant's torso over a wall's edge) are left out.
The actor is probed too: `actor_goal_sensitivity` is the mean distance between its actions π(s, g) and
π(s, g') for the same state and two random goals, over the mean distance between π(s, g) and π(s', g) for two
states and the same goal. An actor that walks without regard to where the goal is has a ratio near 0. CPU, no
MuJoCo.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import spearmanr

from scots_core.agents.checkpoint import load_trained
from scots_core.atomic import atomic_write_json
from scots_core.datasets import load_npz
from scots_core.envs import maze_geometry
from scots_core.provenance import sha256_file, stamp


@torch.no_grad()
def goal_scores(agent: Any, s: np.ndarray, g: np.ndarray, batch: int = 4096) -> np.ndarray:
    """The agent's score of goal g from state s, [N] (higher = nearer)."""
    out = []
    for i in range(0, len(s), batch):
        st = torch.as_tensor(s[i : i + batch], dtype=torch.float32)
        gt = torch.as_tensor(g[i : i + batch], dtype=torch.float32)
        if agent.name == "gciql":
            v = agent.v(st, gt)
        elif agent.name == "hiql":
            v = agent.value(st, gt).mean(0)
        elif agent.name == "crl":
            v = agent.log_q(st, agent.act(st, gt), gt).mean(0)
        else:
            raise ValueError(f"{agent.name}: no goal score (gciql, hiql, crl)")
        out.append(v.float().numpy())
    return np.concatenate(out)


def draw_pairs(observations: np.ndarray, env: str, pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s index, g index, BFS cells between them) for `pairs` random pairs with both states in free cells."""
    geo = maze_geometry(env)
    cells = geo.xy_to_cell(observations[:, :2])
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(cells >= 0)
    si, gi = rng.choice(free, pairs), rng.choice(free, pairs)
    bfs = geo.distances[cells[gi], cells[si]]
    keep = bfs >= 0
    return si[keep], gi[keep], bfs[keep]


@torch.no_grad()
def actor_goal_sensitivity(agent: Any, s: np.ndarray, g: np.ndarray, seed: int) -> dict[str, float]:
    """How much the actor's action moves with the goal (same state, another goal) against with the state."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(s))
    st, gt = torch.as_tensor(s, dtype=torch.float32), torch.as_tensor(g, dtype=torch.float32)
    a = agent.act(st, gt)
    by_goal = (a - agent.act(st, gt[perm])).norm(dim=-1).mean()
    by_state = (a - agent.act(st[perm], gt)).norm(dim=-1).mean()
    return {
        "action_change_by_goal": float(by_goal),
        "action_change_by_state": float(by_state),
        "actor_goal_sensitivity": float(by_goal / by_state),
    }


def probe(score: np.ndarray, bfs: np.ndarray, near: int) -> dict[str, Any]:
    def rho(mask: np.ndarray) -> float | None:
        return float(spearmanr(score[mask], -bfs[mask]).statistic) if mask.sum() > 2 else None

    return {
        "spearman": rho(np.ones(len(bfs), bool)),
        "spearman_near": rho(bfs <= near),
        "spearman_far": rho(bfs > near),
        "score_by_bfs": {int(d): float(score[bfs == d].mean()) for d in np.unique(bfs)},
        "pairs_by_bfs": {int(d): int((bfs == d).sum()) for d in np.unique(bfs)},
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--data", type=Path, required=True, help="the npz whose states are paired")
    p.add_argument("--env", required=True, help="the maze, e.g. antmaze-medium-v0")
    p.add_argument("--pairs", type=int, default=20000)
    p.add_argument("--near", type=int, default=4, help="pairs at most this many cells apart count as near")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    obs = load_npz(args.data).observations
    si, gi, bfs = draw_pairs(obs, args.env, args.pairs, args.seed)
    rows: dict[str, Any] = {}
    for ck in args.checkpoints:
        trained = load_trained(ck, "cpu")
        if trained.agent is None:
            p.error(f"{ck}: an HD checkpoint; probe its controller's checkpoint directory instead")
        res = probe(goal_scores(trained.agent, obs[si], obs[gi]), bfs, args.near)
        res.update(actor_goal_sensitivity(trained.agent, obs[si], obs[gi], args.seed))
        ev = ck / f"eval-{args.env}.json"
        res["success"] = json.loads(ev.read_text())["success"] if ev.exists() else None
        rows[str(ck)] = {"agent": trained.agent.name, **res}
        near, far = res["spearman_near"], res["spearman_far"]
        print(
            f"{ck}: spearman {res['spearman']:.3f} (near {near:.3f}, far {far:.3f}), actor goal sensitivity"
            f" {res['actor_goal_sensitivity']:.3f}, success {res['success']}"
        )
    record = {
        **stamp(None if argv is None else ["experiments/value_probe.py", *argv]),
        "data": str(args.data),
        "data_sha256": sha256_file(args.data),
        "env": args.env,
        "pairs": len(bfs),
        "near": args.near,
        "checkpoints": rows,
    }
    if args.out is not None:
        atomic_write_json(args.out, record, indent=1)


if __name__ == "__main__":
    main()
