"""The original data with its actions replaced by an augmentation's inverse-dynamics labels.

    python experiments/relabel_actions.py runs/data/antmaze-medium-stitch-v0.npz \
        --invdyn runs/repro-ant-med/antmaze-medium-stitch-v0/augmented/checkpoints/invdyn.pt \
        --out runs/relabel/antmaze-medium-stitch-v0.npz \
        --json bench/results/ablations/relabel_antmaze_medium_stitch.json

A diagnostic that separates the two things SCoTS data changes for an agent: the states (stitched, refined
trajectories) and the actions (labelled by the inverse-dynamics model, §7 of the method). The states and
trajectory boundaries here are the original file's, only the actions are the model's, labelled exactly as the
augmentation labels its trajectories (`scots_core.invdyn.label_actions`: each state with its successor, the
last state of an episode with itself). An agent trained on this file and on the original one differs by the
action labels alone.

The JSON records how far the labels are from the actions that made the data: mean squared and absolute error,
per dimension, the fraction of saturated actions (|a| > 0.99) in each, and the action norms, over the
transitions inside episodes (each episode's last row has no successor and is left out of the figures).
The file keeps the source's name so that agent configs resolve the same dataset defaults; write it into its
own folder.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from scots_core.atomic import atomic_write_json
from scots_core.checkpoints import load_invdyn
from scots_core.datasets import Dataset, load_npz, save_npz
from scots_core.invdyn import label_actions
from scots_core.provenance import sha256_file, stamp


def relabel(dataset: Dataset, invdyn: Path, batch_episodes: int = 256) -> Dataset:
    """`dataset` with every action labelled by the inverse-dynamics checkpoint `invdyn` (CPU)."""
    model, norm = load_invdyn(invdyn, "cpu")
    starts, lengths = dataset.episode_starts, dataset.episode_lengths
    actions = np.empty_like(dataset.actions)
    for length in np.unique(lengths):  # label_actions takes [B, L, obs]: group the episodes by length
        eps = np.flatnonzero(lengths == length)
        for i in range(0, len(eps), batch_episodes):
            rows = starts[eps[i : i + batch_episodes], None] + np.arange(length)[None]
            actions[rows] = label_actions(model, norm, dataset.observations[rows])
    arrays = {**dataset.arrays(), "actions": actions}
    return Dataset.from_arrays(arrays, "relabelled")


def label_error(real: np.ndarray, labels: np.ndarray, inside: np.ndarray) -> dict[str, Any]:
    """How far `labels` are from `real` actions over the rows `inside` episodes."""
    a, b = real[inside].astype(np.float64), labels[inside].astype(np.float64)
    return {
        "transitions": int(inside.sum()),
        "mse": float(((a - b) ** 2).mean()),
        "mae": float(np.abs(a - b).mean()),
        "mse_per_dim": ((a - b) ** 2).mean(0).round(5).tolist(),
        "real_saturated_fraction": float((np.abs(a) > 0.99).mean()),
        "label_saturated_fraction": float((np.abs(b) > 0.99).mean()),
        "real_abs_mean": float(np.abs(a).mean()),
        "label_abs_mean": float(np.abs(b).mean()),
        "real_norm_mean": float(np.linalg.norm(a, axis=1).mean()),
        "label_norm_mean": float(np.linalg.norm(b, axis=1).mean()),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", type=Path, help="an OGBench npz")
    p.add_argument("--invdyn", type=Path, required=True, help="an augmentation's checkpoints/invdyn.pt")
    p.add_argument("--out", type=Path, required=True, help="the relabelled npz (its own folder, the source's name)")
    p.add_argument("--json", type=Path, default=None, help="write the label error here")
    args = p.parse_args(argv)
    if args.out.resolve() == args.data.resolve():
        p.error("--out: would overwrite the source file; write into another folder")
    dataset = load_npz(args.data)
    out = relabel(dataset, args.invdyn)
    inside = np.ones(len(dataset.actions), bool)
    inside[dataset.episode_ends] = False
    err = label_error(dataset.actions, out.actions, inside)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_npz(args.out, out)
    record = {
        **stamp(None if argv is None else ["experiments/relabel_actions.py", *argv]),
        "data": str(args.data),
        "data_sha256": sha256_file(args.data),
        "invdyn": str(args.invdyn),
        "out": str(args.out),
        "label_error": err,
    }
    print(json.dumps(err, indent=1))
    if args.json is not None:
        atomic_write_json(args.json, record, indent=1)


if __name__ == "__main__":
    main()
