"""The database: engine and sessions, the ORM models, the repository of queries, Alembic migrations."""
