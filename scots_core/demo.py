"""`make demo`: the local pipeline end to end on a small pointmaze-medium-stitch dataset.

generate (OGBench protocol) -> dataset metrics -> trajectory plot, printed as a table.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from rich.console import Console

from scots_core.cli import metrics_table
from scots_core.datasets import load_npz
from scots_core.envs import make_env
from scots_core.generate import default_generate_config, generate_dataset
from scots_core.metrics import dataset_metrics
from scots_core.plots import plot_trajectories

DATASET = "pointmaze-medium-stitch-v0"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("demo-out"))
    parser.add_argument("--episodes", type=int, default=500)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    console = Console()

    t0 = time.perf_counter()
    cfg = default_generate_config(DATASET, episodes=args.episodes, seed=0)
    train, _ = generate_dataset(cfg, args.out / "data")
    t_gen = time.perf_counter() - t0

    env = make_env(DATASET)
    dataset = load_npz(train)
    results = {"original": dataset_metrics(dataset, env)}
    plot = plot_trajectories({"original": dataset}, env.geometry, args.out / "trajectories.png")
    (args.out / "metrics.json").write_text(json.dumps(results, indent=2))
    env.close()

    console.print(metrics_table(results, title=f"{DATASET}: {args.episodes} episodes (generated in {t_gen:.1f} s)"))
    console.print(f"dataset: {train}\nplot: {plot}\nmetrics: {args.out / 'metrics.json'}")


if __name__ == "__main__":
    main()
