# The README's two commands: `make demo` and `make test`. Both set up .venv first (idempotent).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint test-python test-client client-setup redis-setup

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch is pinned here (a CPU wheel lies on this machine's disk); the package metadata keeps torch>=2.3.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,dev]'
	touch $@

demo: setup
	$(VENV)/bin/vantage demo -o out/demo

test: setup lint client-setup redis-setup
	$(PY) -m pytest -q

# ruff (lint rules and the formatter's check) and mypy, all configured in pyproject.toml.
lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

# The phone client's tests: Node (node --test), Debian's Chromium (never a browser download) and the npm packages.
client-setup:
	@if [ -f package.json ]; then \
	  { command -v node >/dev/null 2>&1 && command -v npm >/dev/null 2>&1 && command -v chromium >/dev/null 2>&1; } || \
	    { apt-get update -qq && apt-get install -y -qq chromium $$(command -v npm >/dev/null 2>&1 || echo nodejs npm) >/dev/null; }; \
	  [ -d node_modules ] && [ node_modules/.package-lock.json -nt package-lock.json ] || PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm ci --no-audit --no-fund --silent; \
	fi

# The queue backend's tests (tests/test_server_queue.py) start their own redis-server: Debian's, when missing.
# Neither `make demo` nor `vantage serve` needs it.
redis-setup:
	@command -v redis-server >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq redis-server >/dev/null; }
