# reclothe: every target installs what it needs first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
SEQ    ?= yoga
ARGS   ?=

.PHONY: setup test lint augment bench cluster clean help

help:
	@echo "make setup              create .venv and install reclothe (skipped when nothing changed)"
	@echo "make augment SEQ=yoga   run the pipeline on sequences/SEQ.yaml (results in out/SEQ/)"
	@echo "make test               import contracts + the test suite"
	@echo "make bench              speed benchmarks -> bench/results.json"
	@echo "make cluster            a local dask scheduler (127.0.0.1:8786) and two workers"

setup: $(STAMP)

# torch first and pinned: later stages need it, and a plain requirement would pull a CUDA build
# mediapipe without its requirements: see the note in pyproject.toml
$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps mediapipe==0.10.14
	touch $(STAMP)

lint: setup
	$(VENV)/bin/lint-imports

test: lint
	$(PY) -m pytest $(ARGS)

augment: setup
	$(VENV)/bin/reclothe augment $(SEQ) $(ARGS)

bench: setup
	$(PY) -m bench.run $(ARGS)

cluster: setup
	$(PY) -m flows.cluster --port 8786 --workers 2

clean:
	rm -rf $(VENV) .pytest_cache
