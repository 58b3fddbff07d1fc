# sc3env: two commands do everything (see README.md).
#   make run   reproduce the paper's figures, then compare every scheme and the shipped agents
#              on held-out seeds (3000000.., disjoint from the agents' training/eval seeds):
#              stationary, dynamic, delayed CSI, the shared policy at any K, planning bounds
#   make test  lint + the test suite
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
OUT    ?= results

.PHONY: run test lint format bench clean

# The venv is rebuilt whenever the pins change. torch is pinned to the CPU build 2.13.0
# that lies on this machine's disk (pip takes the local wheel; nothing pulls CUDA builds).
# `make run` needs the package only; `make test` adds the dev extra (pytest, ruff and the
# optional backends it exercises: Ray, Sionna, sb3-contrib).
$(VENV)/.installed-base: pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt torch==2.13.0
	$(PY) -m pip install --quiet -c constraints.txt -e .
	@touch $@

$(VENV)/.installed: $(VENV)/.installed-base
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev]"
	@touch $@

run: $(VENV)/.installed-base
	$(PY) evaluate.py paper --out $(OUT)/paper
	@echo "Paper reproduction written to $(OUT)/paper (summary.md, fig*.png, fig*.csv)"
	$(PY) evaluate.py compare --scenario default --n-seeds 10 --seed0 3000000 --sweep bandwidth_hz=100e3,200e3,400e3 \
		--agents agents/trained/ppo_default_stationary --out $(OUT)/compare
	@echo "Scheme/agent comparison written to $(OUT)/compare: report $(OUT)/compare/summary.md"
	$(PY) evaluate.py compare --scenario default --cost-mode dynamic --n-seeds 10 --seed0 3000000 \
		--agents agents/trained/ppo_default_dynamic --out $(OUT)/compare_dynamic
	@echo "Dynamic-mode comparison (vs the myopic JointOptimal) written to $(OUT)/compare_dynamic"
	$(PY) evaluate.py compare --scenario default --set csi_delay=1 --set csi_history=16 --n-seeds 5 --seed0 3000000 \
		--schemes JointOptimal CertaintyEquivalent Predictive Stochastic EqualShare \
		--agents agents/trained/ppo_default_delay1 --out $(OUT)/compare_delay1
	@echo "Delayed-CSI comparison (causal schemes vs the oracle) written to $(OUT)/compare_delay1"
	$(PY) evaluate.py shared-policy --out $(OUT)/shared_policy --n-seeds 5 --n-steps 100
	@echo "Shared policy at K = 4..32 written to $(OUT)/shared_policy"
	$(PY) evaluate.py sequential --out $(OUT)/sequential --scenario vehicular --n-seeds 2 --n-steps 60 \
		--agents agents/trained/ppo_vehicular_dynamic
	@echo "Planning table (myopic, MPC, clairvoyant bound) written to $(OUT)/sequential"

test: $(VENV)/.installed lint
	$(PY) -m pytest -n 2 -q

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(VENV)/.installed
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(VENV)/.installed
	$(PY) -m benchmarks.solvers

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache
