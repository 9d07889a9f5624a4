# bayesense — two commands: `make demo` (set up + run the main job) and `make test` (set up + run the tests).
# The virtual environment is created on first use; torch is pinned to 2.13.0. On this project's
# machines pip finds the CPU build of it in a local wheel folder. Elsewhere, plain pip takes PyPI's
# build, which pulls several GB of CUDA libraries on Linux; for the CPU build, run
#   make demo TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"
PYTHON ?= python3
TORCH_PIP_ARGS ?=
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.bayesense-installed

.PHONY: demo test lint bench clean-venv

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0 $(TORCH_PIP_ARGS)
	$(PY) -m pip install --quiet -e ".[test,data]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/bayesense demo

test: $(STAMP)
	$(VENV)/bin/pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks

bench: $(STAMP)
	$(PY) benchmarks/bench_filters.py
	$(VENV)/bin/bayesense viscosity benchmark --out out/bench
	$(VENV)/bin/bayesense softrobot benchmark --out out/bench

clean-venv:
	rm -rf $(VENV)
