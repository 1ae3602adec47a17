# Two entry points: `make demo` and `make test`. Both create .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: venv test lint demo bench clean

$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -r requirements.lock
	$(BIN)/pip install -q --no-deps -e .
	touch $(STAMP)

venv: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# the suite in 2 worker processes, one test file per worker at a time (module fixtures stay per file)
TEST_WORKERS ?= 2

test: $(STAMP) lint
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

demo: $(STAMP)
	$(BIN)/python -m service.local.demo $(if $(KEEP),--keep)

bench: $(STAMP)
	$(BIN)/python bench/bench_generate.py

clean:
	rm -rf $(VENV) demo-out .pytest_cache .ruff_cache .mypy_cache
