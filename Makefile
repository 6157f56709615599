# Quick start: `make demo` (train V-ADT on a small local dataset and print its score), `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch goes in first, so that no dependency pulls a multi-GB CUDA build on a CPU machine.
# Elsewhere, e.g.: make TORCH_INSTALL="torch --index-url https://download.pytorch.org/whl/cpu"
TORCH_INSTALL ?= torch==2.13.0
PYTEST_WORKERS ?= 2
# Arguments of the training benchmark, e.g. make bench BENCH_ARGS="--threads 1 --quick"
BENCH_ARGS ?=

# Kitchen's env needs mujoco < 3.12 (the `kitchen` extra): its tests also run in a venv of their own.
KITCHEN_VENV ?= .venv-kitchen

.PHONY: install demo test test-slow test-cluster test-kitchen test-peers lint typecheck docs wheel-smoke bench bench-deps clean

$(VENV)/.installed: setup.cfg pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH_INSTALL)
	$(PY) -m pip install --quiet -e ".[tests,extra,onnx]"
	touch $@

install: $(VENV)/.installed

$(KITCHEN_VENV)/.installed: setup.cfg pyproject.toml
	$(PYTHON) -m venv $(KITCHEN_VENV)
	$(KITCHEN_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(KITCHEN_VENV)/bin/python -m pip install --quiet $(TORCH_INSTALL)
	$(KITCHEN_VENV)/bin/python -m pip install --quiet -e ".[tests,kitchen]"
	touch $@

demo: install
	$(PY) -m sb3_adt

test: install
	$(PY) -m pytest -n $(PYTEST_WORKERS) -q

test-slow: install
	$(PY) -m pytest -n $(PYTEST_WORKERS) -q -m slow

# The benchmark on a real two-node Ray cluster started on this machine (one of the slow tests): a node killed in
# the middle of a run, the driver killed and run again; about 5 minutes on 2 cores.
test-cluster: install
	$(PY) -m pytest -q -m slow tests/test_benchmark_cluster.py

# The goal-env tests with the `kitchen` extra, where FrankaKitchen-v1 steps (they skip it under mujoco >= 3.12).
test-kitchen: $(KITCHEN_VENV)/.installed
	$(KITCHEN_VENV)/bin/python -m pytest -n $(PYTEST_WORKERS) -q tests/test_goal_envs.py tests/test_goal_datasets.py

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: install
	$(VENV)/bin/mypy

# The documentation site, warnings as errors (its code blocks run in tests/test_docs.py).
docs: install
	$(PY) -m pip install --quiet -e ".[docs]"
	$(PY) -m sphinx -W --keep-going -q -b html docs docs/_build/html

# Build the wheel, install it in a fresh venv and run the entry points from outside the checkout.
wheel-smoke: install
	PYTHON=$(PYTHON) TORCH_INSTALL="$(TORCH_INSTALL)" .ci/wheel_smoke.sh

bench: install
	$(PY) speed/bench_training.py $(BENCH_ARGS)

# The library versions of the cpu suite's kept results (so that its datasets come out the same), then d3rlpy, the
# benchmark's optional reference. Without deps: d3rlpy 2.8.1 pins gymnasium==1.0.0, and sb3_adt keeps its own
# gymnasium; these are the packages importing d3rlpy needs (gym only for its spaces, scikit-learn for PRDC).
bench-deps: install
	$(PY) -m pip install --quiet -r sb3_adt/benchmark/cpu_suite_versions.txt
	$(PY) -m pip install --quiet --no-deps d3rlpy==2.8.1
	$(PY) -m pip install --quiet gym structlog colorama dataclasses-json scikit-learn

# The tests of the d3rlpy peers (they skip without d3rlpy): the same rows, reward map, evaluation steps and budget.
# --no-deps above leaves torch and the pinned versions as they are, so these run in the main venv.
test-peers: bench-deps
	$(PY) -c "from sb3_adt.benchmark.peers import import_d3rlpy; import_d3rlpy()"  # fail here rather than skip
	$(PY) -m pytest -q -k "peer or d3rlpy" tests/test_peers.py tests/test_benchmark_resume.py tests/test_bench_training.py

clean:
	rm -rf $(VENV) $(KITCHEN_VENV) *.egg-info build dist docs/_build
