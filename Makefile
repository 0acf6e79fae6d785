# The two commands a newcomer types: `make demo` and `make test`.
# Both create .venv/ when absent (or when pyproject.toml changed) and are quick otherwise.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= outputs/demo

.PHONY: setup demo test clean-venv

setup: $(STAMP)

# torch is pinned to the CPU wheel that lies on this kind of machine's disk, before the project
# is installed, so the range in pyproject.toml is already satisfied and no CUDA build is pulled.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m training.demo --config configs/demo.yaml out=$(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest -q

clean-venv:
	rm -rf $(VENV)
