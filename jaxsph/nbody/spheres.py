"""Hard spheres for the N-body phase (pkdgrav's particles): the state pytree,
its validation and its conserved quantities (SI units).

Each body is a uniform solid sphere: mass m [kg], radius r [m], position x [m],
velocity v [m/s] and spin (angular velocity) w [rad/s]; its moment of inertia
is I = (2/5) m r^2.  ``alive`` is False for a slot whose body has merged into
another (static shapes: the slot stays, with zero mass).  ``aside`` marks a
body set aside as escaping (unbound from the largest remnant's clump and
receding): it drifts in a straight line and takes no part in gravity, collides
only with other aside bodies, and stays in the outputs.
``origin`` is the index of the SPH particle (or handoff fragment) the slot
started as.

Snapshots: :func:`write_spheres` and :func:`read_spheres` (schema in :mod:`jaxsph.io`).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxsph import __version__, io

INERTIA = 0.4  # I = INERTIA m r^2 for a uniform sphere


class Spheres(eqx.Module):
    x: Float[Array, "n 3"]
    v: Float[Array, "n 3"]
    m: Float[Array, " n"]
    r: Float[Array, " n"]
    w: Float[Array, "n 3"]
    alive: Bool[Array, " n"]
    aside: Bool[Array, " n"]
    origin: Int[Array, " n"]

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def active(self) -> Bool[Array, " n"]:
        """Bodies that feel gravity and collide."""
        return self.alive & ~self.aside


def make_spheres(x, v, m, r, w=None, *, alive=None, aside=None, origin=None, dtype=None) -> Spheres:
    """Build and validate a sphere state from array-likes (errors name the field)."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"spheres: 'x' must have shape (n, 3), got {x.shape}")
    n = x.shape[0]

    def vec(name, a):
        a = np.zeros((n, 3)) if a is None else np.asarray(a, np.float64)
        if a.shape != (n, 3):
            raise ValueError(f"spheres: {name!r} must have shape ({n}, 3), got {a.shape}")
        return a

    def sca(name, a):
        a = np.asarray(a, np.float64)
        if a.shape != (n,):
            raise ValueError(f"spheres: {name!r} must have shape ({n},), got {a.shape}")
        return a

    v, w = vec("v", v), vec("w", w)
    m, r = sca("m", m), sca("r", r)
    alive = np.ones(n, bool) if alive is None else np.asarray(alive, bool)
    aside = np.zeros(n, bool) if aside is None else np.asarray(aside, bool)
    origin = np.arange(n) if origin is None else np.asarray(origin)
    for name, a in (("x", x), ("v", v), ("w", w), ("m", m), ("r", r)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"spheres: {name!r} has non-finite values (first at index "
                             f"{int(np.argwhere(~np.isfinite(a))[0][0])})")
    for name, a in (("m", m), ("r", r)):
        bad = alive & ~(a > 0)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"spheres: {name!r} must be > 0 for every live body; body {i} has {a[i]!r} "
                             f"({int(bad.sum())} such bodies)")
    dt = jnp.zeros((), dtype or float).dtype
    return Spheres(x=to_device(x, dt), v=to_device(v, dt), m=to_device(np.where(alive, m, 0.0), dt),
                   r=to_device(np.where(alive, r, 0.0), dt), w=to_device(w, dt), alive=to_device(alive),
                   aside=to_device(aside & alive), origin=to_device(origin, np.int32))


def to_device(a, dtype=None) -> Array:
    """A host array on the device, converted in numpy.  Not ``jnp.asarray``: for a numpy input it
    compiles a copy program per new shape (JAX 0.10), and XLA:CPU keeps each one, about 1.4 MiB of
    resident memory apiece (200 shapes: +274 MiB; ``jax.device_put``: +0).  The N-body phase's
    host-side steps meet a new body count at every output and compaction, and every member of a
    sweep has its own counts."""
    return jax.device_put(np.asarray(a, dtype))


def radius_from_mass(m, rho):
    """Equal-volume sphere: r = (3 m / (4 pi rho))^(1/3) [m]."""
    return (3.0 * np.asarray(m) / (4.0 * np.pi * np.asarray(rho))) ** (1.0 / 3.0)


SLOTS_MIN = 64  # the smallest slot count
SLOTS_STEPS_PER_DOUBLING = 4  # slot counts grow by 2^(1/4): at most 19 % empty slots beyond the fill


