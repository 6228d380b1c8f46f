# Every target sets up what it needs: `.venv` is created on first use, torch first
# (the local CPU wheel), then the package with its dev extra.
PY := .venv/bin/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup train test docs core lint bench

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
	$(PY) -m pytest -m "not slow" -q -n 2 --dist worksteal

docs: $(PY)
	$(PY) -m sphinx -W --keep-going -q -b html docs docs/_build/html
	@echo "docs: docs/_build/html/index.html"

# The core install alone (no extras) in its own venv, from a built copy of the package: no simulator and no
# training stack installed, and the transforms, the ProMP, the demos and the pendulum example run.
CORE := .venv-core/bin/python
core:
	rm -rf .venv-core
	python3 -m venv .venv-core
	$(CORE) -m pip install -q --upgrade pip
	$(CORE) -m pip install -q torch==2.13.0
	$(CORE) -m pip install -q . pytest
	$(CORE) -c "import importlib.util as u, sys; extra = [m for m in ('mujoco', 'dm_control', 'hydra', \
		'wandb', 'imageio', 'tqdm') if u.find_spec(m)]; sys.exit(f'the core install brought {extra}' if extra else 0)"
	cd tests && ../$(CORE) -m pytest -q -p no:cacheprovider test_import_boundary.py
	$(CORE) docs/examples/residual_pendulum.py

lint: $(PY)
	$(PY) -m ruff check .

bench: $(PY)
	$(PY) benchmarks/promp.py
	$(PY) benchmarks/transforms.py
	$(PY) benchmarks/env_step.py
	$(PY) benchmarks/sac_update.py
	$(PY) benchmarks/tasks.py
	$(PY) benchmarks/render.py
