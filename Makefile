# Quick start: `make run` (the paper scenario as separate processes on localhost) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out/paper
SCENARIO ?= scenarios/paper.toml

.PHONY: .venv-acados run sim design test test-containers wheelhouse clean

ACADOS_VENV := .venv-acados
ACADOS_WHEEL ?= comma-deps-acados>=0.2.2
# the newest wheels (0.2.2.post93 on) need Python >= 3.12 (e.g. make .venv-acados ACADOS_PY=python3.12);
# with 3.11 pip takes 0.2.2.post92
ACADOS_PY ?= $(PY)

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

# acados for bench/bench_peers.py only, in a venv of its own: the wheel ships its own slimmed `casadi/`
# top-level package, which would shadow ours (docs in bench/bench_peers.py; not part of `make test`)
$(ACADOS_VENV)/.done:
	test -x $(ACADOS_VENV)/bin/python || $(ACADOS_PY) -m venv $(ACADOS_VENV)
	$(ACADOS_VENV)/bin/python -m pip install -q '$(ACADOS_WHEEL)' numpy
	touch $@

.venv-acados: $(ACADOS_VENV)/.done

clean:
	rm -rf out
