# One entry point for a fresh machine: `make demo` (the main job) and `make test` (the tests).
# Both create .venv and install torch==2.13.0 (the CPU build on this disk) before the train extra.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out
STAMP := $(VENV)/.marlcc-installed
CAR_VENV ?= .venv-car
CAR_STAMP := $(CAR_VENV)/.marlcc-installed
# The car's tests: every test file that needs neither torch, the trainer nor matplotlib.
CAR_TESTS := $(shell grep -L -E "torch|marlcc\.trainer|matplotlib" tests/test_*.py)

.PHONY: setup test test-car test-fast demo bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[train,dev,ecosystem,judge]'
	touch $@

setup: $(STAMP)

# The car's own install (`pip install .`: no torch, no matplotlib, no filterpy), as on the Pi.
$(CAR_STAMP): pyproject.toml
	$(PYTHON) -m venv $(CAR_VENV)
	$(CAR_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(CAR_VENV)/bin/python -m pip install --quiet . pytest pytest-timeout hypothesis jsonschema onnx
	touch $@

test: setup test-car
	$(BIN)/python -m pytest -q -rs

test-car: $(CAR_STAMP)
	$(CAR_VENV)/bin/python -m pip install --quiet --no-deps --force-reinstall .
	$(CAR_VENV)/bin/python -c "import importlib.util as u, sys; bad = [m for m in ('torch', 'matplotlib', 'scipy', \
	'filterpy') if u.find_spec(m)]; sys.exit(f'the car install pulled {bad}') if bad else print('car install: no torch, matplotlib, scipy or filterpy')"
	$(CAR_VENV)/bin/python -m pytest -q -p no:cacheprovider -m "not slow and not fleet" $(CAR_TESTS)

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow and not fleet"

demo: setup
	$(BIN)/marlcc-hil fleet --cars 5 --duration 60 --report $(OUT)/fleet.json --plot $(OUT)/fleet.png

lint: setup
	$(BIN)/ruff check shared trainer vehicle tests bench

clean:
	rm -rf $(VENV) $(CAR_VENV) $(OUT) .pytest_cache build