def slots_for(n: int) -> int:
    """The slot count that holds ``n`` bodies: the next of a fixed ladder 64 x 2^(k/4), rounded up to a
    multiple of 8.  Every compiled program of the N-body phase is specialised to its slot count; a
    ladder shared by every run lets runs of similar size (the members of a sweep) and the compactions
    of one run reuse the programs instead of compiling one per body count."""
    if n <= SLOTS_MIN:
        return SLOTS_MIN
    k = int(np.ceil(SLOTS_STEPS_PER_DOUBLING * np.log2(n / SLOTS_MIN) - 1e-9))
    size = int(-(-SLOTS_MIN * 2.0 ** (k / SLOTS_STEPS_PER_DOUBLING) // 8) * 8)
    return max(size, -(-n // 8) * 8)


def pad(s: Spheres, n: int) -> Spheres:
    """``s`` with empty slots appended up to ``n`` (dead: zero mass and radius, not alive, origin -1),
    placed on the last body so that no bounding box grows.

    Host-side, between compiled segments: the copy is made in numpy, since an eager JAX
    concatenation compiles a program for every new body count (see :func:`to_device`)."""
    extra = n - s.n
    if extra < 0:
        raise ValueError(f"spheres: cannot pad {s.n} bodies to {n} slots")
    if extra == 0:
        return s

    def grow(a, fill):
        a = np.asarray(a)
        return to_device(np.concatenate([a, np.broadcast_to(np.asarray(fill, a.dtype), (extra,) + a.shape[1:])]))

    last = np.asarray(s.x)[-1] if s.n else np.zeros(3, s.x.dtype)
    return Spheres(x=grow(s.x, last), v=grow(s.v, 0.0), m=grow(s.m, 0.0), r=grow(s.r, 0.0), w=grow(s.w, 0.0),
                   alive=grow(s.alive, False), aside=grow(s.aside, False), origin=grow(s.origin, -1))


def select(s: Spheres, keep) -> Spheres:
    """The bodies where ``keep`` (host-side compaction between compiled segments; indexed in numpy,
    as :func:`pad` copies, so that a new body count compiles nothing)."""
    keep = np.asarray(keep, bool)
    if not keep.any():  # the driver asks for none at most checks: no copy of the whole state to the host
        return dataclasses.replace(s, **{f.name: to_device(np.zeros((0,) + a.shape[1:], a.dtype))
                                         for f in dataclasses.fields(s) for a in (getattr(s, f.name),)})
    return dataclasses.replace(s, **{f.name: to_device(np.asarray(getattr(s, f.name))[keep])
                                     for f in dataclasses.fields(s)})


def momentum(s: Spheres, mask=None) -> Float[Array, "3"]:
    mask = s.alive if mask is None else mask
    return jnp.sum(jnp.where(mask[:, None], s.m[:, None] * s.v, 0.0), axis=0)


def angular_momentum(s: Spheres, mask=None) -> Float[Array, "3"]:
    """Orbital plus spin angular momentum about the origin [kg m^2/s]."""
    mask = s.alive if mask is None else mask
    L = s.m[:, None] * jnp.cross(s.x, s.v) + INERTIA * (s.m * s.r**2)[:, None] * s.w
    return jnp.sum(jnp.where(mask[:, None], L, 0.0), axis=0)


def kinetic_energy(s: Spheres, mask=None) -> Float[Array, ""]:
    """Translational plus spin kinetic energy [J]."""
    mask = s.alive if mask is None else mask
    e = 0.5 * s.m * jnp.sum(s.v * s.v, 1) + 0.5 * INERTIA * s.m * s.r**2 * jnp.sum(s.w * s.w, 1)
    return jnp.sum(jnp.where(mask, e, 0.0))


# -- sphere snapshots (HDF5) ---------------------------------------------------------------

SPHERES_REQUIRED = ("x", "v", "m", "radius")


def write_spheres(path: str, s, t: float, step: int = 0, *, config: str = "", attrs: dict | None = None,
                  extra: dict | None = None) -> str:
    """Write a :class:`jaxsph.nbody.spheres.Spheres` atomically (schema in :mod:`jaxsph.io`'s docstring);
    ``extra`` maps further dataset names to arrays (one row per body)."""

    def fill(f):
        for name, a in (("x", s.x), ("v", s.v), ("m", s.m), ("radius", s.r), ("spin", s.w),
                        ("alive", s.alive), ("aside", s.aside), ("origin", s.origin), *(extra or {}).items()):
            f.create_dataset(name, data=np.asarray(a), compression="gzip", compression_opts=4)
        f.attrs.update({"time": float(t), "step": int(step), "code": "jaxsph", "version": __version__,
                        "config": config, "units": "SI", "kind": "spheres"})
        for k, v in (attrs or {}).items():
            f.attrs[k] = v

    return io.atomic_h5(path, fill)


def read_spheres(path: str, dtype=None):
    """Read a sphere snapshot: (Spheres, attrs).  Missing fields or bad values raise ValueError."""
    with io.open_h5(path) as f:
        missing = [k for k in SPHERES_REQUIRED if k not in f]
        if missing:
            raise ValueError(f"sphere snapshot {path}: missing datasets {missing} (need {list(SPHERES_REQUIRED)}; "
                             f"has {sorted(f.keys())})")
        get = lambda k, default=None: np.asarray(f[k][...]) if k in f else default
        try:
            s = make_spheres(get("x"), get("v"), get("m"), get("radius"), get("spin"), alive=get("alive"),
                             aside=get("aside"), origin=get("origin"), dtype=dtype)
        except ValueError as e:
            raise ValueError(f"sphere snapshot {path}: {e}") from None
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return s, attrs
