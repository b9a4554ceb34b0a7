"""Fixed capacities that grow: run, and on overflow grow the capacity and run again.

JAX needs static shapes, so every list of variable length -- the neighbour
list's candidate and neighbour slots, the N-body collision candidates, the
step capacity of a differentiable scan -- is a fixed capacity that a run may
exceed.  A run never drops what does not fit: it reports the overflow, and
its caller grows the capacity and runs again (recompiling for the new
shape).  :func:`grow_until_fits` is that loop, for all of them::

    result, capacity, grows = grow_until_fits(run, capacity, fits=..., grow=..., limit=..., fail=...)
"""

from __future__ import annotations

from typing import Callable, TypeVar

C = TypeVar("C")
R = TypeVar("R")


def grow_until_fits(run: Callable[[C], R], capacity: C, *, fits: Callable[[R], bool],
                    grow: Callable[[C, R], C], limit: int,
                    fail: Callable[[R, C, int], Exception]) -> tuple[R, C, int]:
    """``run(capacity)`` until ``fits(result)``; in between ``capacity = grow(capacity, result)``.

    At most ``limit`` grows: past them ``fail(result, capacity, grows)`` is
    raised (an exception that says what overflowed and what to change).
    Returns the fitting result, the capacity it ran with and the number of
    grows it took.
    """
    grows = 0
    result = run(capacity)
    while not fits(result):
        if grows >= limit:
            raise fail(result, capacity, grows)
        capacity = grow(capacity, result)
        grows += 1
        result = run(capacity)
    return result, capacity, grows


__all__ = ["grow_until_fits"]
