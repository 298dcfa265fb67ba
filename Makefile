# Two commands do all the set-up on a fresh machine with Python 3.11 and make:
#   make demo   -- create .venv if missing, install mpcarm with what it needs, run the demo
#   make test   -- the same set-up, then lint and the whole test suite
#   make results        -- run every measuring command and regenerate docs/results/ (takes hours)
#   make results-quick  -- the same with few repeats and small grids (minutes; noisy figures)
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench results results-quick clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m mpcarm.demo

lint: $(STAMP)
	$(BIN)/ruff check .

# On every core (pytest-xdist), a test file per worker: a file's shared closed loops run once.
test: $(STAMP) lint
	$(BIN)/python -m pytest -q -n auto --dist loadfile

bench: $(STAMP)
	$(BIN)/python -m solvers_bench.micro

results: $(STAMP)
	$(BIN)/python -m solvers_bench.results_md

results-quick: $(STAMP)
	$(BIN)/python -m solvers_bench.results_md --quick

clean:
	rm -rf $(VENV) build *.egg-info
