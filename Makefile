# hullforge: every target depends on `setup`, so on a fresh clone each is one command.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DATASET ?= default
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: setup test test-fast lint body datasets train evaluate bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/system_deps.sh
	./scripts/system_deps.sh
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check -e '.[blender,render,cluster,rvm,plots,dev]'
	# pyrender pins PyOpenGL==3.1.0, whose OSMesa path is broken; 3.1.10 works (FIELD_NOTES).
	$(BIN)/pip install -q --disable-pip-version-check --no-deps 'pyrender==0.1.45'
	touch $@

lint: setup
	$(BIN)/ruff check .
	$(BIN)/lint-imports

test: lint
	$(BIN)/pytest -q -ra

test-fast: setup
	$(BIN)/pytest -q -ra -m "not slow and not blender"

body: setup
	$(BIN)/hullforge body build

datasets: setup
	$(BIN)/hullforge datasets build --config $(DATASET)

train: setup
	$(BIN)/hullforge train --dataset data/$(DATASET)

evaluate: setup
	$(BIN)/hullforge evaluate --dataset data/$(DATASET) --save-runtime

bench: setup
	$(BIN)/python -m bench.run

clean:
	rm -rf $(VENV) build *.egg-info
