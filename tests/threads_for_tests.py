"""Running one function in many threads at once, as races need."""

from __future__ import annotations

import sys
import threading
from concurrent.futures import ThreadPoolExecutor


def at_once(run, n: int, rounds: int, check) -> None:
    """Each round, call ``run(i, barrier)`` for ``i < n`` in ``n`` threads that the
    barrier releases together, with Python switching threads as often as it will; then
    ``check(results)`` with the ``n`` results in order."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        for _ in range(rounds):
            barrier = threading.Barrier(n)
            with ThreadPoolExecutor(n) as pool:
                results = list(pool.map(lambda i, b=barrier: run(i, b), range(n)))
            check(results)
    finally:
        sys.setswitchinterval(old)
