# Quick start: `make run` (the paper scenario as separate processes on localhost) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out/paper
SCENARIO ?= scenarios/paper.toml

.PHONY: run sim design test clean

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

clean:
	rm -rf out
