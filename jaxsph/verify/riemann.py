"""Exact solution of the 1-D Riemann problem for an ideal gas (Toro 2009, ch. 4).

Used as the reference for the Sod shock tube.  Newton iteration on the
pressure function for the star pressure, then self-similar sampling.
"""

from __future__ import annotations

import numpy as np


def _f(p, rho, pk, ck, gamma):
    """Toro's f_K(p) and its derivative for one side."""
    if p > pk:  # shock
        A = 2.0 / ((gamma + 1.0) * rho)
        B = (gamma - 1.0) / (gamma + 1.0) * pk
        q = np.sqrt(A / (p + B))
        return (p - pk) * q, q * (1.0 - 0.5 * (p - pk) / (p + B))
    # rarefaction
    pr = p / pk
    f = 2.0 * ck / (gamma - 1.0) * (pr ** ((gamma - 1.0) / (2.0 * gamma)) - 1.0)
    df = 1.0 / (rho * ck) * pr ** (-(gamma + 1.0) / (2.0 * gamma))
    return f, df


def star_state(rhoL, uL, pL, rhoR, uR, pR, gamma):
    """(p*, u*) of the exact solution."""
    cL, cR = np.sqrt(gamma * pL / rhoL), np.sqrt(gamma * pR / rhoR)
    p = max(1e-12, 0.5 * (pL + pR))
    for _ in range(100):
        fL, dL = _f(p, rhoL, pL, cL, gamma)
        fR, dR = _f(p, rhoR, pR, cR, gamma)
        dp = (fL + fR + uR - uL) / (dL + dR)
        p_new = max(1e-12, p - dp)
        if abs(p_new - p) < 1e-14 * (p_new + p):
            p = p_new
            break
        p = p_new
    fL, _ = _f(p, rhoL, pL, cL, gamma)
    fR, _ = _f(p, rhoR, pR, cR, gamma)
    return p, 0.5 * (uL + uR) + 0.5 * (fR - fL)


def sample(xi, rhoL, uL, pL, rhoR, uR, pR, gamma):
    """Density, velocity, pressure at similarity coordinates xi = (x - x0)/t."""
    xi = np.asarray(xi, np.float64)
    ps, us = star_state(rhoL, uL, pL, rhoR, uR, pR, gamma)
    g = gamma
    cL, cR = np.sqrt(g * pL / rhoL), np.sqrt(g * pR / rhoR)
    rho = np.empty_like(xi)
    u = np.empty_like(xi)
    p = np.empty_like(xi)
    gm = (g - 1.0) / (g + 1.0)
    for k, s in enumerate(xi.ravel()):
        if s <= us:  # left of contact
            if ps > pL:
                sL = uL - cL * np.sqrt((g + 1) / (2 * g) * ps / pL + (g - 1) / (2 * g))
                if s <= sL:
                    r, v, q = rhoL, uL, pL
                else:
                    r, v, q = rhoL * (ps / pL + gm) / (gm * ps / pL + 1), us, ps
            else:
                head = uL - cL
                cs = cL * (ps / pL) ** ((g - 1) / (2 * g))
                tail = us - cs
                if s <= head:
                    r, v, q = rhoL, uL, pL
                elif s >= tail:
                    r, v, q = rhoL * (ps / pL) ** (1 / g), us, ps
                else:
                    v = 2 / (g + 1) * (cL + (g - 1) / 2 * uL + s)
                    c = 2 / (g + 1) * (cL + (g - 1) / 2 * (uL - s))
                    r = rhoL * (c / cL) ** (2 / (g - 1))
                    q = pL * (c / cL) ** (2 * g / (g - 1))
        else:
            if ps > pR:
                sR = uR + cR * np.sqrt((g + 1) / (2 * g) * ps / pR + (g - 1) / (2 * g))
                if s >= sR:
                    r, v, q = rhoR, uR, pR
                else:
                    r, v, q = rhoR * (ps / pR + gm) / (gm * ps / pR + 1), us, ps
            else:
                head = uR + cR
                cs = cR * (ps / pR) ** ((g - 1) / (2 * g))
                tail = us + cs
                if s >= head:
                    r, v, q = rhoR, uR, pR
                elif s <= tail:
                    r, v, q = rhoR * (ps / pR) ** (1 / g), us, ps
                else:
                    v = 2 / (g + 1) * (-cR + (g - 1) / 2 * uR + s)
                    c = 2 / (g + 1) * (cR - (g - 1) / 2 * (uR - s))
                    r = rhoR * (c / cR) ** (2 / (g - 1))
                    q = pR * (c / cR) ** (2 * g / (g - 1))
        rho.flat[k], u.flat[k], p.flat[k] = r, v, q
    return rho, u, p
