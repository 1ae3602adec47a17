"""The paper's downstream experiment on this machine: agents trained on original vs SCoTS-augmented data.

    python experiments/reproduce.py --profile cpu --datasets medium large --agents hd hiql gciql crl \
        --seeds 0 1 2 --out runs/repro
    python experiments/reproduce.py --datasets antmaze-medium-stitch-v0 --data original scots scots-norefine \
        --agents hiql --seeds 0 --out runs/repro-ant

`--datasets` takes OGBench dataset names, or `medium`/`large`/`giant` for pointmaze-<size>-stitch-v0.
Every cell (dataset, data, agent, seed) is a checkpoint directory `OUT/<key>/<data>/<agent>-s<seed>` with
its `eval-<env>.json` (key = the short name, or the dataset name); a cell already done is skipped, so the
table can be built over several sessions (e.g. `--seeds 0` now, the rest later) and re-printed with
`--table-only`; when `runs/` is lost, `--import-cells EXPORT...` counts the cells of earlier `--export` files
as done (those whose config and augmentation still match). Per dataset: generate it with OGBench's protocol
if missing, augment it once (SCoTS, `--augment-profile`, seed 0), then train each agent on the original data and
on the augmented data only (SCoTS's aug_only), and evaluate each on OGBench's 5 tasks. `scots-norefine` is the
refinement ablation: the same stitched trajectories (the scots run's φ and inverse dynamics, reused) left
unrefined.
HD's low-level controller is trained on the original data with the same seed, as the SCoTS scripts do: GCIQL
on pointmaze and antmaze explore, CRL on antmaze stitch (`scots_core.hyperparams.hd_controller`); HD is
evaluated with the SCoTS code's step budget (`hd_step_budget`: 1000, or 2000 on giant, antmaze large and
explore), every other agent with OGBench's 1000 unless `--max-steps` is given.
`--hd-controllers scots` also evaluates each HD cell with the same seed's controller trained on the SCoTS data
(beside the cell's record, and a table row of its own).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from scots_core.agents import agent_config
from scots_core.agents.hd import HDConfig, fitted_config
from scots_core.atomic import atomic_write_json, atomic_write_text
from scots_core.augment import augment
from scots_core.config import AugmentSpec, augment_spec, config_hash, parse_overrides
from scots_core.datasets import load_npz
from scots_core.envs import parse_dataset_name
from scots_core.evaluate import evaluate_checkpoint
from scots_core.experiment import (
    Cell,
    cell_evaluation,
    eval_seed,
    plan_cells,
    planning_change,
    replan_cell,
    same_cell,
    train_checkpoint,
    without_threads,
    write_eval,
)
from scots_core.generate import default_generate_config, generate_dataset
from scots_core.hyperparams import hd_controller, hd_step_budget
from scots_core.profiles import PROFILES
from scots_core.provenance import git_commit, machine, run_commit, sha256_file
from scots_core.resume import Resume
from scots_core.suites import PROTOCOLS, SUITES, VALIDATION, Protocol, Suite, record_name

# success rates (%) the papers report: the SCoTS paper's main table (HD), its GCRL table and rebuttal (HIQL/CRL
# + SCoTS, the refinement ablation) and OGBench's paper (the GCRL agents on the original data)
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
    ("giant", "original", "hd"): "0",
    ("giant", "scots", "hd"): "100",
    ("giant", "original", "hiql"): "0",
    ("giant", "scots", "hiql"): "27",
    ("giant", "original", "gciql"): "0",
    ("giant", "original", "crl"): "0",
    ("giant", "scots", "crl"): "18",
    ("giant", "original", "qrl"): "50",
    ("medium", "original", "gcbc"): "23±18",
    ("large", "original", "gcbc"): "7±5",
    ("antmaze-medium-stitch-v0", "original", "hiql"): "94±1",
    ("antmaze-medium-stitch-v0", "original", "gciql"): "29±6",
    ("antmaze-medium-stitch-v0", "original", "crl"): "53±6",
    ("antmaze-medium-stitch-v0", "original", "qrl"): "59±7",
    ("antmaze-medium-stitch-v0", "original", "gcbc"): "45±11",
    ("antmaze-large-stitch-v0", "original", "hd"): "36±2",
    ("antmaze-large-stitch-v0", "scots", "hd"): "93±1",
    ("antmaze-large-stitch-v0", "scots-norefine", "hd"): "85±3",
    ("antmaze-large-stitch-v0", "original", "hiql"): "67±5",
    ("antmaze-large-stitch-v0", "scots", "hiql"): "91±2",
    ("antmaze-large-stitch-v0", "scots-norefine", "hiql"): "52±2",
    ("antmaze-large-stitch-v0", "original", "gciql"): "7±2",
    ("antmaze-large-stitch-v0", "original", "crl"): "11±2",
    ("antmaze-giant-stitch-v0", "original", "hd"): "0±0",
    ("antmaze-giant-stitch-v0", "scots", "hd"): "87±2",
    ("antmaze-giant-stitch-v0", "original", "hiql"): "2±2",
    ("antmaze-giant-stitch-v0", "scots", "hiql"): "55±5",
    ("antmaze-giant-stitch-v0", "scots-norefine", "hiql"): "11±2",
    ("antmaze-giant-stitch-v0", "original", "crl"): "0±0",
    ("antmaze-giant-stitch-v0", "scots", "crl"): "2",
    ("antmaze-medium-explore-v0", "original", "hiql"): "37±10",
    ("antmaze-medium-explore-v0", "original", "gciql"): "13±2",
    ("antmaze-medium-explore-v0", "original", "crl"): "3±2",
    ("antmaze-large-explore-v0", "original", "hd"): "13",
    ("antmaze-large-explore-v0", "scots", "hd"): "98±1",
    ("antmaze-large-explore-v0", "original", "hiql"): "4±5",
    ("antmaze-large-explore-v0", "scots", "hiql"): "77",
    ("antmaze-large-explore-v0", "original", "gciql"): "0±0",
    ("antmaze-large-explore-v0", "original", "crl"): "0±0",
    ("antmaze-large-explore-v0", "scots", "crl"): "19",
}
SHORT = {"medium", "large", "giant"}  # pointmaze-<size>-stitch-v0, the layout of the first reproduction
VARIANTS = ("original", "scots", "scots-norefine")
AUG_FOLDERS = {"scots": "augmented", "scots-norefine": "augmented-norefine"}  # each augmented variant's folder


def aug_folder(data: str, augment_seed: int = 0) -> str:
    """The folder of an augmented variant made with `augment_seed` (seed 0: the variant's own folder)."""
    return AUG_FOLDERS[data] + (f"-s{augment_seed}" if augment_seed else "")


def dataset_name(key: str) -> str:
    return f"pointmaze-{key}-stitch-v0" if key in SHORT else key


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def dataset_files(
    key: str,
    data_dir: Path,
    aug_root: Path,
    augment_profile: str,
    variants: list[str],
    threads: int = 2,
    augment_overrides: dict[str, Any] | None = None,
    augment_seed: int = 0,
) -> dict[str, Path]:
    """The original file (generated if missing) and each asked-for augmented variant (augmented if missing), the
    augmentation with `threads` torch threads (`--threads`: a run pinned to one core must not run two) and the
    profile changed by `augment_overrides` (`--augment-set`, e.g. an ablation of one switch in its own --out).
    `augment_seed`: the augmentation's seed; seed 0's folders are `augmented`, `augmented-norefine`, seed k's
    `augmented-sK`, `augmented-norefine-sK` (`aug_folder`)."""
    over = {**(augment_overrides or {}), "threads": threads}
    name = dataset_name(key)
    original = data_dir / f"{name}.npz"
    if not original.exists():
        log(f"generating {name} (OGBench protocol)")
        generate_dataset(default_generate_config(name), data_dir, workers=2)
    files = {"original": original}
    aug_dir = aug_root / aug_folder("scots", augment_seed)
    if "scots" in variants or "scots-norefine" in variants:
        files["scots"] = aug_dir / f"{name}-augmented.npz"
        spec = augment_spec(augment_profile, augment_seed, over, original.name)  # type: ignore[arg-type]
        if not files["scots"].exists():
            log(f"augmenting {name} with the {augment_profile} profile")
            augment(original, aug_dir, spec)
        check_augmentation(aug_dir, spec)
    if "scots-norefine" in variants:
        nr_dir = aug_root / aug_folder("scots-norefine", augment_seed)
        files["scots-norefine"] = nr_dir / f"{name}-augmented.npz"
        no_refine = {**over, "refine": {**over.get("refine", {}), "enabled": False}}
        spec = augment_spec(augment_profile, augment_seed, no_refine, original.name)  # type: ignore[arg-type]
        if not files["scots-norefine"].exists():
            log(f"stitching {name} without refinement (the scots run's φ and inverse dynamics)")
            ck = {k: aug_dir / "checkpoints" / f"{k}.pt" for k in ("phi", "invdyn", "stitcher")}
            augment(original, nr_dir, spec, checkpoints=ck)
        check_augmentation(nr_dir, spec)
    return files


def existing_files(key: str, data_dir: Path, aug_root: Path, variants: list[str]) -> dict[str, Path] | None:
    """The files `dataset_files` would give, where they exist, without generating or augmenting anything (for
    `--table-only --import-cells`): None without the original file, and only the augmented variants made."""
    name = dataset_name(key)
    original = data_dir / f"{name}.npz"
    if not original.exists():
        return None
    files = {"original": original}
    for data, folder in AUG_FOLDERS.items():
        path = aug_root / folder / f"{name}-augmented.npz"
        if data in variants and path.exists():
            files[data] = path
    return files


def check_augmentation(aug_dir: Path, spec: Any) -> None:
    """Refuse an augmented folder made with another spec than the one this run resolves to (a profile changed
    since it was made, or a folder copied in from another experiment): its cells would be mislabelled. Thread
    counts aside, as for cells: a folder made on more or fewer cores is the same data."""
    manifest = aug_dir / "manifest.json"
    if not manifest.exists():
        raise SystemExit(f"{aug_dir}: an augmented file without manifest.json; remove the folder to augment again")
    saved = json.loads(manifest.read_text()).get("spec")
    try:
        _, same = same_cell(spec, saved)
    except (ValidationError, TypeError) as e:
        raise SystemExit(
            f"{aug_dir}: its manifest's spec cannot be read ({e}); remove the folder to augment again"
        ) from e
    if not same:
        ours = without_threads(spec.model_dump(mode="json"))
        theirs = without_threads(type(spec).model_validate(saved).model_dump(mode="json"))
        diff = sorted(_diff_keys(theirs, ours))
        raise SystemExit(
            f"{aug_dir}: made with another augmentation spec than --augment-profile resolves to (differs in "
            f"{', '.join(diff[:6])}); move the folder aside, or pass the --out it belongs to, to augment again"
        )


def same_augmentation(theirs: dict[str, Any], ours: dict[str, Any]) -> bool:
    """Whether two augmentation records (an export's `augmentations` entry, a manifest) hold the same spec:
    each validated as today's AugmentSpec, so a field added since whose default is the old behaviour does not
    make it another augmentation, and thread counts aside. Records without a spec compare by config hash."""
    if "spec" in theirs and "spec" in ours:
        try:
            a, b = (AugmentSpec.model_validate(r["spec"]).model_dump(mode="json") for r in (theirs, ours))
        except (ValidationError, TypeError):
            return False
        return bool(without_threads(a) == without_threads(b))
    return theirs.get("config_hash") is not None and theirs.get("config_hash") == ours.get("config_hash")


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two nested dicts differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def cell_config(agent: str, data: Path, args: argparse.Namespace, controller_agent: str | None) -> Any:
    """The config `--profile` resolves to for a cell (HD: driven by a `controller_agent` checkpoint)."""
    agent_set = getattr(args, "agent_overrides", {})
    over: dict[str, Any] = {**agent_set.get(agent, {}), "threads": args.threads}
    if agent == "hd":
        over["controller"] = {**over.get("controller", {}), "threads": args.threads}
        if controller_agent is not None:  # the controller's agent, so the HD config records what drives it
            over["controller"] = {**agent_set.get(controller_agent, {}), **over["controller"]}
            over["controller"]["agent"] = controller_agent
    cfg = agent_config(agent, args.profile, data, over)
    # training lowers HD's high horizon to what the data's episodes hold, and the checkpoint records that
    return fitted_config(cfg, _longest_episode(data)) if isinstance(cfg, HDConfig) else cfg


def parse_agent_overrides(
    items: list[str], agents: list[str], profile: str, datasets: list[str]
) -> dict[str, dict[str, Any]]:
    """`--agent-set` items as {agent: overrides}, each checked against the config it changes on every dataset
    (ValueError / ValidationError naming the field): an agent this run trains, HD's controllers included."""
    over = parse_overrides(items)
    trained = set(agents) | (
        {hd_controller(parse_dataset_name(dataset_name(k))) for k in datasets} if "hd" in agents else set()
    )
    for agent, fields in over.items():
        if agent not in trained:
            raise ValueError(f"'{agent}' is not an agent of this run (--agents {' '.join(agents)})")
        if not isinstance(fields, dict):
            raise ValueError(f"'{agent}={fields}' must look like {agent}.field=value")
        for key in datasets:
            agent_config(agent, profile, f"{dataset_name(key)}.npz", fields)  # type: ignore[arg-type]
    return over


@functools.cache
def _sha256(path: Path, mtime_ns: int) -> str:  # the export is rewritten after every cell: hash a file once
    return sha256_file(path)


@functools.cache
def _longest_episode(data: Path) -> int:
    return int(load_npz(data).episode_lengths.max())


def run_cell(
    ck: Path,
    agent: str,
    data: Path,
    env: str,
    args: argparse.Namespace,
    seed: int,
    controller: Path | None,
    need_weights: bool = False,
    before_training: Callable[[], Any] | None = None,
    cell: Cell | None = None,
) -> dict[str, Any]:
    """Train and evaluate one cell, or return its record when it is done. `need_weights`: the cell's checkpoint
    is needed (HD's controller), so a cell imported without weights is trained and evaluated anew.
    `before_training` runs only when the cell is about to be trained (HD: make sure its controller has weights).
    `cell`: the plan's cell (`plan_cells`), whose evaluations it runs; without one, `cell_evaluation`'s for
    `args`' protocol, suites, episodes and step budget."""
    out = ck / f"eval-{env}.json"
    # the controller's agent (its cell directory is AGENT-sSEED: an HD cell done or imported may not need it trained)
    ctrl_agent = controller.name.rsplit("-", 1)[0] if controller is not None else None
    cfg = cell_config(agent, data, args, ctrl_agent)
    if need_weights and out.exists() and not (ck / "agent.pt").exists():
        log(f"{ck} was imported without weights and drives HD: training it anew")
        out.unlink()
    if (ck / "config.json").exists():  # resuming: a cell trained with another config is not this cell
        saved = json.loads((ck / "config.json").read_text())
        try:
            saved_cfg, same = same_cell(cfg, saved["config"])
        except ValidationError as e:
            raise SystemExit(
                f"{ck} holds a config this code cannot read ({e}): move it away or use another --out"
            ) from e
        changed = None if same else planning_change(cfg, saved_cfg)
        if changed is not None:  # only how HD plans changed: evaluate its weights again (train them if none)
            replan_cell(ck, env, saved, saved_cfg, changed, log)
        elif not same:
            raise SystemExit(
                f"{ck} was trained with another config than `--profile {args.profile}` resolves to now"
                f" ({config_hash(saved_cfg)[:10]} vs {config_hash(cfg)[:10]}): move it away or use another --out"
            )
    if cell is not None:
        evaluations = cell.evaluations
    else:
        dataset = dataset_name(ck.parent.parent.name)
        evaluations = tuple(
            cell_evaluation(agent, dataset, seed, args.protocol, suite, args.episodes, args.max_steps)
            for suite in args.suites
        )
    records = {ev.suite: (ev, ck / ev.record) for ev in evaluations}
    if all(r.exists() for _, r in records.values()):
        return dict(json.loads(next(iter(records.values()))[1].read_text()))
    if not (ck / "agent.pt").exists():
        if before_training is not None:
            before_training()
        log(f"train {ck} ({config_hash(cfg)[:10]})")
        resume = Resume(ck / "resume")  # a stopped run resumes the training where its last state was written
        trained = train_checkpoint(cfg, [data], seed, ck, controller, resume=resume)
        resumed = ", ".join(f"{stage} from step {step}" for stage, step in resume.resumed.items())
        log(f"  trained in {trained.seconds:.0f} s" + (f" (resumed: {resumed})" if resumed else ""))
    first: dict[str, Any] | None = None
    for suite, (ev, record) in records.items():
        if record.exists():
            first = first or json.loads(record.read_text())
            continue
        summary, results = evaluate_checkpoint(
            ck,
            env,
            ev.episodes,
            seed=ev.seed,
            max_steps=ev.max_steps,
            workers=args.workers,
            suite=suite,
            pairs=ev.pairs,
            suite_seed=ev.suite_seed,
        )
        title = f"{ck.parent.name}/{ck.name} on {env} ({ev.protocol}, {suite})"
        write_eval(summary, results, record, record.with_suffix(".png"), title)
        log(
            f"  {ck.name}: {ev.protocol} {suite} success {summary['success']:.3f} "
            f"({summary['seconds']:.0f} s eval, {ev.max_steps} steps)"
        )
        first = first or summary
    assert first is not None
    return first


def controller_record(hd_ck: Path, env: str, data: str, ctrl_agent: str, seed: int) -> Path:
    """Where an HD cell's evaluation with another controller goes: beside the cell's own record, named as
    `scots evaluate --controller` names it (the controller checkpoint's data variant and directory)."""
    return hd_ck / f"eval-{env}-controller-{data}-{ctrl_agent}-s{seed}.json"


def run_controller_swap(
    hd_ck: Path, controller: Path, env: str, args: argparse.Namespace, seed: int, data: str
) -> dict[str, Any] | None:
    """`--hd-controllers`: the HD cell's trained plans followed by `controller` (the same seed's GCRL cell on
    another data variant), evaluated as the cell is (its seed, episodes and step budget), or its record when done.
    None when the HD cell was imported without weights (nothing to plan with)."""
    out = controller_record(hd_ck, env, data, controller.name.rsplit("-", 1)[0], seed)
    if out.exists():
        return dict(json.loads(out.read_text()))
    if not (hd_ck / "agent.pt").exists():
        log(f"{hd_ck} was imported without weights: no evaluation with the {data} controller")
        return None
    kind = parse_dataset_name(dataset_name(hd_ck.parent.parent.name))
    budget = args.max_steps or hd_step_budget(kind)
    summary, results = evaluate_checkpoint(
        hd_ck, env, args.episodes, seed=eval_seed(seed), max_steps=budget, workers=args.workers, controller=controller
    )
    title = f"{hd_ck.parent.name}/{hd_ck.name} with {data}/{controller.name} on {env}"
    write_eval(summary, results, out, out.with_suffix(".png"), title)
    log(f"  {hd_ck.name} with {data}/{controller.name}: success {summary['success']:.3f}")
    return summary


def _controller_runs(hd_ck: Path, env: str) -> dict[str, Path]:
    """An HD cell's evaluations with other controllers: {"<data>/<agent>": record path}."""
    runs = {}
    prefix = f"eval-{env}-controller-"
    for f in sorted(hd_ck.glob(f"{prefix}*.json")):
        stem = f.name.removeprefix(prefix).removesuffix(".json")  # DATA-AGENT-sSEED
        parts = stem.rsplit("-", 2)
        if len(parts) == 3 and parts[0] in VARIANTS and parts[2] == hd_ck.name.rsplit("-", 1)[1]:
            runs[f"{parts[0]}/{parts[1]}"] = f
    return runs


def import_cells(
    exports: list[Path], out: Path, key: str, files: dict[str, Path], args: argparse.Namespace
) -> list[str]:
    """Write the finished cells of earlier `--export` files into `out/key/...` as done (eval-ENV.json and
    config.json, each with an `imported` record of the export's file, commit and command; no weights), for the
    `--data`, `--agents` and `--seeds` asked for. A cell is imported only when it is not done here, its saved
    config is the one `--profile` resolves to now (threads aside) and, on SCoTS data, the export's augmentation
    has this run's augmentation config hash; every cell left out is logged with the reason. Returns the cells
    imported (`data/agent-sSEED`)."""
    env = parse_dataset_name(dataset_name(key)).env_id
    done: list[str] = []
    for path in exports:
        exp = json.loads(path.read_text())
        source = {"file": str(path), "commit": exp.get("commit"), "command": exp.get("command")}
        # the original data the export's run had (where the export says): a dataset regenerated on another
        # machine can differ in its bytes (another draw of the same protocol); its cells still count, with the
        # digest they were trained on kept under `imported`
        theirs_sha = exp.get("data", {}).get(key, {}).get("original", {}).get("sha256")
        original = files.get("original")
        ours_sha = _sha256(original, original.stat().st_mtime_ns) if original and original.exists() else None
        source["original_sha256"] = theirs_sha
        if ours_sha is not None and theirs_sha != ours_sha:
            log(
                f"import {path}: its run's {dataset_name(key)} was {theirs_sha[:12] if theirs_sha else 'not recorded'}"
                f", here {ours_sha[:12]}: imported cells keep theirs under `imported`"
            )
        for data in args.data:
            if data not in files:  # --table-only before this data was made: its cells resolve against it
                log(f"import {path}: {key}/{data} left out (no {data} data here yet)")
                continue
            variant = AUG_FOLDERS.get(data)
            if variant is not None:
                theirs = exp.get("augmentations", {}).get(f"{key}/{variant}", {})
                manifest = out / key / variant / "manifest.json"
                ours = json.loads(manifest.read_text()) if manifest.exists() else {}
                if not same_augmentation(theirs, ours):
                    if any(c.startswith(f"{key}/{data}/") for c in exp.get("cells", {})):
                        log(
                            f"import {path}: {key}/{data} left out (augmentation {theirs.get('config_hash')} here "
                            f"{ours.get('config_hash')})"
                        )
                    continue
            for agent in args.agents:
                seeds = exp.get("cells", {}).get(f"{key}/{data}/{agent}", {}).get("seeds", {})
                for seed in args.seeds:
                    cell = seeds.get(f"s{seed}")
                    ck = out / key / data / f"{agent}-s{seed}"
                    name = f"{data}/{agent}-s{seed}"
                    if cell is None or (ck / f"eval-{env}.json").exists() or (ck / "config.json").exists():
                        continue
                    ctrl = (cell.get("controller") or {}).get("agent") if agent == "hd" else None
                    cfg = cell_config(agent, files[data], args, ctrl)
                    try:
                        theirs, same = same_cell(cfg, cell["config"])
                    except (ValidationError, KeyError, TypeError) as e:
                        log(f"import {path}: {name} left out (its config cannot be read: {e})")
                        continue
                    if not same:
                        log(f"import {path}: {name} left out (trained with another config than --profile's)")
                        continue
                    record = cell.get("record") or {
                        "success": cell["success"] / 100,
                        "episodes": cell["eval"].get("episodes"),
                        "tasks": {t: {"success": v / 100} for t, v in cell["per_task"].items()},
                        "env": env,
                        "seed": cell["eval"].get("seed"),
                        "max_steps": cell["eval"].get("max_steps"),
                        **({"planning": cell["eval"]["planning"]} if cell["eval"].get("planning") else {}),
                    }
                    meta = {
                        "agent": agent,
                        "config": theirs.model_dump(mode="json"),
                        "config_hash": cell.get("config_hash"),
                        "train_seconds": cell.get("train_seconds"),
                        "seed": seed,
                        **({"dataset_sha256": cell["dataset_sha256"]} if cell.get("dataset_sha256") else {}),
                        **({"controller": cell["controller"]} if cell.get("controller") else {}),
                        "imported": {**source, "eval_seconds": cell.get("eval_seconds")},
                    }
                    ck.mkdir(parents=True, exist_ok=True)
                    atomic_write_json(ck / "config.json", meta, indent=2, sort_keys=True)
                    atomic_write_json(ck / f"eval-{env}.json", {**record, "imported": source}, indent=2)
                    for run, swap in (cell.get("controllers") or {}).items():  # --hd-controllers' evaluations
                        cdata, cagent = run.split("/")
                        target = controller_record(ck, env, cdata, cagent, seed)
                        atomic_write_json(target, {**swap["record"], "imported": source}, indent=2)
                    done.append(name)
    if done:
        log(f"imported {len(done)} finished cells of {key}: {', '.join(done)}")
    return done


def sample_std(vals: list[float]) -> float:
    """The sample std over seeds (0 for one seed)."""
    return float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0


def seed_cell(seeds: dict[str, Any]) -> dict[str, Any]:
    """An export cell: the mean and sample std of its seeds' success, and the seeds' records."""
    vals = [c["success"] for c in seeds.values()]
    return {"mean": float(np.mean(vals)), "std": sample_std(vals), "seeds": seeds}


def mean_std(vals: list[float]) -> str:
    """A table entry: mean ± sample std over seeds, or a dash without any."""
    return f"{np.mean(vals):.0f}±{sample_std(vals):.0f}" if vals else "–"


def table(
    out: Path,
    mazes: list[str],
    agents: list[str],
    variants: tuple[str, ...] = ("original", "scots"),
    protocol: Protocol = VALIDATION,
    suite: Suite = "ogbench",
) -> str:
    """The success table of the cells' records under `protocol` on `suite` (also written as OUT/table.md and
    table.json for the validation protocol's OGBench tasks, OUT/table-PROTOCOL-SUITE.* otherwise)."""
    head = " | ".join(f"{v} (ours)" for v in variants)
    paper_head = " | ".join(f"{v} (paper)" for v in variants)
    lines = [
        f"| dataset | agent | {head} | seeds | {paper_head} |",
        "|---|---|" + "---|" * (2 * len(variants) + 1),
    ]
    cells: dict[str, Any] = {}
    for maze in mazes:
        env = parse_dataset_name(dataset_name(maze)).env_id
        for agent in agents:
            row = []
            counts = []
            for data in variants:
                per_seed = {
                    f.parent.name.rsplit("-", 1)[1]: 100 * json.loads(f.read_text())["success"]
                    # the cell's record only (not eval-ENV.run.json, nor evaluations under other settings)
                    for f in sorted((out / maze / data).glob(f"{agent}-s*/{record_name(env, protocol, suite)}"))
                }
                cells[f"{maze}/{data}/{agent}"] = per_seed  # {"s0": success %, ...}
                vals = list(per_seed.values())
                counts.append(len(vals))
                row.append(mean_std(vals))
            n = str(counts[0]) if len(set(counts)) == 1 else "/".join(map(str, counts))
            paper = [PAPER.get((maze, d, agent), "–") for d in variants]
            name = dataset_name(maze).removesuffix("-v0")
            lines.append(f"| {name} | {agent} | {' | '.join(row)} | {n} | {' | '.join(paper)} |")
            if agent == "hd" and protocol == VALIDATION and suite == "ogbench":  # --hd-controllers (validation)
                swaps: dict[str, dict[str, dict[str, float]]] = {}
                for data in variants:
                    for ck in sorted((out / maze / data).glob("hd-s*")):
                        for run, path in _controller_runs(ck, env).items():
                            seed_name = ck.name.rsplit("-", 1)[1]
                            success = 100 * json.loads(path.read_text())["success"]
                            swaps.setdefault(run, {}).setdefault(data, {})[seed_name] = success
                for run, by_data in sorted(swaps.items()):
                    cells[f"{maze}/hd-controller-{run.replace('/', '-')}"] = by_data
                    row = [mean_std(list(by_data.get(data, {}).values())) for data in variants]
                    ns = "/".join(str(len(by_data.get(d, {}))) for d in variants)
                    label = f"hd, {run.replace('/', ' ')} controller"
                    lines.append(
                        f"| {name} | {label} | {' | '.join(row)} | {ns} | {' | '.join('–' for _ in variants)} |"
                    )
    stem = "table" if (protocol, suite) == (VALIDATION, "ogbench") else f"table-{protocol.name}-{suite}"
    atomic_write_json(out / f"{stem}.json", cells, indent=2)
    text = "\n".join(lines)
    atomic_write_text(out / f"{stem}.md", f"{protocol.name} protocol, {suite} suite\n\n{text}\n")
    return text


def export(
    out: Path,
    mazes: list[str],
    agents: list[str],
    variants: tuple[str, ...],
    command: str,
    commit: str | None = None,
    data_dir: Path | None = None,
    protocol: Protocol = VALIDATION,
) -> dict[str, Any]:
    """Every finished cell's record under `protocol` (OGBench's tasks; its held-out suite's record under
    `heldout` where the cell has one; each with its protocol fingerprint) in one self-describing dict: the
    commit (`commit`: the tree the run started from, default the current one) and command that wrote the
    export, the sha256 of each original dataset file found in `data_dir` (`data`: a dataset generated on
    another machine can differ in its bytes), and per cell and seed the success, the per-task successes, the
    evaluation's seed, budget and planning settings, the resolved training config and its hash, the training
    and evaluation seconds, and for SCoTS data the augmentation's config hash, spec, stage timings, data
    metrics and file hashes."""
    cells: dict[str, Any] = {}
    augmentations: dict[str, Any] = {}
    for maze in mazes:
        env = parse_dataset_name(dataset_name(maze)).env_id
        folders = [f for v in AUG_FOLDERS.values() for f in [out / maze / v, *sorted((out / maze).glob(f"{v}-s*"))]]
        for folder in folders:
            manifest = folder / "manifest.json"
            if manifest.exists():
                m = json.loads(manifest.read_text())
                augmentations[f"{maze}/{folder.name}"] = {
                    "config_hash": m["config_hash"],
                    "spec": m["spec"],
                    # what it made from which file, how fast
                    **{k: m[k] for k in ("input", "timings_s", "metrics", "files", "machine") if k in m},
                }
        for agent in agents:
            for data in variants:
                per_seed: dict[str, Any] = {}
                for f in sorted((out / maze / data).glob(f"{agent}-s*/{record_name(env, protocol, 'ogbench')}")):
                    ev = json.loads(f.read_text())
                    held = f.with_name(record_name(env, protocol, "heldout"))
                    meta = json.loads((f.parent / "config.json").read_text())
                    run = f.with_name(f"eval-{env}.run.json")
                    imported = meta.get("imported")
                    eval_seconds = json.loads(run.read_text()).get("seconds") if run.exists() else None
                    per_seed[f.parent.name.rsplit("-", 1)[1]] = {
                        "success": 100 * ev["success"],
                        "per_task": {k: 100 * v["success"] for k, v in ev.get("tasks", {}).items()},
                        "eval": {k: ev.get(k) for k in ("episodes", "seed", "max_steps", "planning")},
                        "fingerprint": ev.get("fingerprint", {}).get("hash"),
                        "eval_seconds": imported.get("eval_seconds") if imported else eval_seconds,
                        "train_seconds": meta.get("train_seconds"),
                        "config_hash": meta.get("config_hash"),
                        "dataset_sha256": meta.get("dataset_sha256"),  # the bytes it trained on
                        "trained_at": meta.get("commit"),  # the code that trained the cell
                        "machine": meta.get("machine"),  # the CPU that trained it
                        "config": meta.get("config"),
                        "controller": meta.get("controller"),
                        "record": {k: v for k, v in ev.items() if k != "imported"},  # eval-ENV.json as written
                        **({"imported": imported} if imported else {}),
                    }
                    if held.exists():
                        rec = json.loads(held.read_text())
                        per_seed[f.parent.name.rsplit("-", 1)[1]]["heldout"] = {
                            "success": 100 * rec["success"],
                            "fingerprint": rec.get("fingerprint", {}).get("hash"),
                            "record": rec,
                        }
                    swaps = {}  # --hd-controllers: the same plans followed by the controller trained on other data
                    for run, path in _controller_runs(f.parent, env).items():
                        rec = json.loads(path.read_text())
                        swaps[run] = {
                            "success": 100 * rec["success"],
                            "per_task": {k: 100 * v["success"] for k, v in rec.get("tasks", {}).items()},
                            "record": {k: v for k, v in rec.items() if k != "imported"},
                        }
                    if swaps:
                        per_seed[f.parent.name.rsplit("-", 1)[1]]["controllers"] = swaps
                if per_seed:
                    cells[f"{maze}/{data}/{agent}"] = seed_cell(per_seed)
    digests: dict[str, Any] = {}
    for maze in mazes if data_dir is not None else []:
        original = data_dir / f"{dataset_name(maze)}.npz"  # type: ignore[operator]
        if original.exists():
            digest = _sha256(original, original.stat().st_mtime_ns)
            digests[maze] = {"original": {"file": original.name, "sha256": digest}}
    return {
        "commit": commit or git_commit(),
        "date": time.strftime("%Y-%m-%d"),
        "command": command,
        "protocol": protocol.name,
        "machine": machine(),  # the CPU writing the export (its data digests are this machine's)
        "data": digests,
        "augmentations": augmentations,
        "cells": cells,
    }


def merge_export(current: dict[str, Any], previous: dict[str, Any]) -> dict[str, Any]:
    """`current` (this run's export) with the cells of the file it replaces that this run's `--out` does not hold
    (e.g. seeds done by another run and imported there, not here): an export is rewritten after every cell, and
    rewriting one from a run over fewer seeds must not drop the others. A carried seed keeps its record and says
    which export it was carried from (`carried`); a seed this run holds is this run's. Augmentation and data
    entries this run lacks are carried the same way. Cells on augmented data whose augmentation this run made
    again with another spec are not carried: they would sit under this run's augmentation record (a GCIQL cell on
    φ 3000 data carried under a φ 10 000 augmentation); the file being replaced keeps them."""
    merged = {**current, "cells": dict(current["cells"])}
    source = {"commit": previous.get("commit"), "command": previous.get("command")}
    ours_aug, theirs_aug = current.get("augmentations", {}), previous.get("augmentations", {})
    stale = {k for k in theirs_aug.keys() & ours_aug.keys() if not same_augmentation(theirs_aug[k], ours_aug[k])}
    for key, cell in previous.get("cells", {}).items():
        dataset, data, _ = key.rsplit("/", 2)
        variant = AUG_FOLDERS.get(data)
        if variant is not None and f"{dataset}/{variant}" in stale:
            log(f"export: {key} not carried (made on another augmentation of {dataset} than this run's)")
            continue
        seeds = dict(merged["cells"].get(key, {}).get("seeds", {}))
        for seed, record in cell.get("seeds", {}).items():
            if seed not in seeds:
                seeds[seed] = {**record, "carried": record.get("carried", source)}
        merged["cells"][key] = seed_cell(dict(sorted(seeds.items())))
    for section in ("augmentations", "data"):
        merged[section] = {**previous.get(section, {}), **current.get(section, {})}
    return merged


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="cpu", choices=PROFILES, help="agent profile")
    p.add_argument("--augment-profile", default="cpu", choices=PROFILES)
    p.add_argument(
        "--datasets", nargs="+", default=["medium", "large"], help="OGBench dataset names, or medium/large/giant"
    )
    p.add_argument(
        "--augment-set",
        action="append",
        default=[],
        metavar="STAGE.FIELD=VALUE",
        help="change one field of the augmentation profile (repeatable), e.g. stitch.max_junction_gap=0.5; "
        "use its own --out: an augmented folder made with another spec is refused",
    )
    p.add_argument("--agents", nargs="+", default=["hd", "hiql", "gciql", "crl"])
    p.add_argument(
        "--agent-set",
        action="append",
        default=[],
        metavar="AGENT.FIELD=VALUE",
        help="change one field of an agent's profile config (repeatable), e.g. gciql.actor_geom=true or "
        "hd.plan_samples=8; it applies to every cell of that agent, HD's controller included; use its own --out "
        "(a cell trained with another config is refused); symlink KEY/augmented from another --out to reuse its data",
    )
    p.add_argument("--data", nargs="+", default=["original", "scots"], choices=list(VARIANTS))
    p.add_argument(
        "--hd-controllers",
        nargs="+",
        default=[],
        choices=[v for v in VARIANTS if v != "original"],
        metavar="DATA",
        help="also evaluate every HD cell with the same seed's controller agent trained on DATA (trained here if "
        "missing; a --data variant), written beside the cell's record as eval-ENV-controller-DATA-AGENT-sSEED.json "
        "and as an extra table row; the cell's own record keeps the original-data controller",
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument(
        "--augment-per-seed",
        action="store_true",
        help="the SCoTS cells of seed s train on an augmentation made with seed s (KEY/augmented-sS; seed 0's is "
        "KEY/augmented), so the seed spread includes the augmentation's; give it its own --out",
    )
    p.add_argument(
        "--protocol",
        default="validation",
        choices=sorted(PROTOCOLS),
        help="evaluation protocol (scots_core.suites): validation (seed 1000 + s, the records every setting is "
        "chosen on, eval-ENV.json) or test (seed 7000 + s, 5 tasks x 50 episodes and the test held-out suite, "
        "eval-ENV-test.json and eval-ENV-test-heldout.json): what the reported table holds",
    )
    p.add_argument(
        "--suites",
        nargs="+",
        default=None,
        choices=list(SUITES),
        help="goal suites to evaluate each cell on (default: ogbench for validation, both for test)",
    )
    p.add_argument(
        "--episodes", type=int, default=None, help="evaluation episodes per task (default: the protocol's, 10 / 50)"
    )
    p.add_argument(
        "--max-steps", type=int, default=None, help="evaluation step budget (default: 1000; HD: the SCoTS budget)"
    )
    p.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    p.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch threads per training and per augmentation (1 for a run pinned to one core)",
    )
    p.add_argument("--out", type=Path, default=Path("runs/repro"))
    p.add_argument("--data-dir", type=Path, default=Path("runs/data"))
    p.add_argument("--table-only", action="store_true", help="only print the table of what is done")
    p.add_argument(
        "--prepare-only",
        action="store_true",
        help="only generate and augment the data the cells need (e.g. on another machine, or before a slice)",
    )
    p.add_argument(
        "--export",
        type=Path,
        default=None,
        help="also write every finished cell (per seed and task, with its resolved config) and the commit and "
        "command to this JSON file (e.g. bench/results/reproduce/), rewritten after every cell; cells of an existing "
        "file that this --out does not hold are kept (marked carried)",
    )
    p.add_argument(
        "--import-cells",
        nargs="+",
        type=Path,
        default=[],
        metavar="EXPORT",
        help="count the finished cells of earlier --export files as done (when runs/ was lost): only cells whose "
        "config, and SCoTS augmentation config hash, match this run's; each keeps its export's commit and command; "
        "with --table-only, imports into --out (where its data is already made) and trains nothing, e.g. to merge "
        "the exports of slices run on several machines into one --export",
    )
    args = p.parse_args(argv)
    args.protocol = PROTOCOLS[args.protocol]
    if args.episodes is None:
        args.episodes = args.protocol.episodes
    elif args.protocol.name == "test" and args.episodes != args.protocol.episodes:
        p.error(f"--episodes: the test protocol evaluates {args.protocol.episodes} episodes per task")
    if args.suites is None:
        args.suites = ["ogbench"] if args.protocol == VALIDATION else list(SUITES)
    args.suites = [s for s in SUITES if s in args.suites]
    if args.hd_controllers and args.protocol != VALIDATION:
        p.error("--hd-controllers: controller swaps are a validation-protocol diagnosis")
    try:
        augment_overrides = parse_overrides(args.augment_set)
        augment_spec(args.augment_profile, 0, augment_overrides)  # fail on a bad field before any work
    except (ValueError, ValidationError) as e:
        p.error(f"--augment-set: {e}")
    for key in args.datasets:
        parse_dataset_name(dataset_name(key))  # fail on an unknown name before any work
    try:
        args.agent_overrides = parse_agent_overrides(args.agent_set, args.agents, args.profile, args.datasets)
    except (ValueError, ValidationError) as e:
        p.error(f"--agent-set: {e}")
    if args.hd_controllers and "hd" not in args.agents:
        p.error("--hd-controllers: evaluates HD cells, so --agents must include hd")
    missing = [d for d in args.hd_controllers if d not in args.data]
    if missing:
        p.error(f"--hd-controllers {' '.join(missing)}: also pass it to --data (its controller trains on that data)")
    variants = tuple(v for v in VARIANTS if v in args.data or v in ("original", "scots"))
    command = "python experiments/reproduce.py " + " ".join(sys.argv[1:] if argv is None else argv)
    commit = run_commit()  # the tree this run started from, not whatever is checked out when a cell ends

    # the file --export replaces: its cells this run does not hold are carried, not dropped
    previous = json.loads(args.export.read_text()) if args.export is not None and args.export.exists() else None

    def write_export() -> None:  # after every cell too, so a run stopped midway leaves its cells exported
        if args.export is not None:
            exported = export(
                args.out, args.datasets, args.agents, variants, command, commit, args.data_dir, args.protocol
            )
            atomic_write_json(args.export, merge_export(exported, previous) if previous else exported, indent=1)

    if not args.table_only:
        for key in args.datasets:
            kind = parse_dataset_name(dataset_name(key))
            ctrl_agent = hd_controller(kind)

            def files_of(seed: int, key: str = key) -> dict[str, Path]:
                aug_seed = seed if args.augment_per_seed else 0
                aug = (args.augment_profile, args.data, args.threads, augment_overrides, aug_seed)
                return dataset_files(key, args.data_dir, args.out / key, *aug)

            if args.prepare_only:
                for seed in args.seeds if args.augment_per_seed else args.seeds[:1]:
                    log(f"{key}: data ready: " + ", ".join(f"{d} {f}" for d, f in files_of(seed).items()))
                continue
            files = files_of(args.seeds[0])
            if args.import_cells:
                import_cells(args.import_cells, args.out, key, files, args)
            cells = plan_cells(
                [dataset_name(key)], args.agents, args.data, args.seeds, args.protocol, args.suites, args.episodes,
                args.max_steps, args.max_steps, augment_per_seed=args.augment_per_seed,
            )  # fmt: skip
            seed_of_files = args.seeds[0]
            for cell in cells:
                if cell.seed != seed_of_files:  # with --augment-per-seed, this seed's augmentation (made if missing)
                    files, seed_of_files = files_of(cell.seed), cell.seed
                ck = args.out / key / cell.folder
                ctrl = cell.controller
                controller = args.out / key / ctrl.folder if ctrl is not None else None
                # HD trains with its controller's weights: a controller imported without them is trained
                # first, and only when the HD cell itself is to be trained
                ready_controller = None if ctrl is None else functools.partial(
                    run_cell, controller, ctrl.agent, files["original"], kind.env_id, args, cell.seed, None, True,
                    cell=ctrl,
                )  # fmt: skip
                run_cell(
                    ck, cell.agent, files[cell.data], kind.env_id, args, cell.seed, controller,
                    before_training=ready_controller, cell=cell,
                )  # fmt: skip
                write_export()
                for cdata in args.hd_controllers if cell.agent == "hd" else []:
                    other = args.out / key / cdata / f"{ctrl_agent}-s{cell.seed}"
                    todo = not controller_record(ck, kind.env_id, cdata, ctrl_agent, cell.seed).exists()
                    if todo and (ck / "agent.pt").exists():  # an HD imported without weights cannot plan
                        run_cell(other, ctrl_agent, files[cdata], kind.env_id, args, cell.seed, None, True)
                    run_controller_swap(ck, other, kind.env_id, args, cell.seed, cdata)
                    write_export()
    elif args.import_cells:  # --table-only: import what an earlier run exported, then print and export it all
        for key in args.datasets:
            files = existing_files(key, args.data_dir, args.out / key, args.data)
            if files is None:
                log(
                    f"{key}: no {dataset_name(key)}.npz in {args.data_dir}: nothing imported (the cells' configs "
                    "resolve against the data)"
                )
                continue
            import_cells(args.import_cells, args.out, key, files, args)
    for suite in args.suites:
        print(f"{args.protocol.name} protocol, {suite} suite")
        print(table(args.out, args.datasets, args.agents, variants, args.protocol, suite))
    write_export()
    if args.export is not None:
        print(f"exported {args.export}")


if __name__ == "__main__":
    main()
