# Two entry points for a fresh machine: `make serve` and `make test`.
# Both create .venv and install what they need; torch is pinned to the local CPU build
# only when it is missing (the project's own requirement is a range).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.flowmp-installed

.PHONY: serve test install bench

$(STAMP): pyproject.toml clients/pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[test]" -e ./clients
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/flowmp serve --host 127.0.0.1 --port 8000

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

bench: $(STAMP)
	$(BIN)/flowmp bench
