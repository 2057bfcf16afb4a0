# The README's two commands: `make up` runs the stack, `make test` runs the checks.
# Both create .venv when it is missing and install the pinned dependencies into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: install kernels up test browser-test compose-test lint format bench clean

# Every module, the project's and the installed packages', is byte-compiled by the first
# process that imports it and read from its .pyc after: where PYTHONDONTWRITEBYTECODE is set,
# every process would compile every module it imports, each time it starts. pip's own compile
# step would compile every file installed, most of which nothing here imports.
unexport PYTHONDONTWRITEBYTECODE

# pip itself pinned first: older pips, such as the one a venv starts with, weigh every link of
# PyPI's index pages far more slowly when resolving the same pinned set
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --disable-pip-version-check -q pip==26.3.1
	$(BIN)/python -m pip install --disable-pip-version-check -q --no-compile -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# the numba kernels (the renderer's, the one-hot convolution's, the pooling's) compiled into
# numba's cache, so that no command waits on them nor holds Ctrl-C while it compiles, and
# parallel processes do not each compile (the renderer's in a process of its own, beside the
# models')
kernels: install
	$(BIN)/python -c "$$COMPILE_RENDERER" & \
	  $(BIN)/python -c "$$COMPILE_MODEL_KERNELS"; models=$$?; wait $$! && exit $$models

export COMPILE_RENDERER := from services.simulator.world import compile_kernels; compile_kernels()
export COMPILE_MODEL_KERNELS := import services.models.kernels

up: kernels
	$(BIN)/slr up

# two workers: most tests wait on routers, processes and HTTP; the three longest trainings
# share one worker (xdist_group "training") so the other takes the rest, and the Ray tests one
# cluster on one worker (xdist_group "ray")
test: kernels lint
	$(BIN)/pytest -n 2 --dist loadgroup

# the dashboard in a real headless Chromium against a real `slr up` (Debian's chromium and
# chromium-driver are installed first when missing)
browser-test: kernels
	scripts/browser/install.sh
	$(BIN)/pytest tests/browser -m browser

# docker compose for real: start a Docker engine if none runs (and stop only that one), build
# the image from this checkout, bring the stack up, test REST, host subscribers and faults.
compose-test: kernels
	trap 'scripts/compose/engine.sh stop' EXIT; \
	  scripts/compose/engine.sh start && $(BIN)/pytest tests/compose -m compose -s

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: install
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info build
