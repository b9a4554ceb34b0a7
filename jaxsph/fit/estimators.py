"""Gradients of the *smoothed* objective, for losses whose pathwise gradient is meaningless.

Past ~0.1 s of a km-scale impact (about half a sound-crossing time) the
Benz & Asphaug damage dynamics are chaotic at the resolutions a fit can
afford (BENCHMARKS.md, "Gradients through the fragmentation phase"): the
loss is a smooth trend plus a rough, deterministic ripple, and reverse mode
returns the ripple's derivative (1e4-1e15) rather than the trend's.  This is
the failure Metz et al. (2021, "Gradients are not all you need") describe for
chaotic unrolled systems, and their remedy is used here: differentiate a
*smoothed* loss, the loss averaged over a neighbourhood of theta, whose
gradient exists whatever the ripple is.  The estimator is antithetic and
orthogonal (Choromanski et al. 2018, "Structured evolution with compact
architectures"): ``n`` directions u_i, orthonormal (n <= d; blocks of d
otherwise), each of the fixed length sqrt(d) (the typical length of a
Gaussian sample, so the perturbations have the second moment of
sigma N(0, I_d)),

    g = (1 / n) sum_i [L(theta + sigma u_i) - L(theta - sigma u_i)] / (2 sigma) u_i.

Averaged over the random rotation this is the gradient of L averaged over
the ball of radius sigma sqrt(d) (a close relative of the Gaussian smoothing
E[L(theta + sigma eps)], which chi-distributed lengths would give, at the
price of more variance).  With n = d it is a central difference of step
sigma sqrt(d) along a random rotation of the axes: exact for a quadratic
loss.  In one dimension it is the plain central difference of step sigma
and the rotation does nothing; in more, a fresh rotation every iteration
(``jax.random.fold_in`` of the iteration into the key) keeps the optimiser
from riding one fixed ripple.  Cost: 2n + 1 loss evaluations per
gradient (the centre is evaluated for the reported loss), no reverse pass.
``sigma`` is in the optimisation variables theta (ln p for log parameters, so
0.2 is a +-20 % perturbation); it sets the scale below which structure of the
loss is averaged away, so it must exceed the ripple and stay below the
distance to the optimum one wants to resolve.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def directions(key, d: int, n: int, dtype=jnp.float64) -> Float[Array, "n d"]:
    """``n`` search directions in R^d: orthonormal in blocks of d, each of length sqrt(d)."""
    if d < 1 or n < 1:
        raise ValueError(f"directions: need d >= 1 and n >= 1, got d = {d}, n = {n}")
    blocks = []
    for k in jax.random.split(key, -(-n // d)):
        q, r = jnp.linalg.qr(jax.random.normal(k, (d, d), dtype))
        # the sign fix makes q Haar-distributed (QR alone is biased)
        blocks.append((q * jnp.sign(jnp.diag(r))[None, :]).T)
    return jnp.concatenate(blocks)[:n] * jnp.sqrt(jnp.asarray(d, dtype))


def points(theta: Float[Array, " d"], u: Float[Array, "n d"], sigma: float) -> Float[Array, "m d"]:
    """The 2n + 1 evaluation points: theta, then theta + sigma u_i, then theta - sigma u_i."""
    return jnp.concatenate([theta[None, :], theta[None, :] + sigma * u, theta[None, :] - sigma * u])


def estimate(values: Float[Array, " m"], u: Float[Array, "n d"], sigma: float) -> Float[Array, " d"]:
    """g from the loss at :func:`points` (module docstring)."""
    n = u.shape[0]
    diff = (values[1:n + 1] - values[n + 1:]) / (2.0 * sigma)
    return jnp.sum(diff[:, None] * u, axis=0) / n


def value_and_grad(fun, sigma: float, n: int):
    """``(theta, key) -> ((fun(theta), aux), g, (values, auxes))``: g the smoothed-gradient
    estimate, and the loss and aux at every :func:`points` row (to check each run).

    ``fun(theta) -> (value, aux)`` as for ``jax.value_and_grad(..., has_aux=True)``;
    the 2n + 1 evaluations run one after another in one ``lax.map`` (on a CPU,
    vmapping chaotic SPH runs was slower than running them in turn)."""
    if not sigma > 0:
        raise ValueError(f"sigma = {sigma!r}: the smoothing scale must be > 0")

    def vg(theta, key):
        u = directions(key, theta.shape[0], n, theta.dtype)
        vals, aux = jax.lax.map(fun, points(theta, u, sigma))
        g = estimate(vals, u, sigma)
        return (vals[0], jax.tree.map(lambda a: a[0], aux)), g, (vals, aux)

    return vg


def directional_check(fun, sigma: float):
    """``(theta, g, key) -> (g . u, dL/du, (values, auxes))``: a gradient check along one random direction.

    u is :func:`directions` (one, of length sqrt(d)) and dL/du the central
    difference [L(theta + sigma u) - L(theta - sigma u)] / (2 sigma), i.e. the
    directional derivative of the loss smoothed over the segment of half-length
    sigma sqrt(d) along u.  Where reverse mode differentiates the trend the two
    agree to O(sigma^2) (exactly for a quadratic loss); past the onset of chaos
    reverse mode returns the ripple's derivative and they disagree by orders of
    magnitude (BENCHMARKS.md).  Two runs; ``values`` are L(theta + sigma u),
    L(theta - sigma u) and ``auxes`` their aux, to check that each completed."""
    if not sigma > 0:
        raise ValueError(f"sigma = {sigma!r}: the check's step must be > 0")

    def check(theta, g, key):
        u = directions(key, theta.shape[0], 1, theta.dtype)
        vals, aux = jax.lax.map(fun, points(theta, u, sigma)[1:])
        return jnp.dot(g, u[0]), (vals[0] - vals[1]) / (2.0 * sigma), (vals, aux)

    return check


def disagreement(ad, fd) -> float:
    """|ad - fd| / max(|ad|, |fd|), 0 when both vanish: 0 for agreement, up to 2 for opposite signs."""
    scale = max(abs(ad), abs(fd))
    return abs(ad - fd) / scale if scale > 0 else 0.0


__all__ = ["directions", "points", "estimate", "value_and_grad", "directional_check", "disagreement"]
