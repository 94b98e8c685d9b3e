"""numba settings for every kernel of the project, in one place.

`nogil` so a kernel can run in a worker thread while the event loop serves the serial port;
`cache=True` so the daemon loads compiled code from disk (NUMBA_CACHE_DIR) instead of compiling.
fastmath without `nnan`/`ninf` (depth images carry invalid pixels, filters must see NaN) and
without `reassoc` (keeps the Kalman filter bit-comparable with its NumPy and filterpy references).
"""

from __future__ import annotations

from numba import njit

FASTMATH = frozenset({"nsz", "arcp", "contract", "afn"})


def kernel(function):
    """Decorate a kernel: nopython, nogil, cached, the project's fastmath flags."""
    return njit(nogil=True, cache=True, fastmath=set(FASTMATH))(function)
