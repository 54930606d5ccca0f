# cg-swarm: two commands on a fresh machine with only Python: `make demo`, `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo experiment test bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/cg-sim run --robots 3 --out out/demo

experiment: $(STAMP)
	$(BIN)/cg-sim experiment --robots 3 --quick --plots out/experiment

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/cg-planner bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
