# The two commands a new machine needs: `make demo` and `make test`. Both set everything up.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
SHARED ?= ../shared
DEMO_SCAN ?= $(SHARED)/data/dental/iosseg_001_upper.ply
DEMO_OUT ?= out/demo
PYTEST_ARGS ?=

.PHONY: install demo test lint run clean bench

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml requirements.lock | $(BIN)/python
	scripts/install_system_deps.sh
	$(BIN)/pip install -q -c requirements.lock -e '.[dev]'
	scripts/vendor_static.sh
	touch $@

install: $(VENV)/.installed

# Makes a realistic case from a real scan (trim line moved to another frame), then runs
# registration, tool path and RAPID post on it with the CLI; then the same case as a factory
# runs it: the embedded service and a mocked ABB controller, the job submitted over HTTP, its
# module uploaded to the controller (scripts/demo_service.sh; stops everything it started).
demo: install
	$(BIN)/aligner cases make $(DEMO_SCAN) --out $(DEMO_OUT)/case --seed 7
	$(BIN)/aligner process $(DEMO_OUT)/case/model.ply $(DEMO_OUT)/case/curve.csv --out $(DEMO_OUT) --job-id DEMO1; \
	  rc=$$?; echo "outputs are in $(DEMO_OUT)/"; ls $(DEMO_OUT); exit $$rc
	BIN=$(abspath $(BIN)) scripts/demo_service.sh $(DEMO_OUT)/case/model.ply $(DEMO_OUT)/case/curve.csv $(DEMO_OUT)/service

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

test: install
	scripts/install_system_deps.sh browser
	$(MAKE) lint
	$(BIN)/pytest $(PYTEST_ARGS)

run: install
	$(BIN)/aligner serve

bench: install
	$(BIN)/python bench/registration.py
	$(BIN)/python bench/toolpath.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
