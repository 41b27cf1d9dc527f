# Quick start: `make run` (the paper scenario as separate processes on localhost) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out/paper
SCENARIO ?= scenarios/paper.toml

.PHONY: run sim design test test-containers wheelhouse clean

$(BIN)/tubempc: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

run: $(BIN)/tubempc
	$(BIN)/tubempc run $(SCENARIO) --out $(OUT)

sim: $(BIN)/tubempc
	$(BIN)/tubempc sim $(SCENARIO) --out out/sim

design: $(BIN)/tubempc
	$(BIN)/tubempc design $(SCENARIO)

test: $(BIN)/tubempc
	$(BIN)/python -m pytest tests

# the image built offline, docker-compose.yml run plain and secured, each trajectory.csv equal to `sim`'s
# (docs/containers.md; needs root or a running Docker engine; `make test` needs no Docker)
test-containers: $(BIN)/tubempc
	PY=$(BIN)/python bash docker/test-containers.sh

# the wheels of the dependencies and of the build backend, for an offline `docker build`
wheelhouse: $(BIN)/tubempc
	$(BIN)/python -m pip wheel -q -w wheelhouse . "setuptools>=68"
	rm -f wheelhouse/tubempc-*.whl

clean:
	rm -rf out
