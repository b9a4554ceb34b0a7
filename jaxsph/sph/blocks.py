"""Map a function over particles in equal blocks, tracing its body once.

``jax.lax.map(f, xs, batch_size=B)`` vmaps ``f`` over blocks of ``B`` inside a scan and, when ``B``
does not divide the length, calls a second vmap on the remainder: the body is traced and compiled
twice.  For the pair loop and the list build that second copy is most of a small job's compile time
(blocks of 128 made the default test suite 1.8x slower, BENCHMARKS.md issue 16).  :func:`map_in_blocks`
instead splits ``n`` rows into ``ceil(n / B)`` blocks of equal size ``<= B`` and pads the last one with
copies of the last row (fewer than one row per block), so there is one body and no remainder; the
padded results are dropped.  Because padded rows are copies of a real row, ``f`` is never called on
anything it would not see anyway.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp


def block_layout(n: int, block_size: int) -> tuple[int, int]:
    """(number of blocks, rows per block) for ``n`` rows in blocks of at most ``block_size``."""
    if n < 1 or block_size < 1:
        raise ValueError(f"map_in_blocks needs n >= 1 and block_size >= 1, got n={n}, block_size={block_size}")
    blocks = -(-n // block_size)
    return blocks, -(-n // blocks)


def map_in_blocks(f: Callable[[Any], Any], xs: Any, block_size: int) -> Any:
    """``jax.lax.map(f, xs)`` over the leading axis of the pytree ``xs``, ``block_size`` rows (at most)
    vmapped at a time; see the module docstring."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    blocks, rows = block_layout(n, block_size)
    pad = blocks * rows - n
    if pad:
        xs = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), xs)
    ys = jax.lax.map(f, xs, batch_size=rows)
    return jax.tree_util.tree_map(lambda y: y[:n], ys) if pad else ys
