# lampflow — quick start: `make run` (demo survey end to end), `make test` (the test suite).
# Each target does its own set-up: virtualenv, pip install, headless-GL system libraries.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Debian packages: EGL/Mesa for headless rendering (pyrender), OSMesa fallback,
# Chromium to check the HTML report in tests.
SYSTEM_PACKAGES := libegl1 libgl1-mesa-dri libgl1 libosmesa6 chromium
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup system run test bench clean-cache

setup: $(STAMP)

system:
	@missing=""; for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

$(STAMP): pyproject.toml | system
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $(STAMP)

run: setup
	$(BIN)/lampflow run

test: setup
	$(BIN)/pytest -q

bench: setup
	$(BIN)/pip install -q -e '.[bench]'
	@for b in benchmarks/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean-cache:
	rm -rf cache reports
