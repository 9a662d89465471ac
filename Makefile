# Two commands set everything up on a fresh machine: `make test` and `make reproduce`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-all reproduce bench clean-venv

$(STAMP): pyproject.toml
	@$(PYTHON) harness/backend.py
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and exactly: the CPU wheel, never a CUDA build pulled in by a loose requirement
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e .
	@touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	$(PY) -m pytest -q -m "" 

reproduce: $(STAMP)
	$(PY) -m harness reproduce configs/reproduce-pt.yaml

bench: $(STAMP)
	$(PY) -m harness bench tracer --scene cornell-box --width 320 --height 180 --spp 64

clean-venv:
	rm -rf $(VENV)
