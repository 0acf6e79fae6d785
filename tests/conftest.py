import os

# BLAS worker threads spin and steal the second core from renderers and data workers.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

# A test runner started in the background by a non-interactive shell (`cmd &`, nohup) inherits
# SIGINT ignored, and so would every child it starts: the Ctrl-C tests' CLIs would then run to
# the end instead of exiting 130. An ignored disposition is inherited across exec, a handler is
# not: give the runner Python's own handler, so the children start with the default.
import signal  # noqa: E402

if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
