# demoforge: `make demo` runs every pipeline on the embedded dataset, `make test` runs the tests.
# Both set up .venv from nothing first.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp
LOCK := requirements.lock
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE := 1
export HF_DATASETS_OFFLINE := 1

.PHONY: setup browser lock demo test test-fast lint docs bench clean

setup: $(STAMP)

# Versions come from the committed lock only. robosuite requires opencv-python (GUI build) and
# we want opencv-python-headless; both write cv2/, so exactly one is kept on purpose: the
# headless build, reinstalled after the GUI one is removed (tests/test_environment.py checks).
$(STAMP): pyproject.toml $(LOCK)
	@PY312=$$(command -v python3.12 >/dev/null 2>&1 && python3.12 -c 'import sys' 2>/dev/null && command -v python3.12); \
	if [ -z "$$PY312" ] && command -v pyenv >/dev/null 2>&1; then \
	  PY312=$$(ls -d "$$(pyenv root)"/versions/3.12.*/bin/python3.12 2>/dev/null | sort -V | tail -n 1); \
	fi; \
	if [ -z "$$PY312" ]; then \
	  echo "error: demoforge needs Python 3.12 (lerobot 0.6 requires >= 3.12); none found on PATH or in pyenv." >&2; \
	  echo "       install one (e.g. 'pyenv install 3.12') and run 'make setup' again." >&2; exit 1; \
	fi; \
	echo "using $$PY312"; \
	[ -x $(PY) ] || $$PY312 -m venv $(VENV); \
	$(PY) -m pip install --quiet -c $(LOCK) -e '.[dev]' && \
	$(PY) -m pip uninstall --quiet -y opencv-python && \
	$(PY) -m pip install --quiet --no-deps --force-reinstall -c $(LOCK) opencv-python-headless
	@touch $(STAMP)

# Refresh the lock from pyproject.toml (needs the package index; commit the result).
lock: setup
	$(PY) -m pip install --quiet uv
	$(VENV)/bin/uv pip compile pyproject.toml --extra dev --python-version 3.12 \
	  --python-platform x86_64-unknown-linux-gnu -o $(LOCK)

demo: setup
	$(VENV)/bin/demoforge demo --out runs/demo

# Headless Chromium for the browser test of `view --web` (tests/test_view_web.py): Debian's
# package, installed when missing (as root, e.g. in CI; otherwise through sudo). Only the
# tests need it, not `make demo`.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get update && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y chromium; }

test: setup browser
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(VENV)/bin/pytest

# the tests that neither simulate nor train (pytest -m "not sim"; see tests/conftest.py)
test-fast: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -m "not sim"

# docs/cli.md's reference and docs/extending.md's plug-in lists, from the configs and registries
docs: setup
	$(PY) -m demoforge.pipelines.cli.reference docs/cli.md docs/extending.md

lint: setup
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

bench: setup
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf runs/ .pytest_cache
