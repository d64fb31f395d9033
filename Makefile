# Two commands do all the set-up on a bare machine with Python >= 3.11:
#   make demo   - the main job: a batch evaluation on an embedded default problem
#   make test   - the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev,notebooks]"
	touch $@

.PHONY: install demo test bench
install: $(VENV)/.installed

demo: $(VENV)/.installed
	$(PY) -m pomdpjax eval --env rocksample-7-8 --solver pomcp --num-sims 100 --max-depth 30 \
	    --exploration-const 5 --rollout knowledge --episodes 200 --max-steps 100

test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2

bench: $(VENV)/.installed
	$(PY) benchmarks/beliefs.py
	$(PY) benchmarks/evaluate.py
