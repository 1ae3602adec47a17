from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.command import downgrade, upgrade
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect

from service.db.engine import make_engine
from service.db.migrate import alembic_config
from service.db.models import Base


def test_single_head():
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    assert len(script.get_heads()) == 1


def test_upgrade_from_empty_matches_the_models_and_downgrades(tmp_path):
    url = f"sqlite:///{tmp_path / 'm.db'}"
    cfg = alembic_config(url)
    upgrade(cfg, "head")
    engine = make_engine(url)
    with engine.connect() as conn:
        tables = set(inspect(conn).get_table_names())
        assert {"jobs", "chunks", "artifacts", "metrics", "params", "logs", "alembic_version"} <= tables
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
    engine.dispose()
    downgrade(cfg, "base")
    engine = make_engine(url)
    with engine.connect() as conn:
        assert set(inspect(conn).get_table_names()) <= {"alembic_version"}
    engine.dispose()
    upgrade(cfg, "head")  # and up again


def test_metric_summaries_are_backfilled_from_existing_metrics(tmp_path):
    """Upgrading a database that already holds metrics (0003 -> 0004) summarises them exactly as
    `repo.append_metrics` would have: last = the first value written at the highest step."""
    url = f"sqlite:///{tmp_path / 'm.db'}"
    cfg = alembic_config(url)
    upgrade(cfg, "0003")
    engine = make_engine(url)
    rows = [("a", 0, 1.0), ("a", 2, 5.0), ("a", 2, 7.0), ("a", 1, 9.0), ("b", 0, -1.0)]
    with engine.begin() as conn:
        conn.exec_driver_sql(
            "INSERT INTO jobs (id, kind, status, spec, config_hash, idempotency_key, message, cancel_requested,"
            " created_at) VALUES ('j1', 'augment', 'SUCCEEDED', '{}', 'h', 'k', '', 0, '2026-01-01 00:00:00')"
        )
        for key, step, value in rows:
            conn.exec_driver_sql(
                "INSERT INTO metrics (job_id, key, step, value) VALUES ('j1', ?, ?, ?)", (key, step, value)
            )
    engine.dispose()
    upgrade(cfg, "head")
    engine = make_engine(url)
    with engine.connect() as conn:
        got = conn.exec_driver_sql(
            "SELECT key, job_id, last_step, last_value, best, total, count FROM metric_summaries ORDER BY key"
        ).all()
    engine.dispose()
    assert [tuple(r) for r in got] == [("a", "j1", 2, 5.0, 9.0, 22.0, 4), ("b", "j1", 0, -1.0, -1.0, -1.0, 1)]
