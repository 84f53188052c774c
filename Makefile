# Two entry points for a fresh machine: `make serve` and `make test`.
# Both create .venv and install what they need; torch is pinned to the local CPU build
# only when it is missing (the project's own requirement is a range).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.flowmp-installed
QUICK_BENCH_MIN := 10
FULL_BENCH_MIN := 85

.PHONY: serve test install bench nginx

$(STAMP): pyproject.toml clients/pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[test]" -e ./clients
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/flowmp serve --host 127.0.0.1 --port 8000

# tests/test_replicas.py puts nginx in front of two replicas: installed here when missing and
# possible (root with apt-get); without it that module skips and says why
nginx:
	@command -v nginx >/dev/null 2>&1 || test -x /usr/sbin/nginx || \
	  { test "$$(id -u)" = 0 && command -v apt-get >/dev/null 2>&1 && \
	    { apt-get install -y -q nginx >/dev/null 2>&1 || \
	      { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q nginx >/dev/null 2>&1; }; }; } || \
	  echo "nginx not installed (needs root and apt-get): tests/test_replicas.py will skip"

test: $(STAMP) nginx
	$(BIN)/python -m pytest -q tests

# The quick benchmark, written to runs/bench-quick (bench/ keeps the committed results).
bench: $(STAMP)
	@echo "make bench: the quick benchmark (flowmp bench --quick: about $(QUICK_BENCH_MIN) min on a 2-core CPU) -> runs/bench-quick/"
	@echo "  the full one rewrites bench/RESULTS.md, tables.md and their CSV and PNG: $(BIN)/flowmp bench"
	@echo "  (about $(FULL_BENCH_MIN) min on a 2-core CPU: the service benchmark ~34 min, then the paper tables ~50 min)"
	$(BIN)/flowmp bench --quick --out runs/bench-quick
	@echo "quick benchmark done: runs/bench-quick/RESULTS.md, runs/bench-quick/tables.md"
	@echo "full benchmark (about $(FULL_BENCH_MIN) min): $(BIN)/flowmp bench"
