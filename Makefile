# Set-up and checks. Each target creates .venv and installs what it needs on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
# The machine's local PyTorch build (a CUDA build that runs on the CPU too); set TORCH= to skip.
TORCH ?= torch==2.14.1 torchvision==0.29.1

.PHONY: setup farm view demo test lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(if $(TORCH),$(PY) -m pip install -q $(TORCH))
	$(PY) -m pip install -q -e '.[generator,trainer,fetch,dev]'
	touch $@

setup: $(VENV)/.installed

# The main job: train Hinted Residual and PoseNet2 on the built-in synthetic region for a few
# minutes each on the CPU, fed by two local generators, and print the evaluation table.
farm: setup
	$(VENV)/bin/hinted-farm up --generators 2 --minutes 3

# The browser viewer over the built-in synthetic region, with the runs under ./runs.
view: setup
	$(VENV)/bin/hinted-generator preview --runs runs

# Sample crops of the built-in synthetic region into ./crops.
demo: setup
	$(VENV)/bin/hinted-crops --out crops --count 8

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

test: lint
	$(VENV)/bin/pytest

# Every benchmark, one after the other (several minutes; nothing else should run meanwhile).
bench: setup
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) crops .pytest_cache .mypy_cache .ruff_cache
