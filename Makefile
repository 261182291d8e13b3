# morfeo_calib — two commands on a fresh machine: `make run` and `make test`.
# Both create .venv when missing and install the project (and, for tests, the
# test-only extras) into it.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= data/configs/mini.yaml
STORE  ?= store
PYTEST_ARGS ?=
TEST_WORKERS ?= 2

.PHONY: run test test-heavy bench bench-night schemas lint typecheck clean venv venv-specula test-specula bench-specula

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,plot,peer,fits,slurm]'
	touch $(STAMP)

venv: $(STAMP)

## The main job on the default configuration: build every product into ./store and
## end with the closed-loop validation (as the stages land).
run: $(STAMP)
	$(BIN)/morfeo-calib run --config $(CONFIG) --store $(STORE)

## The test suite (default markers: everything but full-scale runs), on TEST_WORKERS
## pytest-xdist processes (a test file stays on one worker: its fixtures are built once).
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not fullscale and not heavy" -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

## The heavy sweeps on mini (gate over seeds and elevations, node tolerance): ~30 min.
test-heavy: $(STAMP)
	$(BIN)/python -m pytest -q -m heavy $(PYTEST_ARGS)

## Benchmarks: JSON figures under bench/results/.
bench: $(STAMP)
	$(BIN)/python -m bench.run

## A night of HO nodes on N dask workers (bench/results/night.json; docs/cluster.md).
bench-night: $(STAMP)
	$(BIN)/python -m bench.run night

## Regenerate the JSON Schemas from the models (a test checks they are current).
schemas: $(STAMP)
	$(BIN)/morfeo-calib config schema --out schemas

## Static types of the package (mypy, config in pyproject.toml [tool.mypy]).
typecheck: $(STAMP)
	$(BIN)/python -m mypy

## SPECULA (test-only peer) pins an older SynIM than the peer extra: it gets its own
## environment, with this project installed without the peer extra (docs/specula.md).
SPECULA_VENV  := .venv-specula
SPECULA_STAMP := $(SPECULA_VENV)/.installed

$(SPECULA_STAMP): pyproject.toml
	test -x $(SPECULA_VENV)/bin/python || $(PYTHON) -m venv $(SPECULA_VENV)
	$(SPECULA_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(SPECULA_VENV)/bin/python -m pip install --quiet 'specula==1.1.0'
	$(SPECULA_VENV)/bin/python -m pip install --quiet -e '.[test,fits]'
	touch $(SPECULA_STAMP)

venv-specula: $(SPECULA_STAMP)

## The SPECULA round-trip tests (they skip in .venv, where specula is not installed).
test-specula: $(SPECULA_STAMP)
	$(SPECULA_VENV)/bin/python -m pytest -q -m peer tests/peer/test_specula_export.py tests/peer/test_specula_slopes.py $(PYTEST_ARGS)

## The external closed loop in SPECULA (bench/results/specula.json).
bench-specula: $(SPECULA_STAMP)
	$(SPECULA_VENV)/bin/python -m bench.run specula

lint: $(STAMP)
	$(BIN)/ruff check morfeo_calib cli tests bench
	$(BIN)/ruff format --check morfeo_calib cli tests bench

clean:
	rm -rf $(VENV) $(SPECULA_VENV) $(STORE) .pytest_cache build *.egg-info
