"""The paper's downstream experiment on this machine: agents trained on original vs SCoTS-augmented data.

    python experiments/reproduce.py --profile cpu --datasets medium large --agents hd hiql gciql crl \
        --seeds 0 1 2 --out runs/repro

Every cell (dataset, data, agent, seed) is a checkpoint directory `OUT/<dataset>/<data>/<agent>-s<seed>` with
its `eval-<env>.json`; a cell already done is skipped, so the table can be built over several sessions
(e.g. `--datasets medium --seeds 0` now, the rest later) and re-printed with `--table-only`.
Per dataset: generate it with OGBench's protocol if missing, augment it once (SCoTS, `--augment-profile`,
seed 0), then train each agent on the original data and on the augmented data only (SCoTS's aug_only),
and evaluate each on OGBench's 5 tasks. HD's low-level controller is the GCIQL trained on the original
data with the same seed (as the SCoTS scripts do), so `gciql` is trained first whenever `hd` is asked for.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from scots_core.agents import agent_config, save_checkpoint, train
from scots_core.agents.registry import load_trained
from scots_core.augment import augment
from scots_core.config import augment_spec, config_hash
from scots_core.datasets import load_npz
from scots_core.evaluate import evaluate_checkpoint, write_report
from scots_core.generate import default_generate_config, generate_dataset

# success rates (%) the paper and OGBench report for these cells (the SCoTS paper's main table and OGBench's paper)
PAPER: dict[tuple[str, str, str], str] = {
    ("medium", "original", "hd"): "24±3",
    ("medium", "scots", "hd"): "100±0",
    ("large", "original", "hd"): "17±2",
    ("large", "scots", "hd"): "100±0",
    ("medium", "original", "hiql"): "74±6",
    ("large", "original", "hiql"): "13±6",
    ("medium", "original", "gciql"): "21±9",
    ("large", "original", "gciql"): "31±2",
    ("medium", "original", "crl"): "0±1",
    ("large", "original", "crl"): "0±0",
    ("medium", "original", "qrl"): "80±12",
    ("large", "original", "qrl"): "84±15",
    ("medium", "original", "gcbc"): "23±18",
    ("large", "original", "gcbc"): "7±5",
}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def dataset_files(maze: str, data_dir: Path, aug_dir: Path, augment_profile: str) -> dict[str, Path]:
    name = f"pointmaze-{maze}-stitch-v0"
    original = data_dir / f"{name}.npz"
    if not original.exists():
        log(f"generating {name} (OGBench protocol)")
        generate_dataset(default_generate_config(name), data_dir)
    augmented = aug_dir / f"{name}-augmented.npz"
    if not augmented.exists():
        log(f"augmenting {name} with the {augment_profile} profile")
        spec = augment_spec(augment_profile, 0, dataset=original.name)  # type: ignore[arg-type]
        augment(original, aug_dir, spec)
    return {"original": original, "scots": augmented}


def run_cell(
    ck: Path, agent: str, data: Path, env: str, args: argparse.Namespace, seed: int, controller: Path | None
) -> dict[str, Any]:
    out = ck / f"eval-{env}.json"
    if out.exists():
        return json.loads(out.read_text())
    if not (ck / "agent.pt").exists():
        over = (
            {"threads": args.threads}
            if agent != "hd"
            else {"threads": args.threads, "controller": {"threads": args.threads}}
        )
        cfg = agent_config(agent, args.profile, data, over)
        ctrl = load_trained(controller).agent if controller is not None else None
        log(f"train {ck} ({config_hash(cfg)[:10]})")
        trained = train(cfg, [load_npz(data)], seed, controller=ctrl)
        meta = {"datasets": [str(data)], "seed": seed, "profile": args.profile, "train_seconds": trained.seconds}
        meta["controller"] = str(controller) if controller else None
        save_checkpoint(ck, trained, meta)
        log(f"  trained in {trained.seconds:.0f} s")
    summary, results = evaluate_checkpoint(
        ck, env, args.episodes, seed=1000 + seed, max_steps=args.max_steps, workers=args.workers
    )
    write_report(summary, results, out, ck / f"eval-{env}.png", f"{ck.parent.name}/{ck.name} on {env}", env)
    log(f"  {ck.name}: success {summary['success']:.3f} ({summary['seconds']:.0f} s eval)")
    return summary


def table(out: Path, mazes: list[str], agents: list[str]) -> str:
    lines = [
        "| dataset | agent | original (ours) | SCoTS (ours) | seeds | original (paper) | SCoTS (paper) |",
        "|---|---|---|---|---|---|---|",
    ]
    cells: dict[str, Any] = {}
    for maze in mazes:
        for agent in agents:
            row = []
            counts = []
            for data in ("original", "scots"):
                per_seed = {
                    f.parent.name.rsplit("-", 1)[1]: 100 * json.loads(f.read_text())["success"]
                    for f in sorted((out / maze / data).glob(f"{agent}-s*/eval-*.json"))
                }
                cells[f"{maze}/{data}/{agent}"] = per_seed  # {"s0": success %, ...}
                vals = list(per_seed.values())
                counts.append(len(vals))
                if vals:
                    std = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0  # sample std over seeds
                    row.append(f"{np.mean(vals):.0f}±{std:.0f}")
                else:
                    row.append("–")
            n = str(counts[0]) if counts[0] == counts[1] else f"{counts[0]}/{counts[1]}"
            paper = [PAPER.get((maze, d, agent), "–") for d in ("original", "scots")]
            lines.append(f"| pointmaze-{maze}-stitch | {agent} | {row[0]} | {row[1]} | {n} | {paper[0]} | {paper[1]} |")
    (out / "table.json").write_text(json.dumps(cells, indent=2))
    text = "\n".join(lines)
    (out / "table.md").write_text(text + "\n")
    return text


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="cpu", choices=["smoke", "cpu", "paper"], help="agent profile")
    p.add_argument("--augment-profile", default="cpu", choices=["smoke", "cpu", "paper"])
    p.add_argument("--datasets", nargs="+", default=["medium", "large"], choices=["medium", "large", "giant"])
    p.add_argument("--agents", nargs="+", default=["hd", "hiql", "gciql", "crl"])
    p.add_argument("--data", nargs="+", default=["original", "scots"], choices=["original", "scots"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task (OGBench: 50)")
    p.add_argument("--max-steps", type=int, default=1000, help="evaluation step budget")
    p.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    p.add_argument("--threads", type=int, default=2, help="torch threads per training")
    p.add_argument("--out", type=Path, default=Path("runs/repro"))
    p.add_argument("--data-dir", type=Path, default=Path("runs/data"))
    p.add_argument("--table-only", action="store_true", help="only print the table of what is done")
    args = p.parse_args(argv)
    if not args.table_only:
        order = [a for a in ("gciql", "gcbc", "hiql", "crl", "qrl", "hd") if a in args.agents]
        for maze in args.datasets:
            env = f"pointmaze-{maze}-v0"
            files = dataset_files(maze, args.data_dir, args.out / maze / "augmented", args.augment_profile)
            for seed in args.seeds:
                for data in args.data:
                    for agent in order:
                        controller = args.out / maze / "original" / f"gciql-s{seed}" if agent == "hd" else None
                        if controller is not None and not (controller / "agent.pt").exists():
                            run_cell(controller, "gciql", files["original"], env, args, seed, None)
                        run_cell(
                            args.out / maze / data / f"{agent}-s{seed}", agent, files[data], env, args, seed, controller
                        )
    print(table(args.out, args.datasets, args.agents))


if __name__ == "__main__":
    sys.exit(main())
