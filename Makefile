# Two entry points: `make demo` and `make test`.  Both create .venv when it is missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean-venv

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch is pinned and installed on its own first: an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/softarm demo $(DEMO_ARGS)

# The suite runs on TEST_WORKERS processes (one per core of the 2-core reference machine); each test
# module stays on one worker so its module-scoped fixtures are built once.  TEST_WORKERS=0 runs serially.
TEST_WORKERS ?= 2

test: $(STAMP)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MPLBACKEND=Agg $(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check sysid sensing cli tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean-venv:
	rm -rf $(VENV)
