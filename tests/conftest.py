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


# ---------------------------------------------------------------- shared, expensive fixtures
# Built once per test session, also under xdist (the first worker that needs one builds it, the
# others wait for it and reuse it). What they return is shared by every test: read it, or copy
# it (shutil.copytree to tmp_path) before changing anything in it.
import contextlib  # noqa: E402
import fcntl  # noqa: E402
import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def build_once(tmp_path_factory):
    """`build_once(name, build) -> Path`: the folder `build(folder)` wrote, built once per test
    session. Under xdist the folder lies in the session's temporary folder, which its workers
    share (each worker's own basetemp is below it), behind a file lock; a build that failed is
    started again by the next test that asks for it."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    root = base / "shared"
    root.mkdir(exist_ok=True)

    def once(name: str, build) -> Path:
        folder, done = root / name, root / f"{name}.done"
        with open(root / f"{name}.lock", "w") as lock, contextlib.ExitStack() as unlock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            unlock.callback(fcntl.flock, lock, fcntl.LOCK_UN)
            if not done.exists():
                if folder.exists():
                    shutil.rmtree(folder)
                build(folder)
                done.touch()
        return folder

    return once


@pytest.fixture(scope="session")
def train_dataset(build_once) -> Path:
    """The trainer tests' shard dataset (train_fixtures.make_train_dataset): six 10-frame
    sequences a/b/c_000 (training) and a/b/c_001 (validation), 64x48."""
    from train_fixtures import make_train_dataset

    return build_once("train_dataset", make_train_dataset)


@pytest.fixture(scope="session")
def train_overfit_dataset(build_once) -> Path:
    """Two 4-frame sequences (train_fixtures.make_overfit_dataset): with 4 views, no zoom and no
    jitter every sample of a sequence is the same."""
    from train_fixtures import make_overfit_dataset

    return build_once("train_overfit_dataset", make_overfit_dataset)


@pytest.fixture(scope="session")
def tiny_train_run(build_once, train_dataset) -> Path:
    """A finished `python -m training.train` run folder of the tiny model on `train_dataset`
    (train_fixtures.tiny_run_config: 8 steps, no validation, checkpoints every 2 steps, the
    newest 3 kept: step-4, 6, 8; model.safetensors, metrics.jsonl, summary.json, ...). Its
    config file lies next to it (`tiny_train_run.parent / "cfg.yaml"`). Copy it to change it:
    `tiny_run_config(tmp_path / "cfg.yaml", train_dataset)` then resumes the copy at
    `tmp_path / "run"` as the same run."""
    from train_fixtures import run, tiny_run_config, train_cmd

    def build(folder: Path) -> None:
        r = run(train_cmd(tiny_run_config(folder / "cfg.yaml", train_dataset)))
        assert r.returncode == 0, r.stderr[-4000:]

    return build_once("tiny_train_run", build) / "run"
