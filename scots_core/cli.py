"""`scots`: the local, server-less command line (generate, metrics, augment, train, evaluate)."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, NoReturn

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table

from scots_core.atomic import atomic_write_json
from scots_core.datasets import load_npz
from scots_core.envs import make_env, parse_env_id
from scots_core.errors import DatasetError, ExpertError, UnknownNameError
from scots_core.generate import default_generate_config, generate_dataset
from scots_core.metrics import MetricsConfig, dataset_metrics
from scots_core.plots import plot_trajectories
from scots_core.profiles import PROFILES

if TYPE_CHECKING:
    import torch

app = typer.Typer(add_completion=False, no_args_is_help=True, help="SCoTS: state-covering trajectory stitching")
console = Console()
err_console = Console(stderr=True)


def _fail(message: str) -> NoReturn:
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code=2)


DeviceOption = Annotated[
    str | None,
    typer.Option(
        "--device",
        help="Torch device of training and sampling: auto | cpu | cuda (default: $SCOTS_DEVICE, else auto = "
        "cuda when available)",
    ),
]


def _resolve_device(name: str | None) -> torch.device:
    """`--device` as a torch device, or a clean CLI error (torch is imported only by the commands that use it)."""
    from scots_core.device import resolve_device

    try:
        return resolve_device(name)
    except ValueError as exc:
        _fail(str(exc))


@contextmanager
def stage_bars() -> Iterator[Callable[[str, int, int], None]]:
    """Rich progress bars, one per stage name, fed by a `progress(stage, done, total)` callback."""
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as bar:
        tasks: dict[str, TaskID] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done)

        yield progress


def metrics_table(results: dict[str, dict[str, float]], title: str = "dataset metrics") -> Table:
    """Metrics of one or more datasets, side by side (rows = metric keys)."""
    table = Table(title=title)
    table.add_column("metric")
    for name in results:
        table.add_column(name, justify="right")
    keys = list(dict.fromkeys(k for r in results.values() for k in r))
    for key in keys:
        cells = []
        for r in results.values():
            v = r.get(key)
            cells.append("-" if v is None else (f"{v:.0f}" if float(v).is_integer() else f"{v:.4g}"))
        table.add_row(key.removeprefix("data/"), *cells)
    return table


@app.command()
def generate(
    dataset: Annotated[str, typer.Argument(help="e.g. pointmaze-medium-stitch-v0 or PointMaze_Medium-v3-stitch")],
    out: Annotated[Path, typer.Option("--out", help="Output directory")],
    episodes: Annotated[int | None, typer.Option(help="Training episodes (default: OGBench's)")] = None,
    seed: Annotated[int, typer.Option(help="Root seed")] = 0,
    episode_length: Annotated[int | None, typer.Option(help="Rows per episode (default: OGBench's)")] = None,
    chunk: Annotated[int, typer.Option(help="Episodes per generation chunk")] = 1000,
    workers: Annotated[int, typer.Option(help="Worker processes (same bytes for any number)")] = 1,
    expert: Annotated[
        Path | None, typer.Option(help="antmaze: expert npz (default: the shipped one, scots_core/assets)")
    ] = None,
) -> None:
    """Generate DIR/<name>.npz and DIR/<name>-val.npz with OGBench's data-collection protocol."""
    try:
        cfg = default_generate_config(
            dataset, episodes=episodes, seed=seed, episode_length=episode_length, expert=expert and str(expert)
        )
    except (UnknownNameError, ExpertError) as exc:
        _fail(str(exc))
    except ValueError as exc:
        _fail(f"invalid option: {exc}")
    if chunk < 1 or workers < 1:
        _fail("--chunk and --workers must be >= 1")
    with stage_bars() as progress:
        train, val = generate_dataset(cfg, out, chunk_episodes=chunk, progress=progress, workers=workers)
    console.print(f"wrote {train} and {val}")
    console.print_json(cfg.model_dump_json())


