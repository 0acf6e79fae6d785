# The two commands a newcomer types: `make demo` and `make test`.
# Both create .venv/ when absent (or when pyproject.toml changed) and are quick otherwise.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= outputs/demo

.PHONY: setup demo test test-fast test-viz test-habitat test-slurm clean-venv

setup: $(STAMP)

# torch is pinned to the CPU wheel that lies on this kind of machine's disk, before the project
# is installed, so the range in pyproject.toml is already satisfied and no CUDA build is pulled.
# The installer is uv (from PyPI, into the venv) where it can be had: it downloads, unpacks and
# byte-compiles in parallel, ~38 s for the whole set-up on 2 cores against pip's ~80-115 s
# (measured here, cold caches both). --compile-bytecode does what pip does (without it the set-up
# takes 8 s, but every first import in the tests compiles instead). pip's find-links
# (PIP_FIND_LINKS, where the CPU wheel lies) are passed on to uv, which does not read pip's
# configuration. Without uv (no PyPI) it falls back to pip.
UV := $(VENV)/bin/uv
UV_LINKS = $(foreach links,$(PIP_FIND_LINKS),--find-links $(links))
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	if $(PY) -m pip install -q uv; then \
		$(UV) pip install --python $(PY) -q --compile-bytecode $(UV_LINKS) torch==2.13.0 && \
		$(UV) pip install --python $(PY) -q --compile-bytecode $(UV_LINKS) -e ".[dev]"; \
	else \
		$(PY) -m pip install -q --upgrade pip && \
		$(PY) -m pip install -q torch==2.13.0 && \
		$(PY) -m pip install -q -e ".[dev]"; \
	fi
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

# The viewer's tests (rerun-sdk, the `viz` extra, is not in `dev`: ~670 MB installed). Installs the
# extra into .venv, then runs them; the web-page screenshot test also needs a chromium binary
# (apt install chromium) and skips without one.
VIZ_TESTS := tests/test_viewer_slam.py tests/test_viewer_eval.py tests/test_viewer_datagen.py tests/test_viewer_web.py
test-viz: $(STAMP)
	$(PY) -m pip install -q -e ".[viz]"
	$(PY) -m pytest -q $(VIZ_TESTS)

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

# The SLURM scripts (scripts/slurm/) on a real single-node SLURM cluster started on this machine:
# installs slurm-wlm and munge with apt-get when absent (needs root), starts munged, slurmctld and
# slurmd of its own, submits the generation array + merge and the training job (requeued once,
# resumed), checks the results and stops the daemons it started. A few minutes; CI does not run it.
#   make test-slurm                                # in .venv, created as for `make test`
#   make test-slurm SLURM_PY=/path/to/env/bin/python   # another environment with the project installed
SLURM_PY ?= $(PY)
test-slurm: $(if $(filter $(PY),$(SLURM_PY)),$(STAMP))
	PYTHON=$(SLURM_PY) scripts/slurm/test_slurm.sh

clean-venv:
	rm -rf $(VENV)
