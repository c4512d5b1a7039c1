"""One BLAS thread for conversion: its products are small, and threaded BLAS on a busy machine only spins.

``benchmarks/blas_threads.py MODEL FEATURES`` on the 2-core project machine: a 3-s utterance's neural conversion took
22.9 ms with 2 BLAS threads against 2.1 ms with one while other jobs kept the load at 3, and 4.97 against 4.53 ms at
a load of 1.2: never faster with two. The streaming converter and ``animate`` convert under :func:`one_blas_thread`.
"""

from __future__ import annotations

from typing import Any

_controller: Any = None


def blas_controller() -> Any:
    """threadpoolctl's controller of the loaded BLAS, made once (it inspects the loaded libraries: milliseconds)."""
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController  # type: ignore[import-untyped]  # a dependency of scikit-learn

        _controller = ThreadpoolController()
    return _controller


def one_blas_thread() -> Any:
    """A context in which BLAS runs one thread."""
    return blas_controller().limit(limits=1, user_api="blas")
