"""BLAS held to one thread while frames are checked (threadpoolctl): the checks' matrices are small, and a
capture needs the second core for the camera's files."""
from __future__ import annotations

import functools

from threadpoolctl import ThreadpoolController


def _blas() -> ThreadpoolController:
    """The BLAS libraries loaded now (looked up at each use, about 1 ms: numpy's and scipy's each bring their own
    OpenBLAS, and scipy's may be loaded after the first check — by a fit or a calibration in the same process — when
    a controller kept from then would leave it on all its threads)."""
    return ThreadpoolController()


def one_blas_thread():
    """A context: BLAS on one thread within it (threadpoolctl). The checks' matrices are small (the upsampled DFT's,
    least squares over a few dozen lamps): OpenBLAS's second thread only spins there, and doubles a check's CPU
    time beside a capture that needs that core for the camera's files (docs/verification.md).

    OpenBLAS (without OpenMP) has one thread pool for the process, and threadpoolctl lets only one thread at a time
    set its size: the first to set it, until it leaves its last limit; the others' limits do nothing. Two threads
    checking at once (a capture's "verify" and "record") would each come and go, and the first to leave would lift
    the limit from under the other. So a capture holds the limit for its whole run, from its own thread
    (CaptureEngine.run), and the limits of the checks within do nothing."""
    return _blas().limit(limits=1, user_api="blas")


def on_one_blas_thread(fn):
    """Run fn with BLAS on one thread (one_blas_thread)."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)
    return run
