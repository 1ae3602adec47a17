"""Markdown tables of the ant expert's figures and of every generated antmaze dataset (from bench/results/data/).

.venv/bin/python bench/antmaze_report.py        # prints the tables docs/datasets.md shows
.venv/bin/python bench/antmaze_report.py --augment bench/results/augment/augment_cpu_antmaze_medium_stitch.json [...]
                                                # the metrics table of augment manifests (original / unrefined /
                                                # refined of the first; refined of the others)
"""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "data"
KEYS = [
    ("trajectories × length", None),
    ("coverage (all cells)", "data/coverage"),
    ("coverage per trajectory (mean)", "data/coverage_per_traj_mean"),
    ("cells travelled (median / p90)", ("data/cells_travelled_median", "data/cells_travelled_p90")),
    ("BFS start → end (median / p90)", ("data/horizon_start_end_median", "data/horizon_start_end_p90")),
    ("BFS max reach (median / p90)", ("data/horizon_max_reach_median", "data/horizon_max_reach_p90")),
    ("tasks reachable within one trajectory", "data/tasks_reachable"),
    ("xy step (mean / p95)", ("data/xy_step_mean", "data/xy_step_p95")),
    ("xy jumps: steps > 2x any real one (rows / trajs)", ("data/xy_jump_fraction", "data/xy_jump_trajectories")),
    ("torso height (mean / min)", ("data/torso_height_mean", "data/torso_height_min")),
    ("flipped (on its back)", "data/flipped_fraction"),
    ("replay error (mean / max)", ("data/replay_error_mean", "data/replay_error_max")),
]


def fmt(v: float) -> str:
    if float(v).is_integer():
        return f"{v:.0f}"
    return f"{v:.2e}" if abs(v) < 1e-3 else f"{v:.3g}"


def cell(m: dict[str, float], key: str | tuple[str, ...] | None) -> str:
    """One table cell of metrics `m`: the shape (key None), "a / b" for a tuple of keys, or one value."""
    if key is None:
        return f"{m['data/trajectories']:.0f} × {m['data/length_mean']:.0f}"
    if isinstance(key, tuple):
        return " / ".join(fmt(m[k]) for k in key if k in m)
    return fmt(m[key]) if key in m else "–"


def expert_table() -> str:
    path = RESULTS / "expert_ant.json"
    if not path.is_file():
        return "(no bench/results/data/expert_ant.json yet)"
    e = json.loads(path.read_text())
    lines = ["| figure | value |", "|---|---|"]
    lines.append(
        f"| speed along a fixed direction, deterministic (m / step) | {e['expert/speed']:.3f} "
        f"(min over {e.get('directions', 8)} directions {e['expert/speed_min']:.3f}) |"
    )
    lines.append(f"| fall rate (1000-step episodes) | {e['expert/fall_rate']:.2f} |")
    for maze in ("medium", "large", "giant"):
        if f"{maze}/oracle/success" in e:
            tasks = " / ".join(f"{e[f'{maze}/oracle/task{k}_success']:.2f}" for k in range(1, 6))
            lines.append(
                f"| BFS oracle + expert, σ {e['noise']}, {maze} (tasks 1–5) | **{e[f'{maze}/oracle/success']:.2f}** "
                f"({tasks}; {e['episodes_per_task']} episodes per task) |"
            )
    return "\n".join(lines)


def dataset_tables() -> str:
    files = sorted(RESULTS.glob("generate_antmaze-*.json"))
    if not files:
        return "(no antmaze datasets generated yet)"
    runs = [json.loads(p.read_text()) for p in files]
    speed = ["| dataset | rows | workers: seconds (rows/s) | same bytes on 1 and 2 workers |", "|---|---|---|---|"]
    for r in runs:
        cells = ", ".join(f"{x['workers']}: {x['seconds']:.0f} s ({x['rows_per_second']:.0f})" for x in r["runs"])
        same = r["byte_identical_across_runs"] if len(r["runs"]) > 1 else "–"
        speed.append(f"| {r['dataset']} | {r['rows_total']} | {cells} | {same} |")
    head = "| metric | " + " | ".join(r["dataset"].removeprefix("antmaze-").removesuffix("-v0") for r in runs) + " |"
    metrics = [head, "|---|" + "---|" * len(runs)]
    for label, key in KEYS:
        row = [cell(r["metrics"], key) for r in runs]
        metrics.append(f"| {label} | " + " | ".join(row) + " |")
    return "\n".join(speed) + "\n\n" + "\n".join(metrics)


