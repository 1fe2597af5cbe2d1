# SkyShield: every target creates the virtual environment on first use.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-long lint typecheck bench install clean

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# The CPU build of torch, pinned here (pyproject keeps a range for other users).
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/skyshield reproduce --preset demo --out runs/demo --workers 2

# The checks CI enforces: formatting, lint, types (mypy on src/), then the suite (which
# includes tests/test_architecture.py, the layering and import-cycle check).
test: $(STAMP) lint typecheck
	$(PY) -m pytest -q -m "not slow"

test-long: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff format --check src tests benchmarks examples
	$(VENV)/bin/ruff check src tests benchmarks examples

typecheck: $(STAMP)
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[bench]'
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/train_throughput.py
	$(PY) benchmarks/ensemble_throughput.py
	$(PY) benchmarks/population_bound.py
	$(PY) benchmarks/meta_latency.py
	$(PY) benchmarks/onnx_latency.py

clean:
	rm -rf $(VENV) runs .pytest_cache
