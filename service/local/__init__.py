"""The local development harness: a throwaway PostgreSQL, a local `scots serve`, and `make demo`."""
