"""Benchmark: one whole SCoTS augmentation from scratch, wall time per stage and peak RSS.

    .venv/bin/python bench/bench_augment.py runs/data/antmaze-medium-stitch-v0.npz --profile cpu --threads 2 \
        --out bench/results/speed/augment_2core_antmaze_medium_stitch.json

Runs `scots_core.augment.augment` in this process with the profile's spec (every model trained anew, nothing
reused), on `--threads` torch threads, into a scratch folder (`--work`, removed afterwards unless `--keep`).
It reports the stages the manifest times (φ, inverse dynamics, stitcher, pool, stitch, refine, finalize), the
whole run's wall time measured around the call, this process's peak RSS, and the metrics table the run
computed (original / stitched / refined). Run it on an otherwise idle machine: the stage times are the point.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import time
from pathlib import Path

from benchio import save
from rich.console import Console
from rich.table import Table

from scots_core.augment import augment
from scots_core.config import augment_spec, config_hash, parse_overrides
from scots_core.profiles import PROFILES


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", type=Path, help="the original npz (e.g. runs/data/antmaze-medium-stitch-v0.npz)")
    p.add_argument("--profile", default="cpu", choices=PROFILES)
    p.add_argument("--threads", type=int, default=2, help="torch threads (2 = both cores of this machine)")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="spec override KEY=V (repeatable)")
    p.add_argument("--work", type=Path, default=Path("runs/bench-augment"))
    p.add_argument("--keep", action="store_true", help="keep the augmented files in --work")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    overrides = {**parse_overrides(args.overrides), "threads": args.threads}
    spec = augment_spec(args.profile, 0, overrides, args.data.name)
    if args.work.exists():
        shutil.rmtree(args.work)
    t0 = time.perf_counter()
    augment(args.data, args.work, spec)
    wall = time.perf_counter() - t0
    manifest = json.loads((args.work / "manifest.json").read_text())
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stages = {k: float(v) for k, v in manifest["timings_s"].items()}

    table = Table(title=f"SCoTS {args.profile} on {args.data.name}, {args.threads} threads")
    table.add_column("stage")
    table.add_column("s", justify="right")
    for k, v in stages.items():
        table.add_row(k, f"{v:.0f}")
    table.add_row("whole run (wall)", f"{wall:.0f}")
    table.add_row("peak RSS (MiB)", f"{peak_mib:.0f}")
    Console().print(table)
    metrics = manifest["metrics"]
    mt = Table(title="metrics")
    names = list(metrics)
    mt.add_column("metric")
    for n in names:
        mt.add_column(n, justify="right")
    keys = sorted({k for n in names for k, v in metrics[n].items() if isinstance(v, int | float)})
    for k in keys:
        mt.add_row(k, *(f"{metrics[n][k]:.4g}" if isinstance(metrics[n].get(k), int | float) else "–" for n in names))
    Console(width=200).print(mt)
    save(
        args.out,
        {
            "data": args.data.name,
            "input_sha256": manifest["input"]["sha256"],
            "profile": args.profile,
            "threads": args.threads,
            "spec": manifest["spec"],
            "config_hash": config_hash(spec),
            "stages_s": stages,
            "wall_s": wall,
            "peak_rss_mib": peak_mib,
            "metrics": metrics,
            "refine_bf16": manifest.get("refine_bf16"),
        },
    )
    if not args.keep:
        shutil.rmtree(args.work)


if __name__ == "__main__":
    main()