AUGMENT_KEYS = [
    ("trajectories × length", None),
    ("coverage per trajectory (mean)", "data/coverage_per_traj_mean"),
    ("cells travelled (median / p90)", ("data/cells_travelled_median", "data/cells_travelled_p90")),
    ("BFS start → end (median / p90)", ("data/horizon_start_end_median", "data/horizon_start_end_p90")),
    ("BFS max reach from start (median / p90)", ("data/horizon_max_reach_median", "data/horizon_max_reach_p90")),
    ("evaluation tasks reachable within one trajectory", "data/tasks_reachable"),
    ("xy step (mean / p95)", ("data/xy_step_mean", "data/xy_step_p95")),
    ("xy jumps: steps > 2x any real one (rows / trajs)", ("data/xy_jump_fraction", "data/xy_jump_trajectories")),
    ("replay xy error per step (mean / p95)", ("data/replay_xy_error_mean", "data/replay_xy_error_p95")),
    ("replay whole-state error (mean / p95)", ("data/replay_error_mean", "data/replay_error_p95")),
    ("junction xy error (mean / p95)", ("data/junction_xy_error_mean", "data/junction_xy_error_p95")),
    ("junction whole-state error (mean)", "data/junction_error_mean"),
    ("torso height (mean / min)", ("data/torso_height_mean", "data/torso_height_min")),
    ("posture outside the data's range (rows)", "data/posture_outside_fraction"),
    ("torso quaternion norm error (max)", "data/quaternion_norm_error_max"),
    ("flipped (on its back)", "data/flipped_fraction"),
    ("windows left stitched (no draw in the support)", "data/unrefined_window_fraction"),
]


def augment_table(paths: list[Path]) -> str:
    """Columns: original, unrefined and refined of the first manifest, then the refined data of the others."""
    runs = [(p, json.loads(p.read_text())) for p in paths]
    cols = [("original", runs[0][1]["metrics"]["original"])]
    cols.append(("stitched, unrefined", runs[0][1]["metrics"]["stitched (unrefined)"]))
    cols += [(f"refined ({p.stem})", r["metrics"]["augmented"]) for p, r in runs]
    lines = ["| metric | " + " | ".join(c for c, _ in cols) + " |", "|---|" + "---|" * len(cols)]
    for label, key in AUGMENT_KEYS:
        row = [cell(m, key) or "–" for _, m in cols]
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    timing = ["| stage | " + " | ".join(p.stem for p, _ in runs) + " |", "|---|" + "---|" * len(runs)]
    stages = list(runs[0][1]["timings_s"])
    for st in [*stages, "total"]:
        vals = [r["timings_s"].get(st) if st != "total" else sum(r["timings_s"].values()) for _, r in runs]
        timing.append(f"| {st} | " + " | ".join("–" if v is None else f"{v:.0f} s" for v in vals) + " |")
    rss = [r.get("peak_rss_mib") for _, r in runs]
    if any(v is not None for v in rss):
        timing.append("| peak RSS | " + " | ".join("–" if v is None else f"{v / 1024:.1f} GiB" for v in rss) + " |")
    return "\n".join(lines) + "\n\n" + "\n".join(timing)


if __name__ == "__main__":
    import sys

    if len(sys.argv) > 2 and sys.argv[1] == "--augment":
        print(augment_table([Path(a) for a in sys.argv[2:]]))
    else:
        print(expert_table())
        print()
        print(dataset_tables())
