from __future__ import annotations

import json

from typer.testing import CliRunner

from scots_core.cli import app

runner = CliRunner()


def test_generate_then_metrics_through_the_cli(tmp_path):
    out = tmp_path / "data"
    res = runner.invoke(app, ["generate", "pointmaze-medium-stitch-v0", "--out", str(out), "--episodes", "4"])
    assert res.exit_code == 0, res.output
    train = out / "pointmaze-medium-stitch-v0.npz"
    assert train.exists() and (out / "pointmaze-medium-stitch-v0-val.npz").exists()
    res = runner.invoke(app, ["metrics", str(train), "--env", "pointmaze-medium-v0", "--replay-samples", "50"])
    assert res.exit_code == 0, res.output
    assert "horizon_start_end_median" in res.output
    metrics = json.loads(train.with_suffix(".metrics.json").read_text())
    assert metrics["pointmaze-medium-stitch-v0"]["data/trajectories"] == 4
    assert train.with_suffix(".png").stat().st_size > 10_000


def test_cli_errors_name_the_problem(tmp_path):
    res = runner.invoke(app, ["generate", "pointmaze-huge-stitch-v0", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "unknown dataset name 'pointmaze-huge-stitch-v0'" in res.output
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    res = runner.invoke(app, ["metrics", str(bad), "--env", "pointmaze-medium-v0"])
    assert res.exit_code == 2 and "bad.npz: file: not a readable npz archive" in res.output
    res = runner.invoke(app, ["metrics", str(bad), "--env", "cheetah-v0"])
    assert res.exit_code == 2 and "unknown environment 'cheetah-v0'" in res.output
    assert not list(tmp_path.glob("*.json"))  # nothing written on failure
