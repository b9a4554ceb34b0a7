"""The one pair loop every SPH equation term plugs into.

``pair_sum(fn, idx, a, b, theta)`` computes, for every particle ``i``,

    out_i = sum_k  [idx[i,k] != i] * fn(a_i, b_{idx[i,k]}, theta)

where ``a`` and ``b`` are dicts of per-particle 1-D arrays (structure of
arrays: separate x, y, z components gather faster than rows of 3 on XLA:CPU)
and ``fn`` broadcasts: it is called with scalars for the ``i`` side and
``(K,)`` arrays for the neighbour side.  The loop runs as ``lax.map`` over
equal blocks of particles (:func:`jaxsph.sph.blocks.map_in_blocks`: gather, compute, reduce
over K), the layout that was
fastest on this kind of machine (a prototype comparison on XLA:CPU, N = 1e5, float32: 1.0e6
particle-updates/s, against <= 9e5 for ``lax.scan`` over the slots and 5e5 for ``segment_sum``).

Reverse mode has a ``custom_vjp``.  Letting JAX transpose the gathers would
turn them into scatter-adds with a full-size cotangent per batch (11–17x the
forward, GBs of scratch).  Because the neighbour list is symmetric, the
cotangent of ``b_p`` is ``sum_{q in idx[p]} d fn(a_q, b_p) / d b_p . ct_q``,
which is again a gather-only loop over the same list; nothing is derived by
hand, each pair's derivative comes from ``jax.vjp`` of ``fn``.

``fn`` must be a hashable static callable (e.g. an equinox module whose array
leaves were partitioned into ``theta``) and must stay finite, value and
derivative, for the padded self-pairs (``r = 0``) it is evaluated on.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

from jaxsph.sph.blocks import map_in_blocks

PairFn = Callable[[dict, dict, Any], dict]

# Particles per block of the pair loop (at most; `blocks.map_in_blocks` makes the blocks equal), per
# backend.  On XLA:CPU a block's gathered fields stay in cache when it is small: one solid RHS of the
# seed case at 1e4 took 50 ms in blocks of 128 against 81 ms in blocks of 1 024 (BENCHMARKS.md,
# issue 16).  An accelerator wants one block large enough to fill it.  Memory and speed, not physics:
# results do not depend on it (bit-identical in that comparison).
BATCH_SIZE = {"cpu": 128, "gpu": 1 << 16, "tpu": 1 << 16}


def default_batch_size() -> int:
    """:data:`BATCH_SIZE` of the default JAX backend."""
    return BATCH_SIZE.get(jax.default_backend(), BATCH_SIZE["cpu"])


def _masked_sum(c, mask):
    return jax.tree_util.tree_map(lambda v: jnp.sum(jnp.where(mask, v, jnp.zeros_like(v)), axis=-1), c)


def _forward(fn, idx, a, b, theta, batch_size):
    n = idx.shape[0]

    def per_particle(args):
        i, row, ai = args
        bj = {k: v[row] for k, v in b.items()}
        return _masked_sum(fn(ai, bj, theta), row != i)

    return map_in_blocks(per_particle, (jnp.arange(n), idx, a), batch_size)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 5))
def _pair_sum(fn, idx, a, b, theta, batch_size):
    return _forward(fn, idx, a, b, theta, batch_size)


def _pair_sum_fwd(fn, idx, a, b, theta, batch_size):
    return _forward(fn, idx, a, b, theta, batch_size), (idx, a, b, theta)


def _pair_sum_bwd(fn, batch_size, res, ct):
    idx, a, b, theta = res
    n = idx.shape[0]

    def per_particle(args):
        p, row, a_p, b_p, ct_p = args
        mask = row != p
        b_q = {k: v[row] for k, v in b.items()}
        a_q = {k: v[row] for k, v in a.items()}
        ct_q = jax.tree_util.tree_map(lambda v: v[row], ct)

        # p as the receiving particle: d/d(a_p, theta) of sum_q fn(a_p, b_q)
        def as_receiver(a_p_, theta_):
            return _masked_sum(fn(a_p_, b_q, theta_), mask)

        _, vjp_r = jax.vjp(as_receiver, a_p, theta)
        ga, gtheta = vjp_r(ct_p)

        # p as the neighbour of each q: d/d b_p of fn(a_q, b_p) (symmetric list)
        def as_neighbour(b_p_):
            out = fn(a_q, b_p_, theta)
            return jax.tree_util.tree_map(lambda v: jnp.where(mask, v, jnp.zeros_like(v)), out)

        _, vjp_n = jax.vjp(as_neighbour, b_p)
        (gb,) = vjp_n(ct_q)
        return ga, gb, gtheta

    ga, gb, gtheta = map_in_blocks(per_particle, (jnp.arange(n), idx, a, b, ct), batch_size)
    gtheta = jax.tree_util.tree_map(lambda g: jnp.sum(g, axis=0), gtheta)
    return None, ga, gb, gtheta


_pair_sum.defvjp(_pair_sum_fwd, _pair_sum_bwd)


def pair_sum(fn: PairFn, idx, a: dict, b: dict, theta=None, *, batch_size: int = 1024) -> dict:
    """Sum ``fn`` over each particle's neighbours; see the module docstring."""
    return _pair_sum(fn, idx, a, b, theta, batch_size)
