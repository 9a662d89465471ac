# Two commands set everything up on a fresh machine: `make test` and `make reproduce`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-all reproduce thresholds bench stress clean-venv

$(STAMP): pyproject.toml
	@$(PYTHON) harness/render/backend.py
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and exactly: the CPU wheel, never a CUDA build pulled in by a loose requirement
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[ray]'
	@touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	$(PY) -m pytest -q -m "" 

# extra options for the sweep, e.g. make reproduce ARGS="--set 'methods=[pt, ppg, vapg]'"
ARGS ?=
reproduce: $(STAMP)
	$(PY) -m harness run configs/equal-spp.yaml configs/equal-time.yaml $(ARGS)
	@echo "tables and plots: results/equal-spp/ and results/equal-time/ (table.md, table.tex, ranking.md, plots/)"
	@echo "pages: $(CURDIR)/results/equal-spp/report.html $(CURDIR)/results/equal-time/report.html (index: $(CURDIR)/results/index.html)"

thresholds: $(STAMP)
	$(PY) -m harness thresholds configs/ci.yaml $(if $(METHODS),--methods $(METHODS))

stress: $(STAMP)
	$(PY) -m harness stress --robustness $(if $(METHODS),--methods $(METHODS))

bench: $(STAMP)
	$(PY) -m harness bench tracer --scene cornell-box --width 320 --height 180 --spp 64

clean-venv:
	rm -rf $(VENV)
