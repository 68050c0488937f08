"""NumPy's BLAS on one thread, for the small products of the per-frame path (verification, and
the HOG and CNN distances when torch is not in the process): on more threads the BLAS pool
spins on after each product and slows the CNN's next forward pass (measured 2.5x, bench,
robust, N = 4000)."""

from __future__ import annotations

_BLAS = None


def one_blas_thread():
    """A context in which NumPy's BLAS runs on one thread (``threadpoolctl``)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api='blas')
