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

# The main job, in a demo setting (chosen by measurement so that a person sees, on this CPU,
# the regime the method is for; not a paper result): a 10 km synthetic region (1024 px at
# 10 m) holding three exact 4 km copies of one patch, seen from 3-5 km with a 40 degree
# camera (the high look-alike setup of experiments/lookalikes-high-300.yaml). Hinted Residual
# (hint noise 0.5, half of its training hints turned a half turn: the row RESULTS.md keeps)
# and PoseNet2, 4 minutes each, fed by two local generators, then two tables: uninformed,
# and from a position fix half the copies' spacing off, the fix its own row. `make view`
# serves the viewer over the same region.
DEMO := HINTED_SYNTHETIC_SIZE=1024 HINTED_SYNTHETIC_LOOKALIKE_PX=400 HINTED_ALTITUDE=high \
	HINTED_HFOV_DEG=40 HINTED_TRAINER_HINT_SIGMA=0.5,0.5,0.5,0.5,0.5 HINTED_TRAINER_HINT_FLIP=0.5
farm: setup
	$(DEMO) $(VENV)/bin/hinted-farm up --generators 2 --minutes 4 --lr 3e-4 --fix-sigma 2560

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
