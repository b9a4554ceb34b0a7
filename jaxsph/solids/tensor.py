"""Small-tensor algebra on batches of 3x3 matrices, written to stay finite
(value and derivative) at the degenerate points solids sit on all the time:
an unstressed particle (S = 0), a pure pressure state (all principal
stresses equal), uniaxial states (two equal).

Arrays are (..., 3, 3); ``A[..., a, b]`` is component (a, b).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

Mat = Float[Array, "... 3 3"]


def matmul(a: Mat, b: Mat) -> Mat:
    """a @ b for batches of 3x3 matrices, as elementwise products and sums that
    XLA fuses with their neighbours (a batched (n, 3, 3) dot_general is a
    separate small-matrix kernel on XLA:CPU; the difference was within this
    machine's timing noise in an A/B run, see BENCHMARKS.md)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def sym(a: Mat) -> Mat:
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def skew(a: Mat) -> Mat:
    return 0.5 * (a - jnp.swapaxes(a, -1, -2))


def trace(a: Mat):
    return a[..., 0, 0] + a[..., 1, 1] + a[..., 2, 2]


def dev(a: Mat) -> Mat:
    """Traceless part a - tr(a)/3 I."""
    return a - (trace(a) / 3.0)[..., None, None] * jnp.eye(3, dtype=a.dtype)


def ddot(a: Mat, b: Mat):
    """a : b = sum_ab a_ab b_ab."""
    return jnp.sum(a * b, axis=(-2, -1))


def det3(a: Mat):
    return (a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
            - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
            + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]))


def adjugate3(a: Mat) -> Mat:
    """Transpose of the cofactor matrix: a @ adj(a) = det(a) I."""
    c = lambda i, j, k, l: a[..., i, j] * a[..., k, l] - a[..., i, l] * a[..., k, j]
    rows = [[c(1, 1, 2, 2), -c(0, 1, 2, 2), c(0, 1, 1, 2)],
            [-c(1, 0, 2, 2), c(0, 0, 2, 2), -c(0, 0, 1, 2)],
            [c(1, 0, 2, 1), -c(0, 0, 2, 1), c(0, 0, 1, 1)]]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _largest_eigenvalue_value(a: Mat):
    # Trigonometric solution of the characteristic cubic (Smith 1961).
    q = trace(a) / 3.0
    b = a - q[..., None, None] * jnp.eye(3, dtype=a.dtype)
    p2 = jnp.sum(b * b, axis=(-2, -1)) / 6.0
    scale = jnp.maximum(jnp.max(jnp.abs(a), axis=(-2, -1)), jnp.finfo(a.dtype).tiny)
    iso = p2 <= (jnp.finfo(a.dtype).eps * scale) ** 2
    p = jnp.sqrt(jnp.where(iso, 1.0, p2))
    r = jnp.where(iso, 0.0, det3(b) / (2.0 * p * p * p))
    phi = jnp.arccos(jnp.clip(r, -1.0, 1.0)) / 3.0
    return jnp.where(iso, q, q + 2.0 * p * jnp.cos(phi))


def _unit(v, fallback):
    n = jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))
    ok = n > 0
    return jnp.where(ok, v / jnp.where(ok, n, 1.0), fallback)


def _eigenvector(a: Mat, lam):
    """A unit eigenvector of symmetric ``a`` for eigenvalue ``lam`` (any one if degenerate)."""
    m = a - lam[..., None, None] * jnp.eye(3, dtype=a.dtype)
    r0, r1, r2 = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    crosses = jnp.stack([jnp.cross(r0, r1), jnp.cross(r0, r2), jnp.cross(r1, r2)], axis=-2)
    cn = jnp.sum(crosses * crosses, axis=-1)
    best = jnp.take_along_axis(crosses, jnp.argmax(cn, axis=-1)[..., None, None], axis=-2)[..., 0, :]
    scale = jnp.maximum(jnp.max(jnp.abs(a), axis=(-2, -1)), jnp.finfo(a.dtype).tiny)
    # The trigonometric eigenvalues carry errors ~ sqrt(eps) |a| near a degeneracy, which
    # leave cross products of ~ sqrt(eps) |a|^2 of noise: treat gaps products below 100x
    # that as degenerate (rank 1), where any vector of the eigenplane is right.
    tol = (jnp.sqrt(jnp.finfo(a.dtype).eps) * scale) ** 2
    rank2 = jnp.max(cn, axis=-1) > (100.0 * jnp.sqrt(jnp.finfo(a.dtype).eps) * scale * scale) ** 2
    # rank <= 1: the eigenspace is the plane orthogonal to the largest row
    rows = jnp.stack([r0, r1, r2], axis=-2)
    rn = jnp.sum(rows * rows, axis=-1)
    big = jnp.take_along_axis(rows, jnp.argmax(rn, axis=-1)[..., None, None], axis=-2)[..., 0, :]
    ex = jnp.zeros_like(big).at[..., 0].set(1.0)
    ey = jnp.zeros_like(big).at[..., 1].set(1.0)
    axis = jnp.where(jnp.abs(big[..., :1]) <= jnp.abs(big[..., 1:2]), ex, ey)
    ortho = _unit(jnp.cross(big, axis), ex)
    v_rank1 = jnp.where((jnp.max(rn, axis=-1) > tol)[..., None], ortho, ex)
    return jnp.where(rank2[..., None], _unit(best, ex), v_rank1)


@jax.custom_jvp
def largest_eigenvalue(a: Mat):
    """Largest eigenvalue of symmetric 3x3 matrices.

    Derivative d lambda = v^T (da) v with v its unit eigenvector (Hellmann-Feynman),
    finite everywhere; where the largest eigenvalue is degenerate it is one
    element of the subdifferential (e.g. tr(da)/3-like for a pure pressure).
    """
    return _largest_eigenvalue_value(a)


@largest_eigenvalue.defjvp
def _largest_eigenvalue_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    lam = _largest_eigenvalue_value(a)
    v = _eigenvector(a, lam)
    return lam, jnp.einsum("...a,...ab,...b->...", v, sym(da), v)


def positive_part(a: Mat) -> Mat:
    """Spectral positive part sum_k max(lambda_k, 0) v_k v_k^T of symmetric ``a``.

    Used only by the artificial stress, a numerical regulariser: it is
    evaluated on ``stop_gradient(a)`` (eigenvector derivatives are singular
    at degenerate eigenvalues), so gradients do not flow through it.  A
    batched LAPACK ``eigh``: it roughly triples the cost of a solid RHS (see
    BENCHMARKS.md); an analytic version tried here produced a non-finite
    stress at the first contact of the rings test and was withdrawn.
    """
    a = jax.lax.stop_gradient(sym(a))
    w, v = jnp.linalg.eigh(a)
    return jnp.einsum("...ak,...k,...bk->...ab", v, jnp.maximum(w, 0.0), v)
