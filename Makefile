# Every target sets up what it needs: `.venv` is created on first use, torch first
# (the local CPU wheel), then the package with its dev extra.
PY := .venv/bin/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup train test docs lint bench

$(PY):
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev]"

setup: $(PY)

train: $(PY)
	$(PY) train.py adaptation=variance

test: $(PY)
	$(PY) -m ruff check .
	$(PY) -m pytest -m "not slow" -q

docs: $(PY)
	$(PY) -m sphinx -W --keep-going -q -b html docs docs/_build/html
	@echo "docs: docs/_build/html/index.html"

lint: $(PY)
	$(PY) -m ruff check .

bench: $(PY)
	$(PY) benchmarks/promp.py
	$(PY) benchmarks/transforms.py
	$(PY) benchmarks/env_step.py
	$(PY) benchmarks/sac_update.py
