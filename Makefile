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
	@missing=""; for p in $(APT_PKGS); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q 'install ok installed' || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" != "0" ]; then \
	    echo "mpf6d setup: missing system packages:$$missing — run as root, or: sudo apt-get install -y$$missing"; exit 1; \
	  fi; \
	  echo "mpf6d setup: installing$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi

# A venv whose pip does not run (a `venv` that failed half-way: Debian without python3.11-venv) is made again.
$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null || { echo "mpf6d setup: $(PY) not found (Python 3.11 is required;" \
	  "Debian: apt-get install python3.11 python3.11-venv)"; exit 1; }
	@$(VPY) -m pip --version >/dev/null 2>&1 || { rm -rf $(VENV); $(PY) -m venv $(VENV) || { rm -rf $(VENV); \
	  echo "mpf6d setup: '$(PY) -m venv' failed (Debian: apt-get install python3.11-venv)"; exit 1; }; }
	$(VPY) -m pip install -q --upgrade 'pip>=24,<27'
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
