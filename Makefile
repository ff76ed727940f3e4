# Set-up is automatic: every target creates and fills .venv when it is missing or stale
# (pyproject.toml newer than the stamp), and skips the install otherwise.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
PY := $(BIN)/python
PIP := $(PY) -m pip --disable-pip-version-check -q
export HF_HUB_OFFLINE := 1

.PHONY: demo test test-fast bench lint format venv venv-test browser clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip

# home install: the package and its core dependencies
$(VENV)/.stamp-base: pyproject.toml | $(BIN)/python
	$(PIP) install -e .
	touch $@

# test install: adds the dev tools and the lerobot extra (CUDA torch; ~3 min the first time)
$(VENV)/.stamp-test: pyproject.toml | $(BIN)/python
	$(PIP) install -e '.[dev,lerobot]'
	touch $@ $(VENV)/.stamp-base

venv: $(VENV)/.stamp-base
venv-test: $(VENV)/.stamp-test

# Debian's Chromium for the browser tests (Playwright drives it with executable_path)
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	      || echo "warning: could not install chromium; browser tests will be skipped"; \
	  else echo "note: install Debian's chromium to run the browser tests"; fi; }

demo: $(VENV)/.stamp-base
	$(BIN)/rehab demo $(if $(FORCE),--force)

test: $(VENV)/.stamp-test browser
	$(BIN)/pytest -q -p no:cacheprovider

test-fast: $(VENV)/.stamp-test
	$(BIN)/pytest -q -m "not slow and not browser"

bench: $(VENV)/.stamp-test
	$(PY) -m benchmarks

lint: $(VENV)/.stamp-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(VENV)/.stamp-test
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) build dist *.egg-info
