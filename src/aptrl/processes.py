"""Settings for the child processes that run simulations (training workers, the evaluator,
baseline cases)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

# Libraries read these at import: a worker must use one thread, or N workers and the
# learner fight over the cores.
SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Temporarily set thread-count variables so spawned children inherit them."""
    saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
