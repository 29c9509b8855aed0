# EyeLS — two commands on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export NO_ALBUMENTATIONS_UPDATE := 1
export MPLBACKEND := Agg

.PHONY: demo test bench install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

## demo: closed-loop run on shipped defaults (table, plots, episode GIF in outputs/demo)
demo: $(STAMP)
	$(BIN)/python -m eyels.closed_loop experiment=demo

## test: the whole test suite (fast; a few minutes on 2 cores)
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 tests

## bench: slow benchmarks → BENCHMARKS.md
bench: $(STAMP)
	$(BIN)/python -m eyels.studies.bench --out BENCHMARKS.md

clean:
	rm -rf outputs multirun .pytest_cache
