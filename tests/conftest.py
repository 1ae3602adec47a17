"""Shared fixtures. Envs are built once per session: each construction leaks an fd and a temp xml."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# the suite's byte-for-byte comparisons are CPU contracts; SCOTS_DEVICE=auto (or cuda) runs it on a GPU instead
os.environ.setdefault("SCOTS_DEVICE", "cpu")

import pytest

from scots_core.envs import MazeEnv, make_env
from scots_core.generate import default_generate_config, generate_episodes

# the files that take longest (`make test` prints the slowest tests), collected first: `--dist loadfile` hands
# files to the two workers in collection order, so the long ones start at once and the short ones fill in after
LONG_FILES = (
    "test_service_pipeline.py",
    "test_service_rerun.py",
    "test_service_two_servers.py",
    "test_e2e_client.py",
    "test_resume.py",
    "test_service_dispatch.py",
    "test_antmaze_augment.py",
    "test_cluster_topology.py",
    "test_diffusion.py",
    "test_dashboard.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: k for k, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable: file order kept otherwise


@pytest.fixture(scope="session")
def medium_env() -> MazeEnv:
    env = make_env("pointmaze-medium-v0", max_episode_steps=201)
    yield env
    env.close()


@pytest.fixture(scope="session")
def ant_env() -> MazeEnv:
    env = make_env("antmaze-medium-v0", max_episode_steps=120)
    yield env
    env.close()


@pytest.fixture(scope="session")
def stitch_small(medium_env):
    """12 episodes of pointmaze-medium-stitch (OGBench protocol), generated once."""
    cfg = default_generate_config("pointmaze-medium-stitch-v0", episodes=12, seed=3)
    return cfg, generate_episodes(cfg, "train", 0, 12, env=medium_env)


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray for the whole session (ray.init costs ~2.5 s): 2 CPUs, tasks ask for 0.5."""
    import ray

    from workers.ray_tasks import ensure_ray

    ensure_ray(None, num_cpus=2)
    yield
    ray.shutdown()


@pytest.fixture(scope="session")
def postgres_cluster():
    """A throwaway PostgreSQL cluster (Debian's `postgresql` binaries) for the whole session; skipped when the
    binaries are not installed."""
    from service.local.postgres import pg_bin_dir, start_local_postgres

    if pg_bin_dir() is None:
        pytest.skip("PostgreSQL not installed (initdb/pg_ctl not on PATH nor in /usr/lib/postgresql/*/bin)")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        pytest.skip("psycopg not installed (pip install 'psycopg[binary]')")
    pg = start_local_postgres()
    yield pg
    pg.stop()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_backend(request):
    """Run the test on SQLite (the default) and on a fresh PostgreSQL database: `service_helpers.settings_for`
    points the service at it."""
    import service_helpers

    if request.param == "sqlite":
        yield "sqlite"
        return
    url = request.getfixturevalue("postgres_cluster").create_database()
    service_helpers.DATABASE_URL = url
    try:
        yield url
    finally:
        service_helpers.DATABASE_URL = None