@app.command()
def metrics(
    path: Annotated[list[Path], typer.Argument(help="One or more OGBench npz files (compared side by side)")],
    env: Annotated[str, typer.Option("--env", help="Env id (pointmaze-medium-v0) or dataset name")],
    json_out: Annotated[Path | None, typer.Option("--json", help="Write metrics JSON here")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write the trajectory PNG here")] = None,
    replay_samples: Annotated[int, typer.Option(help="Transitions to replay (0 = all)")] = 20000,
    plot_trajectories_n: Annotated[int, typer.Option("--plot-n", help="Trajectories drawn per dataset")] = 30,
) -> None:
    """Dataset quality metrics (replay error, coverage, horizon, task reachability) + a PNG plot."""
    try:
        maze_env = make_env(env)
    except UnknownNameError as exc:
        _fail(str(exc))
    try:
        datasets = {p.name.removesuffix(".npz"): load_npz(p) for p in path}
    except DatasetError as exc:
        _fail(str(exc))
    for name, ds in datasets.items():
        if ds.obs_dim != maze_env.obs_dim:
            _fail(f"{name}: observations have {ds.obs_dim} dims but {env} has {maze_env.obs_dim}")
    cfg = MetricsConfig(replay_samples=replay_samples)
    results = {name: dataset_metrics(ds, maze_env, cfg) for name, ds in datasets.items()}
    console.print(metrics_table(results, title=f"dataset metrics on {maze_env.env_id}"))
    json_out = json_out or path[0].with_suffix(".metrics.json")
    atomic_write_json(json_out, results, indent=2)
    plot = plot or path[0].with_suffix(".png")
    plot_trajectories(datasets, maze_env.geometry, plot, n=plot_trajectories_n)
    console.print(f"metrics: {json_out}\nplot: {plot}")
    maze_env.close()


@app.command()
def augment(
    dataset: Annotated[Path, typer.Argument(help="OGBench npz to augment (its name gives the env)")],
    out: Annotated[Path, typer.Option("--out", help="Output directory")],
    profile: Annotated[str, typer.Option(help=" | ".join(PROFILES))] = "cpu",
    seed: Annotated[int, typer.Option(help="Root seed of every stage")] = 0,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Override, e.g. stitch.beta=4 (repeatable)")] = None,
    env: Annotated[str | None, typer.Option(help="Env id, when the file name is not a dataset name")] = None,
    phi: Annotated[Path | None, typer.Option(help="Reuse this φ checkpoint")] = None,
    invdyn: Annotated[Path | None, typer.Option(help="Reuse this inverse-dynamics checkpoint")] = None,
    stitcher: Annotated[Path | None, typer.Option(help="Reuse this stitcher checkpoint")] = None,
    replay_samples: Annotated[int, typer.Option(help="Transitions replayed per dataset for metrics")] = 20000,
    device: DeviceOption = None,
) -> None:
    """SCoTS: train φ / inverse dynamics / stitcher, stitch, refine, label; write <name>-augmented.npz."""
    from scots_core.augment import augment as run_augment
    from scots_core.augment import check_checkpoints
    from scots_core.config import augment_spec, config_hash, parse_overrides

    try:
        spec = augment_spec(profile, seed, parse_overrides(set_ or []), dataset=dataset.name)  # type: ignore[arg-type]
        parse_env_id(env or dataset.name.removesuffix(".npz"))
    except (ValueError, UnknownNameError) as exc:
        _fail(str(exc))
    checkpoints = {k: v for k, v in {"phi": phi, "invdyn": invdyn, "stitcher": stitcher}.items() if v is not None}
    for key, path in checkpoints.items():
        if not path.is_file():
            _fail(f"--{key}: no such checkpoint: {path}")
    try:
        check_checkpoints(spec, checkpoints)
    except ValueError as exc:
        _fail(f"--stitcher: {exc}")
    dev = _resolve_device(device)
    console.print(f"profile {profile}, config hash {config_hash(spec)[:12]}, device {dev}")
    with stage_bars() as progress:
        try:
            result = run_augment(
                dataset,
                out,
                spec,
                env_name=env,
                checkpoints=checkpoints,
                progress=progress,
                metrics_cfg=MetricsConfig(replay_samples=replay_samples),
                device=dev,
            )
        except DatasetError as exc:
            _fail(str(exc))
    console.print(metrics_table(result.metrics, title=f"original vs SCoTS ({profile} profile)"))
    console.print({k: round(v, 1) for k, v in result.timings.items()})
    console.print(f"wrote {result.train_path}, {result.val_path}, {result.manifest_path}, {result.plot_path}")


@app.command()
def train(
    agent: Annotated[str, typer.Argument(help="gcbc | gciql | hiql | crl | qrl | hd")],
    dataset: Annotated[list[Path], typer.Option("--dataset", help="OGBench npz (repeat to concatenate)")],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint directory")],
    profile: Annotated[str, typer.Option(help=" | ".join(PROFILES))] = "cpu",
    seed: Annotated[int, typer.Option(help="Seed of the networks and the batches")] = 0,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Override, e.g. alpha=0.01 (repeatable)")] = None,
    controller: Annotated[
        Path | None, typer.Option(help="hd only: a trained GCIQL/CRL checkpoint dir as low-level controller")
    ] = None,
    device: DeviceOption = None,
    checkpoint_every: Annotated[
        float,
        typer.Option(
            help="Seconds between writes of the training's state to OUT/resume (at most 600; 0: none). A stopped "
            "training run again with the same command resumes there and ends with the same weights"
        ),
    ] = 300.0,
    snapshot_steps: Annotated[
        str | None,
        typer.Option(help="GCRL agents: also write the agent at these steps as OUT/step-N, e.g. 22000,100000"),
    ] = None,
) -> None:
    """Train an agent (or the HD planner) on one or more datasets; writes DIR/agent.pt + config.json."""
    from scots_core.agents import agent_config
    from scots_core.agents.checkpoint import load_trained
    from scots_core.config import config_hash, parse_overrides
    from scots_core.experiment import train_checkpoint
    from scots_core.resume import Resume, ResumeMismatch

    try:
        cfg = agent_config(agent, profile, dataset[0], parse_overrides(set_ or []))  # type: ignore[arg-type]
    except (ValueError, UnknownNameError) as exc:
        _fail(str(exc))
    if controller is not None and agent != "hd":
        _fail("--controller is only for the hd agent")
    try:
        snapshots = [int(x) for x in snapshot_steps.split(",")] if snapshot_steps else []
    except ValueError:
        _fail(f"--snapshot-steps: expected steps separated by commas, got {snapshot_steps!r}")
    if snapshots and agent == "hd":
        _fail("--snapshot-steps: snapshots are for GCRL agents, not hd")
    if bad := [s for s in snapshots if not 1 <= s <= getattr(cfg, "steps", 0)]:
        _fail(f"--snapshot-steps: {bad} lie outside 1..{getattr(cfg, 'steps', 0)} (the training's steps)")
    try:
        resume = Resume(out / "resume", every_s=checkpoint_every) if checkpoint_every else None
    except ValueError as exc:
        _fail(f"--checkpoint-every: {exc}")
    dev = _resolve_device(device)
    for p in dataset:
        if not p.is_file():
            _fail(f"--dataset: no such file: {p}")
    try:
        datasets = [load_npz(p) for p in dataset]
    except DatasetError as exc:
        _fail(str(exc))
    if len({(d.obs_dim, d.act_dim) for d in datasets}) > 1:
        _fail("--dataset: the datasets have different observation/action sizes")
    if controller is not None:
        try:
            if load_trained(controller, "cpu").agent is None:
                _fail("--controller must be a GCRL agent checkpoint, not hd")
        except FileNotFoundError as exc:
            _fail(f"--controller: {exc}")
    console.print(f"{agent}: profile {profile}, config hash {config_hash(cfg)[:12]}, device {dev}")
    with stage_bars() as progress:
        total = cfg.steps if hasattr(cfg, "steps") else 0

        def on_log(step: int, info: dict[str, float]) -> None:
            if total:
                progress(agent, step, total)

        try:
            trained = train_checkpoint(
                cfg, dataset, seed, out, controller, on_log, dev, datasets, resume, snapshot_steps=snapshots
            )
        except ResumeMismatch as exc:
            _fail(str(exc))
    if resume is not None and resume.resumed:
        console.print("resumed from step " + ", ".join(f"{s} ({stage})" for stage, s in resume.resumed.items()))
    last = trained.history[-1][1] if trained.history else {}
    console.print({k: round(v, 4) for k, v in last.items()})
    console.print(f"trained in {trained.seconds:.1f} s; wrote {out}/agent.pt")


@app.command()
def evaluate(
    checkpoint: Annotated[
        Path,
        typer.Argument(help="Checkpoint directory written by `scots train`, or `oracle` (BFS oracle; + expert on ant)"),
    ],
    env: Annotated[str, typer.Option("--env", help="Env id, e.g. pointmaze-medium-v0 or antmaze-large-v0")],
    episodes: Annotated[
        int | None, typer.Option(help="Episodes per task (default: 50, OGBench's; with --protocol, the protocol's)")
    ] = None,
    tasks: Annotated[str, typer.Option(help="Task ids: 1-5, 2, 1,3")] = "1-5",
    seed: Annotated[
        int | None,
        typer.Option(help="Seed of env resets and planner noise (default: 1000 + the checkpoint's training seed)"),
    ] = None,
    max_steps: Annotated[
        int | None,
        typer.Option(
            help="Step budget per episode (default: OGBench's 1000; HD: the SCoTS code's for its training data, "
            "2000 on giant mazes and antmaze large and explore, as the reproduction and the pipeline use)"
        ),
    ] = None,
    workers: Annotated[int, typer.Option(help="Parallel worker processes")] = 1,
    batch: Annotated[
        int | None,
        typer.Option(
            help="Episodes each worker steps in lockstep, one env each, with one batched policy forward per step "
            "(default: scots_core.evaluate.EVAL_BATCH; the results do not depend on it)"
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="hd only: a planning setting, e.g. plan_samples=8 (repeatable)"),
    ] = None,
    controller: Annotated[
        Path | None,
        typer.Option(
            help="hd only: follow the plans with this GCIQL/CRL checkpoint instead of the HD's own controller "
            "(pointer_step and goal_tol stay the HD's; --set them for another controller agent)"
        ),
    ] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write JSON here (default DIR/eval-ENV.json)")] = None,
    plot: Annotated[Path | None, typer.Option(help="Rollout PNG (default DIR/eval-ENV.png)")] = None,
    device: DeviceOption = None,
    suite: Annotated[
        str,
        typer.Option(
            help="ogbench: OGBench's tasks (--episodes each); heldout: --pairs start/goal pairs drawn with "
            "--suite-seed at the tasks' median distance or more, one episode each (default files "
            "DIR/eval-ENV-heldout-sS.json/.png)"
        ),
    ] = "ogbench",
    pairs: Annotated[int, typer.Option(help="heldout: start/goal pairs")] = 50,
    suite_seed: Annotated[
        int | None, typer.Option(help="heldout: the seed the pairs are drawn with (default: 0; the protocol's)")
    ] = None,
    protocol: Annotated[
        str | None,
        typer.Option(
            help="validation or test (scots_core.suites): evaluate as a table's cell is under that protocol, its "
            "seed, episodes and suite seed (scots_core.experiment.cell_evaluation), written to the cell's record "
            "(eval-ENV.json; test: eval-ENV-test.json, eval-ENV-test-heldout.json)"
        ),
    ] = None,
) -> None:
    """MuJoCo success rate on OGBench's evaluation tasks or a held-out goal suite; prints JSON (per task and
    overall, the suite, the protocol fingerprint) + a PNG."""
    from scots_core.agents.checkpoint import check_controller, check_planning
    from scots_core.config import parse_overrides
    from scots_core.envs import maze_geometry
    from scots_core.evaluate import EVAL_BATCH, ORACLE, evaluate_checkpoint, parse_tasks
    from scots_core.experiment import cell_evaluation, checkpoint_step_budget, eval_seed, write_eval
    from scots_core.suites import PROTOCOLS, SUITES, heldout_pairs, record_name

    try:
        task_ids = parse_tasks(tasks)
        maze_geometry(env)
        planning = parse_overrides(set_ or [])
    except (ValueError, UnknownNameError) as exc:
        _fail(str(exc))
    oracle = str(checkpoint) == ORACLE
    if not oracle and not (checkpoint / "agent.pt").is_file():
        _fail(f"{checkpoint} is not a checkpoint directory (no agent.pt)")
    if planning:
        if oracle:
            _fail("--set: the oracle has no planning settings")
        try:
            check_planning(checkpoint, planning)
        except ValueError as exc:
            _fail(f"--set: {exc}")
    if controller is not None:
        if oracle:
            _fail("--controller: the oracle has no controller to replace")
        try:
            check_controller(checkpoint, controller)
        except ValueError as exc:
            _fail(str(exc))
        if json_out is None and plot is None:
            # the HD's own eval-ENV.json is the cell's record: another controller's run goes beside it
            json_out = checkpoint / f"eval-{env}-controller-{controller.parent.name}-{controller.name}.json"
            plot = checkpoint / f"eval-{env}-controller-{controller.parent.name}-{controller.name}.png"
    if max_steps is None:
        max_steps = 1000 if oracle else checkpoint_step_budget(checkpoint)
    record = None
    if protocol is not None:
        if protocol not in PROTOCOLS:
            _fail(f"--protocol: '{protocol}' is not one of {', '.join(sorted(PROTOCOLS))}")
        if oracle or seed is not None or suite_seed is not None:
            _fail("--protocol sets the seeds: give neither --seed nor --suite-seed, and a checkpoint, not the oracle")
        saved = json.loads((checkpoint / "config.json").read_text())
        try:
            ev = cell_evaluation(
                str(saved.get("agent")), (saved.get("datasets") or [None])[0], int(saved.get("seed", 0)),
                PROTOCOLS[protocol], suite, episodes, max_steps,  # type: ignore[arg-type]
            )  # fmt: skip
        except ValueError as exc:
            _fail(f"--episodes: {exc}" if "episodes" in str(exc) else str(exc))
        seed, episodes, suite_seed = ev.seed, ev.episodes, ev.suite_seed
        record = record_name(env, PROTOCOLS[protocol], suite)  # type: ignore[arg-type]
    episodes = 50 if episodes is None else episodes
    suite_seed = 0 if suite_seed is None else suite_seed
    batch = EVAL_BATCH if batch is None else batch
    if episodes < 1 or max_steps < 1 or workers < 1 or pairs < 1 or batch < 1:
        _fail("--episodes, --max-steps, --workers, --batch and --pairs must be >= 1")
    if suite not in SUITES:
        _fail(f"--suite: '{suite}' is not one of {', '.join(SUITES)}")
    if suite == "heldout":
        try:
            heldout_pairs(maze_geometry(env), pairs, suite_seed)
        except ValueError as exc:
            _fail(f"--pairs: {exc}")
    if seed is None:  # the cell's evaluation seed, as the reproduction and the service's pipeline use it
        seed = 0 if oracle else eval_seed(json.loads((checkpoint / "config.json").read_text()).get("seed", 0))
    dev = _resolve_device(device)
    with stage_bars() as progress:
        summary, results = evaluate_checkpoint(
            checkpoint,
            env,
            episodes,
            task_ids,
            seed,
            max_steps,
            workers,
            progress=lambda d, t: progress("evaluate", d, t),
            device=dev,
            planning=planning or None,
            controller=controller,
            suite=suite,  # type: ignore[arg-type]
            pairs=pairs,
            suite_seed=suite_seed,
            batch=batch,
        )
    summary["checkpoint"] = str(checkpoint)
    base = Path(".") if oracle else checkpoint
    stem = f"eval-{env}" if suite == "ogbench" else f"eval-{env}-heldout-s{suite_seed}"
    if record is not None:  # the cell's record under --protocol
        stem = Path(record).stem
    json_out = json_out or base / f"{stem}.json"
    plot = plot or base / f"{stem}.png"
    write_eval(summary, results, json_out, plot, f"{checkpoint.name} on {env}")
    print(json.dumps(summary, indent=2))
    err_console.print(f"json: {json_out}\nplot: {plot}")


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    app()
