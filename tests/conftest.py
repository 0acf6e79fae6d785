import os

# BLAS worker threads spin and steal the second core from renderers and data workers.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
