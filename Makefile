# Two commands for a newcomer: `make demo` and `make test`. Each sets up everything first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.clipfields-installed

.PHONY: setup setup-browser demo test test-fast lint format bench clean

setup: $(STAMP)

# torch first: `torch==2.13.0` (a CPU wheel on this machine's disk); the package itself only
# asks for a range, so elsewhere users keep their own build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[dev,models]"
	touch $(STAMP)

# The viewer's browser test drives Debian's headless Chromium through chromedriver.
setup-browser:
	@if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing chromium + chromium-driver (browser tests)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; \
	else echo "note: the browser test needs: sudo apt-get install chromium chromium-driver"; fi

demo: setup
	$(BIN)/clipfields demo

lint: setup
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests

format: setup
	$(BIN)/ruff format src tests
	$(BIN)/ruff check --fix src tests

# The whole suite, slow real-data tests included (what CI runs; ~10 min on 2 cores).
test: lint setup-browser
	$(BIN)/python -m pytest -m "slow or not slow" -q

# The fast default set (plain `pytest` runs the same): ~1 min.
test-fast: lint
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/clipfields bench

clean:
	rm -rf $(VENV) build *.egg-info
