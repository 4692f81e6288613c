# Set-up and checks. Each target creates .venv and installs what it needs on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
# The machine's local PyTorch build (a CUDA build that runs on the CPU too); set TORCH= to skip.
TORCH ?= torch==2.14.1 torchvision==0.29.1

.PHONY: setup farm view demo test lint docs docs-check bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(if $(TORCH),$(PY) -m pip install -q $(TORCH))
	$(PY) -m pip install -q -e '.[generator,trainer,fetch,dev]'
	touch $@

setup: $(VENV)/.installed

# The main job, in a demo setting (chosen so that a person sees it localize on this CPU; not a
# paper result): Hinted Residual and PoseNet2 on a 20 km synthetic region (2048 px at 10 m)
# for 4 minutes each, fed by two local generators, then the evaluation table, the footprint
# plot and the viewer's address. `make view` serves the viewer over the same region.
DEMO := HINTED_SYNTHETIC_SIZE=2048
farm: setup
	$(DEMO) $(VENV)/bin/hinted-farm up --generators 2 --minutes 4 --lr 3e-4

# The browser viewer over the demo's synthetic region, with the runs under ./runs.
view: setup
	$(DEMO) $(VENV)/bin/hinted-generator preview --runs runs

# Sample crops of the built-in synthetic region into ./crops.
demo: setup
	$(VENV)/bin/hinted-crops --out crops --count 8

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

test: lint docs-check
	$(VENV)/bin/pytest

# The documentation site (mkdocs.yml, docs/), served at http://127.0.0.1:8008 as it is edited.
docs: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve -a 127.0.0.1:8008

# The site built as CI builds it: a broken link, a missing page or a bad reference fails.
docs-check: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

# Every benchmark, one after the other (several minutes; nothing else should run meanwhile).
bench: setup
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) crops build/site .pytest_cache .mypy_cache .ruff_cache
