"""`scots expert train|evaluate ant`: the locally trained SAC expert that antmaze data is collected with."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from scots_core.atomic import atomic_write_json
from scots_core.cli import _fail, app, console, stage_bars

expert_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Train and evaluate the ant expert")
app.add_typer(expert_app, name="expert")

ROBOTS = ("ant",)


def _robot(robot: str) -> None:
    if robot not in ROBOTS:
        _fail(f"unknown robot '{robot}': expected one of {', '.join(ROBOTS)}")


@expert_app.command("train")
def train(
    robot: Annotated[str, typer.Argument(help="ant")],
    out: Annotated[Path, typer.Option("--out", help="Output directory (re-run to resume from its checkpoint)")],
    steps: Annotated[int, typer.Option(help="Env steps (OGBench: 400000)")] = 400_000,
    seed: Annotated[int, typer.Option(help="Seed of SAC and of the direction draws")] = 0,
    threads: Annotated[int, typer.Option(help="torch threads")] = 1,
    checkpoint_every: Annotated[int, typer.Option(help="Env steps between checkpoints")] = 20_000,
    learning_starts: Annotated[int, typer.Option(help="Random-action warm-up steps (OGBench: 10000)")] = 10_000,
) -> None:
    """SAC on OGBench's ant xy-direction task; writes DIR/ant_expert.npz and DIR/learning_curve.{json,png}."""
    from scots_core.expert import ExpertTrainConfig, train_expert

    _robot(robot)
    if steps < 1 or threads < 1 or checkpoint_every < 1 or learning_starts < 0:
        _fail("--steps, --threads and --checkpoint-every must be >= 1, --learning-starts >= 0")
    cfg = ExpertTrainConfig(
        steps=steps, seed=seed, checkpoint_every=checkpoint_every, learning_starts=min(learning_starts, steps)
    )
    with stage_bars() as progress:

        def report(step: int, total: int, point: dict[str, float]) -> None:
            progress("sac", step, total)
            if point:
                console.log(
                    f"step {step}: return {point['return']:.1f}, speed {point['speed']:.3f} m/step, "
                    f"falls {point['fall_rate']:.2f}"
                )

        path = train_expert(cfg, out, threads=threads, progress=report)
    console.print(f"wrote {path}, {out / 'learning_curve.png'}")


@expert_app.command("evaluate")
def evaluate(
    robot: Annotated[str, typer.Argument(help="ant")],
    checkpoint: Annotated[Path, typer.Argument(help="An expert npz (e.g. DIR/ant_expert.npz)")],
    mazes: Annotated[
        str, typer.Option(help="Comma-separated: medium,large,giant (empty: none)")
    ] = "medium,large,giant",
    episodes: Annotated[int, typer.Option(help="Episodes per task for the oracle success")] = 4,
    directions: Annotated[int, typer.Option(help="Fixed directions for the speed test")] = 8,
    noise: Annotated[float, typer.Option(help="Action noise std (OGBench's collection: 0.2)")] = 0.2,
    max_steps: Annotated[int, typer.Option(help="Step budget per oracle episode")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of resets and noise")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the figures here as JSON")] = None,
) -> None:
    """Speed along a fixed direction, fall rate, and BFS-oracle success on OGBench's antmaze tasks."""
    from scots_core.errors import ExpertError
    from scots_core.evaluate import oracle_success
    from scots_core.expert import direction_speed, load_expert

    _robot(robot)
    names = [m for m in mazes.split(",") if m]
    for m in names:
        if m not in ("medium", "large", "giant"):
            _fail(f"--mazes: unknown maze '{m}' (medium, large, giant)")
    if episodes < 1 or directions < 1 or max_steps < 1:
        _fail("--episodes, --directions and --max-steps must be >= 1")
    try:
        expert = load_expert(checkpoint)
    except ExpertError as exc:
        _fail(str(exc))
    figures: dict[str, object] = {
        "checkpoint": str(checkpoint),
        "noise": noise,
        "episodes_per_task": episodes,
        "directions": directions,
        "max_steps": max_steps,
        "steps_trained": expert.meta.get("steps"),
    }
    figures.update(direction_speed(expert, directions=directions, seed=seed))
    console.print({k: v for k, v in figures.items() if k.startswith("expert/")})
    with stage_bars() as progress:
        for m in names:
            res = oracle_success(
                expert,
                f"antmaze-{m}-v0",
                episodes_per_task=episodes,
                max_steps=max_steps,
                noise=noise,
                seed=seed,
                progress=lambda d, t, _m=m: progress(f"oracle {_m}", d, t),
            )
            figures.update({f"{m}/{k}": v for k, v in res.items()})
    print(json.dumps(figures, indent=2))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(json_out, figures, indent=2)
