# Two commands matter: `make race` (bootstraps .venv and runs a race) and `make test` (bootstraps and runs the suite).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
# torch is pinned to the CPU wheel (2.13.0); a bare `torch` would pull a multi-GB CUDA build.
TORCH := torch==2.13.0

.PHONY: race test lint bench clean .venv

$(VENV)/.bootstrapped: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet $(TORCH)
	$(PIP) install --quiet -e '.[dev,train,hil,tournament]'
	touch $@

.venv: $(VENV)/.bootstrapped

race: $(VENV)/.bootstrapped
	$(VENV)/bin/groundstation race --players mpc_sopt mpc_cvel --track lemniscate --speed high --mode sync --seed 1 --out runs/make-race

test: $(VENV)/.bootstrapped
	$(PY) -m pytest -q

lint: $(VENV)/.bootstrapped
	$(VENV)/bin/ruff check .

bench: $(VENV)/.bootstrapped
	$(PY) -m tools.bench_planners --out runs/bench_planners.json

clean:
	rm -rf $(VENV) runs .pytest_cache
