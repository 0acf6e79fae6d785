# The two commands a newcomer types: `make demo` and `make test`.
# Both create .venv/ when absent (or when pyproject.toml changed) and are quick otherwise.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= outputs/demo

.PHONY: setup demo test test-fast test-habitat clean-venv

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

# The suite in parallel: pytest-xdist, one worker per core (TEST_WORKERS=0: all in one process).
# Tests are handed out one by one; a file whose module-scoped fixture is expensive (a generated
# dataset) keeps its tests on one worker (`pytestmark = pytest.mark.xdist_group(...)`).
# tests/conftest.py gives each worker one torch thread and hands the slow files out first.
TEST_WORKERS ?= auto
PYTEST_PARALLEL = -n $(TEST_WORKERS) --dist loadgroup

test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_PARALLEL)

# The development loop: every test not marked `slow` (well under a minute on two cores).
test-fast: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_PARALLEL) -m "not slow"

# The habitat backend's tests (every test named or parametrised "habitat", and the simulator
# conformance suite with both backends side by side) in an environment where habitat-sim imports
# and the project is installed (`pip install -e ".[dev]"`; torch is not needed: these test
# files import only datagen), e.g. the CPU one that ../shared/tools/habitat-cpu builds:
#   make test-habitat HABITAT_PY=~/.cache/habitat-cpu/venv/bin/python HABITAT_ENV=HSIM_DISABLE_CUDA_DEVICE=1
# It fails when habitat_sim does not import there instead of skipping everything. CI does not run it.
HABITAT_PY ?= python
HABITAT_ENV ?=
HABITAT_TESTS := tests/test_sim_*.py tests/test_scenes_hm3d.py
test-habitat:
	@$(HABITAT_ENV) $(HABITAT_PY) -c "import habitat_sim" || { echo "make test-habitat: habitat_sim does not import in $(HABITAT_PY)" >&2; exit 1; }
	$(HABITAT_ENV) OPENBLAS_NUM_THREADS=1 $(HABITAT_PY) -m pytest -q -k "habitat or conformance" $(HABITAT_TESTS)

clean-venv:
	rm -rf $(VENV)
