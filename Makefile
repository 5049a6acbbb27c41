# Set-up contract: `make demo` and `make test` create .venv and install what they need.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean chromium redis serve bench-service mutation

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=...)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 $(BIN)/pip install --quiet -e '.[test,onnx,service]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/semvps demo --out out/demo

test: $(STAMP) lint
	$(BIN)/python -m pytest -q

lint: $(STAMP)  ## ruff: pycodestyle + pyflakes (config in pyproject.toml)
	$(BIN)/ruff check src tests bench

bench: $(STAMP)
	$(BIN)/python bench/exact_scorer.py

clean:
	rm -rf $(VENV) out .pytest_cache

chromium:  ## Debian's Chromium for tests/test_service_browser.py (never a browser download)
	@command -v chromium >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

redis:  ## Debian's redis-server for tests/test_service_redis_sessions.py (serve --session-store redis://)
	@command -v redis-server >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq redis-server; }

serve: $(STAMP)
	$(BIN)/semvps serve --model synthetic:street:2

bench-service: $(STAMP)
	$(BIN)/python bench/service_load.py

# mutmut on the core decision modules, each against its own fast unit tests (tests/mutation_run.py MODULES;
# ~20 min on 2 cores, results in out/mutation/summary.json, survivors explained in docs/testing.md).
# Not in `make test`.  `make mutation MODULES="uncertainty region"` runs some.
mutation: $(STAMP)
	$(BIN)/pip install --quiet -e '.[mutation]'
	nice -n 15 $(BIN)/python tests/mutation_run.py $(MODULES)
