# Two commands for a newcomer: `make serve` and `make test`. Each creates .venv if missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test test-fast lint venv-serve venv-dev system-deps clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# Stamp files record which extra is installed, so a re-run skips pip when pyproject is unchanged.
# The project requires its client distribution (packaging/client/), which is installed from here.
CLIENT := packaging/client
$(VENV)/.serve-stamp: pyproject.toml $(CLIENT)/pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e ./$(CLIENT) -e '.[serve]'
	touch $@

$(VENV)/.dev-stamp: pyproject.toml $(CLIENT)/pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e ./$(CLIENT) -e '.[dev]'
	touch $@ $(VENV)/.serve-stamp

venv-serve: $(VENV)/.serve-stamp
venv-dev: $(VENV)/.dev-stamp

serve: venv-serve
	$(BIN)/chorus serve --host $(HOST) --port $(PORT)

lint: venv-dev
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

# Prometheus (for the live-scrape test) comes from Debian; the script is best-effort and skips
# itself without root or apt, in which case that one test is skipped with its reason.
system-deps:
	@bash .ci/install-system-deps.sh || echo "system deps not installed; the live Prometheus test will skip"

test: venv-dev system-deps
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q

# The inner loop: everything but the tests marked slow (whole drives, trainings, image builds).
test-fast: venv-dev
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "not slow"

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
