# sec-hpo: `make demo` and `make test` work on a fresh machine; both install into .venv first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install demo test test-fast lint bench clean

install: $(STAMP)

# torch first and pinned: any wider request pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: install
	$(VENV)/bin/sec-hpo demo

# lint first: it takes seconds, the suite about 19 minutes on 2 cores (README, Quick start)
# -n auto: one test process per core (pytest-xdist); --dist loadfile keeps a file's tests, and so
# its module fixtures (a reference sweep, a trained agent), in one process
test: install lint
	$(PY) -m pytest -q -n auto --dist loadfile --durations=20

# the unit tests: no training runs, worker pools, servers or browsers (about a minute on 2 cores)
test-fast: install lint
	$(PY) -m pytest -q -n auto --dist loadfile -m "not slow and not postgres and not dask"

lint: install
	$(VENV)/bin/ruff check .

bench: install
	$(PY) -m bench

clean:
	rm -rf $(VENV) .pytest_cache
