"""`make demo`: the local pipeline end to end, sized to finish in a few minutes on 2 cores.

generate a pointmaze-medium-stitch dataset (OGBench protocol) -> SCoTS augment (the `cpu` profile with
fewer steps and trajectories) -> original vs augmented metrics table + trajectory plot.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from rich.console import Console

from scots_core.augment import augment
from scots_core.cli import metrics_table
from scots_core.config import augment_spec
from scots_core.generate import default_generate_config, generate_dataset
from scots_core.metrics import MetricsConfig

DATASET = "pointmaze-medium-stitch-v0"
# the cpu profile, shortened: about 5 minutes on 2 cores instead of about 15
DEMO_OVERRIDES = {
    "embed": {"steps": 1500},
    "invdyn": {"steps": 1000},
    "stitcher": {"steps": 1500},
    "stitch": {"num_train": 200, "num_val": 20},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("demo-out"))
    parser.add_argument("--episodes", type=int, default=1000)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    console = Console()

    t0 = time.perf_counter()
    cfg = default_generate_config(DATASET, episodes=args.episodes, seed=0)
    train, _ = generate_dataset(cfg, args.out / "data")
    console.print(f"generated {train} ({args.episodes} episodes) in {time.perf_counter() - t0:.1f} s")

    spec = augment_spec("cpu", seed=0, overrides=DEMO_OVERRIDES, dataset=DATASET)
    result = augment(train, args.out / "augmented", spec, metrics_cfg=MetricsConfig(replay_samples=5000))
    console.print(metrics_table(result.metrics, title=f"{DATASET}: original vs SCoTS-augmented (demo settings)"))
    console.print({stage: round(seconds, 1) for stage, seconds in result.timings.items()})
    console.print(f"augmented: {result.train_path}\nplot: {result.plot_path}\nmanifest: {result.manifest_path}")


if __name__ == "__main__":
    main()
