# Quick start: `make demo` (train V-ADT on a small local dataset and print its score), `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch goes in first, so that no dependency pulls a multi-GB CUDA build on a CPU machine.
# Elsewhere, e.g.: make TORCH_INSTALL="torch --index-url https://download.pytorch.org/whl/cpu"
TORCH_INSTALL ?= torch==2.13.0
PYTEST_WORKERS ?= 2

.PHONY: install demo test test-slow lint bench clean

$(VENV)/.installed: setup.cfg pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH_INSTALL)
	$(PY) -m pip install --quiet -e ".[tests,extra]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(PY) -m sb3_adt

test: install
	$(PY) -m pytest -n $(PYTEST_WORKERS) -q

test-slow: install
	$(PY) -m pytest -n $(PYTEST_WORKERS) -q -m slow

lint: install
	$(VENV)/bin/ruff check .

bench: install
	$(PY) benchmarks/bench_actor.py

clean:
	rm -rf $(VENV) *.egg-info
