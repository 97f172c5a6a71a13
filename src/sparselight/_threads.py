"""One BLAS thread for the solvers' small products and for work that runs beside its own threads.

The solvers make thousands of small matrix-vector products (m, N ≈ 10²–10³). Multi-threaded
OpenBLAS gains nothing on those and, when the machine is also busy with other work, loses badly:
measured here, the paper method's l1_ls solve on a 488 × 977 problem took 81 s with OpenBLAS's
default threads on a loaded 2-core machine and 1.8 s with one thread. The ray tracing runs its
own threads (`sparselight.transport._embree.THREADS`) and keeps BLAS to one beside them.

The limit goes through one `threadpoolctl.ThreadpoolController`, made on first use: it finds the
process's BLAS libraries once (numpy's and scipy's OpenBLAS), where each `threadpool_limits` call
searches them again (2.5 ms a call, measured; a `sparse` fit enters the limit about 20 times).
"""

import threading
from contextlib import contextmanager

from threadpoolctl import ThreadpoolController

__all__ = ["one_blas_thread"]

_CONTROLLER = None
_CONTROLLER_LOCK = threading.Lock()


def _controller():
    """The process's `ThreadpoolController`, made once (after scipy.linalg, so that its BLAS is among those found)."""
    global _CONTROLLER
    with _CONTROLLER_LOCK:
        if _CONTROLLER is None:
            import scipy.linalg  # noqa: F401 - loads scipy's OpenBLAS, a second library to limit

            _CONTROLLER = ThreadpoolController()
        return _CONTROLLER


@contextmanager
def one_blas_thread():
    """BLAS limited to one thread inside, restored after: a context manager, or a decorator ``@one_blas_thread()``."""
    with _controller().limit(limits=1, user_api="blas"):
        yield
