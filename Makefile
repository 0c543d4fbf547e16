# Set-up, tests and the main job. `make setup && make demo` is all a fresh machine needs.
VENV ?= .venv
PYTHON ?= python3
# Torch requirement installed before the package; empty to keep a torch you installed yourself.
TORCH_SPEC ?= -r requirements/torch-cpu.txt
BIN := $(VENV)/bin
DEMO_OUT ?= outputs/demo

.PHONY: setup test test-slow lint demo bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml packages/chorus-client/pyproject.toml requirements/torch-cpu.txt scripts/system_packages.sh
	bash scripts/system_packages.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(if $(strip $(TORCH_SPEC)),$(BIN)/python -m pip install --quiet $(TORCH_SPEC))
	$(BIN)/python -m pip install --quiet -e packages/chorus-client
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

# pytest exits 5 when it collected nothing; that is not a failure of the suite.
test: setup
	$(BIN)/python -m pytest -q -p no:cacheprovider || test $$? -eq 5

test-slow: setup
	$(BIN)/python -m pytest -q -m slow || test $$? -eq 5

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

demo: setup
	$(BIN)/chorus demo --out $(DEMO_OUT)

bench: setup
	$(BIN)/python benchmarks/data_loader.py
	$(BIN)/python benchmarks/model.py
	$(BIN)/python benchmarks/sim.py

clean:
	rm -rf $(VENV) outputs
