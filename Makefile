# Quick start: `make demo` (set up + the main job), `make test` (set up + the tests).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export XLA_FLAGS ?= --xla_cpu_use_fusion_emitters=false

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

.PHONY: setup demo test
setup: $(BIN)/.installed

demo: setup
	$(BIN)/python -m train.demo

test: setup
	$(BIN)/python -m pytest -n 2 -q
