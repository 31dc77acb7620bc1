# The README's commands. Every target creates .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test demo lint format bench slow explore reproduce

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# The CPU build first: a bare torch requirement would pull a CUDA build of several GB.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[tests,ray,zoo,stats,multiagent]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy
	$(VENV)/bin/ruff format --check .

slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# A fresh random search of every property test, ten times the examples (make test draws the same ones on every run).
explore: $(STAMP)
	HYPOTHESIS_PROFILE=explore $(PY) -m pytest -q -m "not slow" tests/test_attacks.py tests/test_freeflight.py \
		tests/test_freeflight_equality.py tests/test_multi_agent_vec_env.py tests/test_robust.py tests/test_safety_rule.py \
		tests/test_wrappers.py

# make demo RECIPE=NAME trains with the recipe NAME of hyperparams/safedqn.yml (its entry freeflight/FreeFlight-v0@NAME).
RECIPE ?= default

demo: $(STAMP)
	$(PY) examples/train_safedqn_freeflight.py --recipe $(RECIPE)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

reproduce: $(STAMP)
	$(PY) -m experiments paper
