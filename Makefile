# Two commands matter: `make race` (bootstraps .venv and runs a race) and `make test` (bootstraps and runs the suite).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
# torch is pinned to the CPU wheel (2.13.0); a bare `torch` would pull a multi-GB CUDA build.
TORCH := torch==2.13.0

.PHONY: race test lint bench models onboard-wheel clean .venv

$(VENV)/.bootstrapped: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip "setuptools>=77"  # >= 77: the SPDX license field (PEP 639)
	$(PIP) install --quiet $(TORCH)
	$(PIP) install --quiet -e '.[dev,train,hil,tournament,view]'
	touch $@

.venv: $(VENV)/.bootstrapped

race: $(VENV)/.bootstrapped
	$(VENV)/bin/groundstation race --players lmpg mpc_sopt --track lemniscate --speed high --seed 1 --out runs/make-race

test: $(VENV)/.bootstrapped
	$(PY) -m pytest -q

lint: $(VENV)/.bootstrapped
	$(VENV)/bin/ruff check .

# The drone computer's install: dist/racing_stack_onboard-<version>-py3-none-any.whl, onboard/ alone with copies of the
# configs it reads, depending on numpy, filterpy, eclipse-zenoh and pymavlink only (README: Installing on the drone).
onboard-wheel: $(VENV)/.bootstrapped
	$(PY) -m tools.build_onboard --out dist

bench: $(VENV)/.bootstrapped
	$(PY) -m tools.bench_planners --out runs/bench_planners.json

# Retrain and ship the LMPG models (planners/lmpg/models/*.pt + model cards). The recipe is the equilibrium warm start
# (configs/lmpg.yaml: 2048 MPG-labelled states per track, ~5-13 min each on two cores); EPOCHS > 0 adds Alg. 1 epochs
# after it (on the lemniscate they made the policy lose more, see docs/results.md). The models of DISTILLED_TRACKS are
# then distilled from that guarded policy by DAgger with labels as flown (tools/lmpg_distill.py, ~14 min a track:
# the same wins at a seventh of the latency; docs/results.md, "Distilling the guard into the policy").
EPOCHS ?= 0
PAPER_TRACKS := lemniscate lissajous lemniscate3d trefoil
DISTILLED_TRACKS ?= lemniscate
DISTIL_ROUNDS ?= 5
GEN_TRACKS := train_hill train_oval train_peanut train_slalom
models: $(VENV)/.bootstrapped
	for t in $(PAPER_TRACKS); do \
	  $(VENV)/bin/groundstation train --tracks $$t --epochs $(EPOCHS) --eval-every 0 --quiet --out runs/train/lmpg_$$t || exit 1; \
	  if echo " $(DISTILLED_TRACKS) " | grep -q " $$t "; then \
	    $(PY) -m tools.lmpg_distill --tracks $$t --teacher runs/train/lmpg_$$t/checkpoint.pt --labels as_flown \
	      --rounds $(DISTIL_ROUNDS) --eval-starts 20 --out runs/distill/lmpg_$$t && \
	    $(PY) -m tools.ship_model runs/distill/lmpg_$$t/round_$$(($(DISTIL_ROUNDS) - 1))/checkpoint.pt lmpg_$$t \
	      --eval runs/distill/lmpg_$$t/evaluation --planner-name lmpg \
	      --command "groundstation train --tracks $$t --epochs $(EPOCHS) --eval-every 0, then python -m tools.lmpg_distill --tracks $$t --teacher CHECKPOINT --labels as_flown --rounds $(DISTIL_ROUNDS) --eval-starts 20" || exit 1; \
	  else \
	    $(VENV)/bin/groundstation tournament --players lmpg@runs/train/lmpg_$$t/checkpoint.pt mpc_cvel --tracks $$t --mode async --starts 20 --quiet --out runs/eval/lmpg_$$t && \
	    $(PY) -m tools.ship_model runs/train/lmpg_$$t/checkpoint.pt lmpg_$$t --eval runs/eval/lmpg_$$t --planner-name lmpg \
	      --command "groundstation train --tracks $$t --epochs $(EPOCHS) --eval-every 0" || exit 1; \
	  fi; \
	done
	$(VENV)/bin/groundstation train --tracks $(GEN_TRACKS) --config configs/lmpg_gen.yaml --epochs $(EPOCHS) --eval-every 0 --quiet --out runs/train/lmpg_gen
	$(VENV)/bin/groundstation tournament --players lmpg_gen@runs/train/lmpg_gen/checkpoint.pt mpc_sopt --tracks $(PAPER_TRACKS) --mode async --starts 5 --quiet --out runs/eval/lmpg_gen
	$(PY) -m tools.ship_model runs/train/lmpg_gen/checkpoint.pt lmpg_gen --eval runs/eval/lmpg_gen --planner-name lmpg_gen \
	  --command "groundstation train --tracks $(GEN_TRACKS) --config configs/lmpg_gen.yaml --epochs $(EPOCHS) --eval-every 0"

clean:
	rm -rf $(VENV) runs .pytest_cache
