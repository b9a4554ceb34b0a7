"""Sedov-Taylor similarity solution of a point explosion (3-D, ideal gas).

With R = xi0 (E t^2 / rho0)^(1/5), delta = 2/5 and xi = r/R, write
u = dR/dt U(xi), rho = rho0 G(xi), p = rho0 (dR/dt)^2 P(xi).  The Euler
equations become three linear ODEs in (G', U', P'):

    (U - xi) G' + G U'             = -2 G U / xi
    (U - xi) U' + P'/G             = -(delta - 1)/delta U
    -gamma (U - xi) G'/G + (U - xi) P'/P = -2 (delta - 1)/delta

integrated inward from the strong-shock values at xi = 1
(U = P = 2/(gamma+1), G = (gamma+1)/(gamma-1)).  Energy conservation fixes

    xi0 = [4 pi delta^2 I]^(-1/5),   I = int_0^1 (G U^2/2 + P/(gamma-1)) xi^2 dxi.

Published values: xi0 = 1.15167 (gamma = 5/3; Kim & Ostriker 2015) and
1.0312 (gamma = 1.4; miluphcuda's test_cases/sedov/sedovAnalytical.py).
"""

from __future__ import annotations

import numpy as np


def profile(gamma: float, n: int = 20000, xi_min: float = 1e-4):
    delta = 0.4
    k = (delta - 1.0) / delta

    def rhs(xi, y):
        G, U, P = y
        w = U - xi
        A = np.array([[w, G, 0.0], [0.0, w, 1.0 / G], [-gamma * w / G, 0.0, w / P]])
        b = np.array([-2.0 * G * U / xi, -k * U, -2.0 * k])
        return np.linalg.solve(A, b)

    xs = np.geomspace(1.0, xi_min, n)
    y = np.array([(gamma + 1) / (gamma - 1), 2 / (gamma + 1), 2 / (gamma + 1)])
    ys = [y]
    for a, b in zip(xs[:-1], xs[1:]):
        h = b - a
        k1 = rhs(a, y)
        k2 = rhs(a + h / 2, y + h / 2 * k1)
        k3 = rhs(a + h / 2, y + h / 2 * k2)
        k4 = rhs(b, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ys.append(y)
    ys = np.array(ys)
    return xs[::-1], ys[::-1, 0], ys[::-1, 1], ys[::-1, 2]


def xi0(gamma: float) -> float:
    xi, G, U, P = profile(gamma)
    integrand = (0.5 * G * U**2 + P / (gamma - 1)) * xi**2
    integral = np.sum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(xi))
    return float((4 * np.pi * 0.4**2 * integral) ** (-0.2))


def shock_radius(E: float, rho0: float, t: float, gamma: float) -> float:
    return xi0(gamma) * (E * t * t / rho0) ** 0.2
