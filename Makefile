# The two commands of the README: `make demo` and `make test`. Both set everything up from a clean clone.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.mpf6d-installed
# Debian packages of the headless renderer (moderngl on Mesa llvmpipe through EGL, see docs/synthetic_data.md).
APT_PKGS := libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri
export EGL_PLATFORM := surfaceless
# OpenMP threads that spin while waiting slow everything down when data workers share the cores
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: setup system-deps demo test test-slow clean

system-deps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" != "0" ]; then \
	    echo "mpf6d setup: missing system packages:$$missing — run as root, or: sudo apt-get install -y$$missing"; exit 1; \
	  fi; \
	  echo "mpf6d setup: installing$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null || { echo "mpf6d setup: $(PY) not found (Python 3.11 is required)"; exit 1; }
	@[ -x $(VPY) ] || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

setup: system-deps $(STAMP)

demo: setup
	$(VPY) -m mpf6d.demo --out runs/demo

test: setup
	$(VENV)/bin/python -m pytest -q

test-slow: setup
	$(VENV)/bin/python -m pytest -q -m slow

clean:
	rm -rf $(VENV) build *.egg-info runs
