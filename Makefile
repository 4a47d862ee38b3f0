# One entry point for a fresh machine: `make demo` (the main job) and `make test` (the tests).
# Both create .venv and install torch==2.13.0 (the CPU build on this disk) before the train extra.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out
STAMP := $(VENV)/.marlcc-installed

.PHONY: setup test test-fast demo bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[train,dev,ecosystem]'
	touch $@

setup: $(STAMP)

test: setup
	$(BIN)/python -m pytest -q -rs

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow and not fleet"

demo: setup
	$(BIN)/marlcc-hil fleet --cars 5 --duration 60 --report $(OUT)/fleet.json --plot $(OUT)/fleet.png

lint: setup
	$(BIN)/ruff check shared trainer vehicle tests bench

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
