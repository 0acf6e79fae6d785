import os

# BLAS worker threads spin and steal the second core from renderers and data workers.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# So do torch's: one intra-op thread (OpenMP, MKL) in the test process and in every process a test
# starts (set before a test module imports torch; a value already in the environment is kept).
# `make test` runs one pytest-xdist worker per core, and where the cores are shared (two workers,
# or other work) torch's default of a thread per core has its threads wait for each other
# spinning: the SLAM runner tests took 23 s instead of 3.5 s that way (their passes are tiny),
# the overfit test over 900 s of CPU instead of 155 s.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

# A test runner started in the background by a non-interactive shell (`cmd &`, nohup) inherits
# SIGINT ignored, and so would every child it starts: the Ctrl-C tests' CLIs would then run to
# the end instead of exiting 130. An ignored disposition is inherited across exec, a handler is
# not: give the runner Python's own handler, so the children start with the default.
import signal  # noqa: E402

if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_modifyitems(config, items):
    """Under xdist, the files holding `slow` tests run first (each file's tests stay together and
    in order, so module-scoped fixtures are built once per worker): the long tests are handed
    out while the short ones can still fill the other worker, instead of one long test running
    alone at the end. A serial run keeps pytest's order."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items[:] = [item for item in items if item.path in slow_files] + \
        [item for item in items if item.path not in slow_files]
