"""One cell of an experiment table: train an agent on datasets, then evaluate it, the same way wherever it runs.

`scots train` + `scots evaluate`, `experiments/reproduce.py` and the service's `train` and `evaluate` jobs
(alone or as a pipeline's children) all go through the functions here, so a cell (agent, datasets, profile,
seed, evaluation settings) gives the same `eval-ENV.json` bytes whichever way it was run:

- `plan_cells`: the cells of a table (dataset, data variant, agent, seed, HD's controller cell, the evaluations
  with their suites, seeds, episodes and step budget): `reproduce.py` runs them locally, the service's
  pipeline as jobs, and `scots evaluate` takes its defaults from `cell_evaluation`.
- `train_checkpoint`: train and write the checkpoint directory with one kind of metadata (`checkpoint_meta`).
- `eval_seed`: the validation evaluation seed of a cell trained with seed s is `EVAL_SEED_OFFSET + s`, so
  evaluation episodes never reuse the training seed's streams (`scots_core.suites`: the two protocols).
- `eval_record`: what `eval-ENV.json` holds — the success per task and overall, the episodes, and the settings
  that decide them (env, seed, step budget). How it was run (wall time, worker processes, device) is left
  out of it and written beside it (`eval-ENV.run.json`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scots_core.agents.checkpoint import load_trained, save_checkpoint
from scots_core.agents.common import GCAgent
from scots_core.agents.hd import PLANNING_FIELDS, HDConfig, with_planning
from scots_core.agents.registry import AnyAgentConfig
from scots_core.agents.trained import Trained, train
from scots_core.atomic import atomic_write_json
from scots_core.config import canonical_hash, config_hash
from scots_core.datasets import Dataset, load_npz
from scots_core.device import DeviceLike
from scots_core.evaluate import EpisodeResult, summarize, write_report
from scots_core.provenance import git_commit, machine, run_commit, sha256_file
from scots_core.resume import Resume
from scots_core.suites import PROTOCOLS, SUITES, VALIDATION, Protocol, Suite, record_name

EVAL_SEED_OFFSET = VALIDATION.eval_seed_offset  # the validation protocol's (`scots_core.suites`)
# the fields of an evaluation summary that describe how it was run, not what it measured
RUN_FIELDS = ("workers", "batch", "device", "seconds", "episodes_per_s", "checkpoint")


def eval_seed(train_seed: int) -> int:
    """The validation evaluation seed of the cell trained with `train_seed` (`scots evaluate`'s default; the
    test protocol's is `suites.TEST.eval_seed`)."""
    return EVAL_SEED_OFFSET + int(train_seed)


def step_budget(agent: str, dataset: str | Path | None) -> int:
    """The evaluation step budget of a cell: OGBench's 1000 for the GCRL agents, the SCoTS code's for HD
    (`hyperparams.hd_step_budget`: 2000 on giant mazes and antmaze large and explore) on its training data."""
    from scots_core.hyperparams import dataset_kind, hd_step_budget

    if agent != "hd":
        return 1000
    return hd_step_budget(dataset_kind(str(dataset)) if dataset is not None else None)


AGENT_ORDER = ("gciql", "gcbc", "hiql", "crl", "qrl", "hd")  # a seed's cells run in this order (HD last)
DATA_VARIANTS = ("original", "scots", "scots-norefine")  # SCoTS data without refinement: the paper's ablation


@dataclass(frozen=True)
class CellEvaluation:
    """One evaluation of a cell: its goal suite, evaluation seed, episodes per task (held-out: one per pair),
    step budget, held-out pairs and suite seed, and the file its record is written to in the cell's folder."""

    protocol: str
    suite: str
    seed: int
    episodes: int
    max_steps: int
    pairs: int
    suite_seed: int
    record: str  # "" when the dataset (and so the env) is not known


@dataclass(frozen=True)
class Cell:
    """One cell of a table: `agent` trained with `seed` on `dataset`'s `data` variant (SCoTS data: the
    augmentation made with `augment_seed`), then evaluated as each of `evaluations` says. HD is driven by the
    controller trained on the original data with the same seed (`controller`, itself a cell); None for a GCRL
    agent or an HD that trains its own."""

    dataset: str
    data: str
    agent: str
    seed: int
    augment_seed: int | None
    evaluations: tuple[CellEvaluation, ...]
    controller: Cell | None = None

    @property
    def env(self) -> str:
        from scots_core.envs import parse_dataset_name

        return parse_dataset_name(self.dataset).env_id

    @property
    def folder(self) -> str:
        """The cell's folder under its dataset's: DATA/AGENT-sSEED."""
        return f"{self.data}/{self.agent}-s{self.seed}"


def cell_evaluation(
    agent: str,
    dataset: str | Path | None,
    train_seed: int,
    protocol: Protocol = VALIDATION,
    suite: Suite = "ogbench",
    episodes: int | None = None,
    max_steps: int | None = None,
) -> CellEvaluation:
    """How a cell of `agent` trained with `train_seed` on `dataset` is evaluated under `protocol` on `suite`:
    the protocol's seed, episodes (`episodes` may change them under validation only), held-out pairs and suite
    seed, and the cell's step budget (`step_budget`, unless `max_steps`). ValueError names a bad field."""
    if suite not in SUITES:
        raise ValueError(f"suite '{suite}': not one of {', '.join(SUITES)}")
    if episodes is not None and protocol.name != VALIDATION.name and episodes != protocol.episodes:
        raise ValueError(f"episodes: the {protocol.name} protocol evaluates {protocol.episodes} episodes per task")
    from scots_core.hyperparams import dataset_kind

    kind = dataset_kind(str(dataset)) if dataset is not None else None
    return CellEvaluation(
        protocol=protocol.name,
        suite=suite,
        seed=protocol.eval_seed(train_seed),
        episodes=int(episodes if episodes is not None else protocol.episodes),
        max_steps=int(max_steps if max_steps is not None else step_budget(agent, dataset)),
        pairs=protocol.pairs,
        suite_seed=protocol.suite_seed,
        record=record_name(kind.env_id, protocol, suite) if kind is not None else "",
    )


def default_suites(protocol: Protocol) -> tuple[Suite, ...]:
    """The suites a table evaluates on by default: OGBench's tasks under validation, both suites under test."""
    return ("ogbench",) if protocol.name == VALIDATION.name else tuple(SUITES)


def plan_cells(
    datasets: Sequence[str],
    agents: Sequence[str],
    data: Sequence[str] = ("original", "scots"),
    seeds: Sequence[int] = (0, 1, 2),
    protocol: Protocol | str = VALIDATION,
    suites: Sequence[str] | None = None,
    episodes: int | None = None,
    max_steps: int | None = None,
    hd_max_steps: int | None = None,
    hd_controller: str = "original",
    augment_per_seed: bool = False,
) -> list[Cell]:
    """The cells of a table over `datasets` (OGBench names) x `data` variants x `agents` x `seeds`, in the order
    they run (per dataset, per seed, per variant, `AGENT_ORDER`). Each cell's evaluations are `cell_evaluation`'s
    on each of `suites` (default `default_suites`); `max_steps` replaces the GCRL agents' step budget and
    `hd_max_steps` HD's (default `step_budget`'s). HD's controller (`hd_controller`): "original" = the
    dataset's SCoTS controller (`hyperparams.hd_controller`: CRL on antmaze stitch, GCIQL elsewhere), an agent
    name = that agent, both trained on the original data with the cell's seed; "own" = none. SCoTS cells of seed
    s train on the augmentation made with seed s under `augment_per_seed`, else on seed 0's. A ValueError names
    the bad field."""
    from scots_core.envs import parse_dataset_name
    from scots_core.hyperparams import hd_controller as dataset_controller

    if isinstance(protocol, str):
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol '{protocol}': not one of {', '.join(sorted(PROTOCOLS))}")
        protocol = PROTOCOLS[protocol]
    for field, values, known in (("agents", agents, AGENT_ORDER), ("data", data, DATA_VARIANTS)):
        bad = [v for v in values if v not in known]
        if bad or not values:
            raise ValueError(f"{field}: {bad or 'empty'}; known: {', '.join(known)}")
    if not seeds:
        raise ValueError("seeds: empty")
    chosen = tuple(suites) if suites is not None else default_suites(protocol)
    bad_suites = [s for s in chosen if s not in SUITES]
    if bad_suites or not chosen:
        raise ValueError(f"suites: {bad_suites or 'empty'}; known: {', '.join(SUITES)}")
    ordered_suites = tuple(s for s in SUITES if s in chosen)
    if hd_controller not in ("original", "own", *AGENT_ORDER[:-1]):
        raise ValueError(f"hd_controller '{hd_controller}': original, own or a GCRL agent")

    def evaluations(agent: str, dataset: str, seed: int) -> tuple[CellEvaluation, ...]:
        budget = hd_max_steps if agent == "hd" else max_steps
        name = f"{dataset}.npz"
        return tuple(cell_evaluation(agent, name, seed, protocol, s, episodes, budget) for s in ordered_suites)

    cells: list[Cell] = []
    for dataset in datasets:
        kind = parse_dataset_name(dataset)  # UnknownNameError names it
        ctrl_agent = {"original": dataset_controller(kind), "own": None}.get(hd_controller, hd_controller)
        for seed in seeds:
            aug_seed = int(seed) if augment_per_seed else 0
            for variant in data:
                for agent in (a for a in AGENT_ORDER if a in agents):
                    controller = None
                    if agent == "hd" and ctrl_agent is not None:
                        ev = evaluations(ctrl_agent, dataset, seed)
                        controller = Cell(dataset, "original", ctrl_agent, int(seed), None, ev)
                    cells.append(
                        Cell(
                            dataset,
                            variant,
                            agent,
                            int(seed),
                            None if variant == "original" else aug_seed,
                            evaluations(agent, dataset, seed),
                            controller,
                        )
                    )
    return cells


# HD's re-planning: a cell whose profile changed only in how HD plans is evaluated again with its weights


def without_threads(config: Any) -> Any:
    """A resolved config without its `threads` fields (how many cores trained it does not change the cell)."""
    if isinstance(config, dict):
        return {k: without_threads(v) for k, v in config.items() if k != "threads"}
    return config


def same_cell(cfg: Any, saved: Any) -> tuple[Any, bool]:
    """A saved cell's config validated as `cfg`'s model (so a field added since, whose default is the old
    behaviour, does not make it another cell; raises ValidationError when it cannot be read), and whether it is
    `cfg` with the thread counts aside."""
    saved_cfg = type(cfg).model_validate(saved)
    return saved_cfg, without_threads(saved_cfg.model_dump(mode="json")) == without_threads(cfg.model_dump(mode="json"))


def planning_change(cfg: Any, saved_cfg: Any) -> dict[str, Any] | None:
    """The planning settings (`hd.PLANNING_FIELDS`) in which `cfg` differs from an HD cell's `saved_cfg`, when
    that is all they differ in (thread counts aside): what it learnt is the same, only how it plans changed,
    so its weights can be evaluated again. None for any other difference, or when they do not differ."""
    if not isinstance(cfg, HDConfig) or not isinstance(saved_cfg, HDConfig):
        return None
    ours, theirs = (without_threads(c.model_dump(mode="json")) for c in (cfg, saved_cfg))
    changed = {k: ours[k] for k in PLANNING_FIELDS if ours[k] != theirs[k]}
    rest_same = {k: v for k, v in ours.items() if k not in PLANNING_FIELDS} == {
        k: v for k, v in theirs.items() if k not in PLANNING_FIELDS
    }
    return changed if changed and rest_same else None


def replan_cell(
    ck: Path,
    env: str,
    saved: dict[str, Any],
    saved_cfg: HDConfig,
    changed: dict[str, Any],
    log: Callable[[str], None] = print,
) -> None:
    """Make the HD cell `ck` the cell of the planning settings `changed` (`planning_change`): its evaluation
    records made with the old settings move to `ck/replanned/<old settings>/`, and its config.json gets the new
    settings (and a `replanned` entry: from what, to what, when, by which commit), so the cell is evaluated
    again with its own weights, nothing retrained or lost. A cell without weights (imported from an export)
    has nothing to plan with: its config.json moves there too, and the cell is trained anew."""
    before = {k: v for k, v in saved_cfg.model_dump(mode="json").items() if k in changed}
    tag = ",".join(f"{k}={v}" for k, v in sorted(before.items()))
    dest = ck / "replanned" / tag
    weights = (ck / "agent.pt").exists()
    old = sorted(ck.glob(f"eval-{env}*")) + ([] if weights else [ck / "config.json"])
    n = 1
    while any((dest / f.name).exists() for f in old):  # planned this way before: keep those records too
        n += 1
        dest = ck / "replanned" / f"{tag}~{n}"
    if old:  # moved first: stopped midway, the cell is still the old one, and a rerun finishes the move
        dest.mkdir(parents=True, exist_ok=True)
        for f in old:
            f.replace(dest / f.name)
    if not weights:
        log(f"{ck}: planning {tag} changed, and it holds no weights (imported): trained anew; old records in {dest}")
        return
    history = [
        *saved.get("replanned", []),
        {
            "from": before,
            "to": changed,
            "date": time.strftime("%Y-%m-%d"),
            "commit": git_commit(),
            "records": str(dest.relative_to(ck)) if dest.is_dir() else None,
        },
    ]
    cfg = with_planning(saved_cfg, changed).model_dump(mode="json")
    atomic_write_json(ck / "config.json", {**saved, "config": cfg, "replanned": history}, indent=2, sort_keys=True)
    log(
        f"{ck}: planning {tag} -> "
        + ",".join(f"{k}={v}" for k, v in sorted(changed.items()))
        + (f" (its weights evaluated again; the old records in {dest})" if dest.is_dir() else "")
    )


def checkpoint_step_budget(checkpoint: Path) -> int:
    """`step_budget` of a checkpoint directory, from its config.json (the agent and its first dataset)."""
    saved = json.loads((Path(checkpoint) / "config.json").read_text())
    datasets = saved.get("datasets") or [None]
    return step_budget(str(saved.get("agent")), datasets[0])


def checkpoint_meta(
    cfg: AnyAgentConfig, datasets: Sequence[Path], seed: int, trained: Trained, controller: Path | None = None
) -> dict[str, Any]:
    """What a checkpoint's config.json records beside the resolved config: the dataset file names (not their
    location) and the sha256 of each (a dataset regenerated on another machine can differ in its bytes), the
    augmentation that wrote each (when one did: `augmentation_of`), the seed, the config hash, the training
    time, the commit of the code that trained it (`provenance.run_commit`), the CPU it ran on
    (`provenance.machine`) and, for HD driven by a trained controller, that controller's agent, config hash
    and seed."""
    meta: dict[str, Any] = {
        "datasets": [Path(p).name for p in datasets],
        "dataset_sha256": [sha256_file(Path(p)) for p in datasets],
        "seed": int(seed),
        "config_hash": config_hash(cfg),
        "train_seconds": trained.seconds,
        "commit": run_commit(),
        "machine": machine(),
    }
    augmentations = [augmentation_of(Path(p)) for p in datasets]
    if any(a is not None for a in augmentations):
        meta["augmentation"] = augmentations
    if controller is not None:
        saved = json.loads((Path(controller) / "config.json").read_text())
        meta["controller"] = {k: saved.get(k) for k in ("agent", "config_hash", "seed")}
    return meta


def augmentation_of(dataset: Path) -> dict[str, Any] | None:
    """What the augmentation that wrote `dataset` was (its folder's manifest.json lists the file): its config
    hash, that hash with the augmentation's seed and thread count left out (the recipe: the per-seed
    augmentations of one spec share it), and the sha256 of the data it augmented; None for data no augmentation
    wrote."""
    manifest = Path(dataset).parent / "manifest.json"
    if not manifest.is_file():
        return None
    try:
        saved = json.loads(manifest.read_text())
    except json.JSONDecodeError:
        return None
    if saved.get("kind") != "augment" or Path(dataset).name not in saved.get("files", {}):
        return None
    recipe = {k: v for k, v in saved.get("spec", {}).items() if k not in ("seed", "threads")}
    return {
        "config_hash": saved.get("config_hash"),
        "recipe_hash": canonical_hash(recipe),
        "input_sha256": saved.get("input", {}).get("sha256"),
    }


def train_checkpoint(
    cfg: AnyAgentConfig,
    datasets: Sequence[Path],
    seed: int,
    out: Path,
    controller: Path | None = None,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    device: DeviceLike = None,
    loaded: Sequence[Dataset] | None = None,
    resume: Resume | None = None,
    snapshot_steps: Sequence[int] = (),
) -> Trained:
    """Train `cfg` on the concatenated `datasets` (npz paths; `loaded`: the same files already read) with `seed`
    (HD: driven by the GCRL checkpoint directory `controller`, else its own controller) and write the
    checkpoint directory `out`.

    `resume` (`scots_core.resume`) keeps the training's state while it runs and is cleared once `out` is
    written. At each of `snapshot_steps` (GCRL agents) the agent as it stands is written as the checkpoint
    directory `out/step-N`, with `steps` = N in its config: the checkpoint a training of N steps writes."""
    run_commit()  # taken before training, not after it
    ctrl = None
    if controller is not None:
        ctrl = load_trained(controller, device).agent
        if ctrl is None:
            raise ValueError(f"{controller} is an HD checkpoint, not a GCRL agent to drive HD")
    data = list(loaded) if loaded is not None else [load_npz(p) for p in datasets]
    dims = (data[0].obs_dim, data[0].act_dim)
    t0 = time.perf_counter()

    def snapshot(step: int, agent: GCAgent, rows: list[tuple[int, dict[str, float]]]) -> None:
        snap_cfg = cfg.model_copy(update={"steps": step})
        snap = Trained(snap_cfg, dims, agent=agent, history=rows)
        snap.seconds = time.perf_counter() - t0
        save_checkpoint(snapshot_dir(out, step), snap, checkpoint_meta(snap_cfg, datasets, seed, snap, controller))

    trained = train(cfg, data, seed, on_log, ctrl, device, resume, snapshot_steps, snapshot)
    save_checkpoint(out, trained, checkpoint_meta(trained.cfg, datasets, seed, trained, controller))
    if resume is not None:
        resume.clear()
    return trained


def snapshot_dir(out: Path, step: int) -> Path:
    """Where `train_checkpoint` writes the snapshot of step `step` of the training that writes `out`."""
    return Path(out) / f"step-{int(step)}"


def eval_record(
    results: Sequence[EpisodeResult],
    env: str,
    seed: int,
    max_steps: int,
    suite: dict[str, Any] | None = None,
    fingerprint: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary `eval-ENV.json` holds (see the module docstring), from episodes in any order; the same keys,
    in the same order, as `evaluate_checkpoint`'s summary without its `RUN_FIELDS` (`suite` and `fingerprint`:
    the evaluation's `evaluate.evaluation_plan` records; a record made without them has neither)."""
    record = {**summarize(results), "env": env, "seed": int(seed), "max_steps": int(max_steps)}
    if suite is None or fingerprint is None:
        return record
    return {**record, "suite": suite, "fingerprint": fingerprint}


def write_eval(
    summary: dict[str, Any],
    results: Sequence[EpisodeResult],
    json_path: Path,
    png_path: Path,
    title: str,
) -> None:
    """eval-ENV.json (the summary without its `RUN_FIELDS`: the cell's record), eval-ENV.png and, when the
    summary says how it was run, those fields in eval-ENV.run.json beside them."""
    record = {k: v for k, v in summary.items() if k not in RUN_FIELDS}
    write_report(record, sorted(results, key=lambda r: (r.task_id, r.index)), json_path, png_path, title, record["env"])
    run = {k: summary[k] for k in RUN_FIELDS if k in summary}
    if run:
        atomic_write_json(json_path.with_name(f"{json_path.stem}.run.json"), run, indent=2)
