import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest

#: thread variables a worker setup run in the test process (the Ray task body, called directly
#: by some tests) writes into os.environ
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


@pytest.fixture(autouse=True)
def _restore_thread_variables():
    """Undo a test's changes to the thread variables.  numba re-reads NUMBA_NUM_THREADS at
    every compilation and refuses a value other than the one its threads were launched with,
    so a value left behind by one test made every later first compilation of the session fail
    (seen once the geometry kernels compiled later in the session than the older kernels)."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
