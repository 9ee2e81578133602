# ma2cl: `make setup`, `make test`, `make demo`. Every target sets up first if needed.
SHELL := /bin/bash
# pyenv's 3.12 first (its `python3.12` shim fails when 3.12 is not the selected version), then PATH.
PYTHON312 ?= $(shell ls -d $$HOME/.pyenv/versions/3.12*/bin/python 2>/dev/null | tail -n 1 || true)$(if $(wildcard $(HOME)/.pyenv/versions/3.12*),,$(shell command -v python3.12 2>/dev/null))
VENV := .venv
PY := $(VENV)/bin/python
WHEELS ?= $(HOME)/.cache/ma2cl/wheels
PYBULLET := pybullet==3.2.7
STAMP := $(VENV)/.ma2cl-setup
SETUP_KEY = $(shell cat requirements.lock pyproject.toml | sha256sum | cut -c1-16)

.PHONY: setup test lint demo bench clean-venv

setup:
	@if [ -f $(STAMP) ] && [ "$$(cat $(STAMP))" = "$(SETUP_KEY)" ]; then echo "setup: up to date ($(VENV))"; exit 0; fi; \
	set -euo pipefail; \
	if [ ! -x $(PY) ]; then \
	  [ -n "$(PYTHON312)" ] || { echo "setup: Python 3.12 not found (set PYTHON312=/path/to/python3.12)"; exit 2; }; \
	  $(PYTHON312) -m venv $(VENV); \
	fi; \
	$(PY) -m pip install -q --upgrade "pip>=25" wheel; \
	$(PY) -m pip install -q -r requirements.lock; \
	whl=$$(ls $(WHEELS)/pybullet-3.2.7-*cp312*.whl 2>/dev/null | head -n 1 || true); \
	if [ -z "$$whl" ]; then \
	  echo "setup: building pybullet 3.2.7 from source with NumPy support (about 5 minutes, once)"; \
	  mkdir -p $(WHEELS); \
	  $(PY) -m pip wheel -q --no-build-isolation --no-deps -w $(WHEELS) $(PYBULLET); \
	  whl=$$(ls $(WHEELS)/pybullet-3.2.7-*cp312*.whl | head -n 1); \
	fi; \
	$(PY) -m pip install -q --no-deps "$$whl"; \
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .; \
	$(PY) -m pip check; \
	$(PY) -c "import pybullet as p; assert p.isNumpyEnabled() == 1, 'pybullet built without NumPy'"; \
	echo "$(SETUP_KEY)" > $(STAMP); echo "setup: done ($(VENV))"

# the tests run in one process per core (pytest-xdist); `pytest tests/test_x.py` runs one file in-process
test: setup lint
	$(PY) -m pytest -n auto --dist loadgroup

# ruff (lint and format check) on everything; mypy on the library folders, which it reads as the
# package `ma2cl` through a link (the repository root is the package).
LIBRARY := core collect datasets pretrain finetune bench study
lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	@mkdir -p $(VENV)/mypy-path && ln -sfn "$(CURDIR)" $(VENV)/mypy-path/ma2cl
	MYPYPATH=$(VENV)/mypy-path $(PY) -m mypy $(foreach d,$(LIBRARY),-p ma2cl.$(d))

demo: setup
	$(VENV)/bin/ma2cl demo

bench: setup
	$(PY) bench/run_all.py

clean-venv:
	rm -rf $(VENV)
