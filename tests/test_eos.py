"""Equations of state: zero pressure at reference, branch continuity, c^2 > 0, hand values;
Tillotson tension cut, Mie-Grueneisen, tabulated EOS and its file format."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.materials.eos import IdealGas, MieGruneisen, Murnaghan, Tabulated, Tillotson, read_table, write_table
from jaxsph.materials.library import available, eos_from_dict, material

DATA = pathlib.Path(__file__).parent / "data"
TILLOTSON_MATERIALS = ["basalt", "ice", "granite"]
MIE_GRUNEISEN_MATERIALS = ["aluminium_6061", "iron", "pmma", "nylon"]

BASALT = material("basalt").eos


@pytest.mark.parametrize("name", ["basalt", "ice", "granite"])
def test_zero_pressure_at_reference_state(name):
    eos = material(name).eos
    assert float(eos.pressure(jnp.asarray(eos.rho0), jnp.asarray(0.0))) == 0.0


def test_murnaghan_reference_and_sound_speed():
    eos = Murnaghan(rho0=1000.0, bulk_modulus=2e9, n=4.0)
    assert float(eos.pressure(jnp.asarray(1000.0), jnp.asarray(0.0))) == 0.0
    rho = jnp.asarray(1100.0)
    _, c = eos.pressure_and_sound_speed(rho, jnp.asarray(0.0))
    assert float(c) ** 2 == pytest.approx(2e9 / 1000.0 * 1.1**3, rel=1e-12)


def test_ideal_gas_sound_speed_by_autodiff():
    eos = IdealGas(gamma=1.4)
    p, c = eos.pressure_and_sound_speed(jnp.asarray(0.125), jnp.asarray(2.0))
    assert float(p) == pytest.approx(0.1, rel=1e-14)
    assert float(c) ** 2 == pytest.approx(1.4 * 0.4 * 2.0, rel=1e-14)


def test_tillotson_values_computed_by_hand():
    # compressed: rho = 3000, u = 1e6 -> eta = 10/9, mu = 1/9, omega = 1 + 1e6/(4.87e8 (10/9)^2) = 1.0016632
    # P = (0.5 + 1.5/omega) 3e9 + 2.67e10/9 + 2.67e10/81 = 5.99253e9 + 2.96667e9 + 3.29630e8
    assert float(BASALT.pressure(jnp.asarray(3000.0), jnp.asarray(1e6))) == pytest.approx(9.28883e9, rel=1e-5)
    # expanded hot: rho = 2000, u = 3e7 (> E_cv) -> z = 0.35, omega = 1.112269
    # P = 3e10 + (8.0916e10 - 2.67e10 * 0.259259 * e^-1.75) e^-0.6125 = 7.32039e10
    assert float(BASALT.pressure(jnp.asarray(2000.0), jnp.asarray(3e7))) == pytest.approx(7.32039e10, rel=1e-5)
    # the tension cut: eta = 0.741 <= rho_limit = 0.9, where the branch pressure is tension:
    # P_c = (0.5 + 1.5/omega) 2e8 + 2.67e10 (-0.259259) + 2.67e10 (0.067215) = -4.73e9 -> 0
    assert float(BASALT.uncut_pressure(jnp.asarray(2000.0), jnp.asarray(1e5))) == pytest.approx(-4.73e9, rel=1e-3)
    assert float(BASALT.pressure(jnp.asarray(2000.0), jnp.asarray(1e5))) == 0.0


def test_tillotson_continuous_across_branches():
    eos = Tillotson(**{k: getattr(BASALT, k) for k in ("rho0", "A", "B", "a", "b", "alpha", "beta", "E0", "E_iv",
                                                          "E_cv")}, rho_limit=0.0)
    P = lambda r, u: float(eos.pressure(jnp.asarray(r), jnp.asarray(u)))
    eps = 1e-6
    for rho in (1800.0, 2400.0, 2650.0):  # expanded states cross E_iv and E_cv
        for u in (eos.E_iv, eos.E_cv):
            lo, hi = P(rho, u * (1 - eps)), P(rho, u * (1 + eps))
            assert lo == pytest.approx(hi, rel=1e-4, abs=1e3)
    for u in (1e6, 1e7, 3e7):  # across eta = 1
        assert P(2700 * (1 - eps), u) == pytest.approx(P(2700 * (1 + eps), u), rel=1e-4, abs=1e3)


@pytest.mark.parametrize("name", ["basalt", "ice", "granite"])
def test_sound_speed_real_and_matches_finite_differences(name):
    eos = material(name).eos
    rho = jnp.linspace(0.5, 2.0, 31)[:, None] * eos.rho0
    u = jnp.geomspace(1e2, 1e9, 29)[None, :]
    rho, u = jnp.broadcast_arrays(rho, u)
    p, c = eos.pressure_and_sound_speed(rho, u)
    assert np.all(np.isfinite(np.asarray(c))) and np.all(np.asarray(c) > 0)
    # c^2 = dP/drho + P/rho^2 dP/du, against central differences at a smooth compressed state
    r0, u0 = 1.2 * eos.rho0, 0.5 * eos.E_iv
    d = 1e-6
    f = lambda r, e: float(eos.pressure(jnp.asarray(r), jnp.asarray(e)))
    dpr = (f(r0 * (1 + d), u0) - f(r0 * (1 - d), u0)) / (2 * d * r0)
    dpu = (f(r0, u0 * (1 + d)) - f(r0, u0 * (1 - d))) / (2 * d * u0)
    c2 = dpr + f(r0, u0) / r0**2 * dpu
    _, c0 = eos.pressure_and_sound_speed(jnp.asarray(r0), jnp.asarray(u0))
    assert float(c0) ** 2 == pytest.approx(c2, rel=1e-6)


def test_library_and_bad_keys():
    assert {"basalt", "ice", "granite"} <= set(available())
    with pytest.raises(ValueError, match="'obsidian' is not in the library"):
        material("obsidian")
    with pytest.raises(ValueError, match="eos.Q"):
        material("basalt", eos={"Q": 1.0})
    with pytest.raises(ValueError, match="unknown EOS"):
        material("basalt", eos={"kind": "aneos"})
    with pytest.raises(ValueError, match="'bulk_modulus'"):
        Murnaghan(rho0=1.0, bulk_modulus=-1.0)
    m = material("basalt", eos={"A": 2.0e10})
    assert m.eos.A == 2.0e10 and m.eos.B == 2.67e10


def test_weibull_k_is_per_cubic_metre():
    assert material("basalt").fracture["weibull_k"] == 4.0e35  # BA99: 4e29 cm^-3 = 4e35 m^-3


# ---------------------------------------------------------------------------
# Tillotson tension cut (issue 14)


def _miluphcuda_cut(eos, rho, u):
    """The former cut (miluphcuda pressure.cu): P = 0 for eta < rho_limit and u < E_cv, any sign."""
    return jnp.where((rho / eos.rho0 < eos.rho_limit) & (u < eos.E_cv), 0.0, eos.uncut_pressure(rho, u))


def _line_jumps(pressure, eos, n):
    """Largest |P(a) - P(b)| between neighbouring points of lines through rho in [0.1, 3] rho0,
    u in [0, 1e8] J/kg: n intervals along each line; lines along rho at 201 values of u (step
    5e5 J/kg, which includes u = 3e6 and 0), lines along u at 59 values of rho (step 0.05 rho0,
    which includes 0.9 and 1.0 rho0).  Returns the per-line maxima (Pa) for both directions."""
    r_fine = jnp.linspace(0.1, 3.0, n + 1) * eos.rho0
    u_fine = jnp.linspace(0.0, 1e8, n + 1)
    r_lines = jnp.linspace(0.1, 3.0, 59) * eos.rho0
    u_lines = jnp.linspace(0.0, 1e8, 201)
    f = jax.jit(lambda e, r, u: pressure(e, r, u))
    along_rho = jnp.abs(jnp.diff(f(eos, r_fine[:, None], u_lines[None, :]), axis=0)).max(axis=0)
    along_u = jnp.abs(jnp.diff(f(eos, r_lines[:, None], u_fine[None, :]), axis=1)).max(axis=1)
    return np.asarray(along_rho), np.asarray(along_u)


def _refinement_ratios(pressure, eos, levels=(500, 1000, 2000)):
    """Worst (largest) ratio, over lines and over successive halvings of the spacing, of the
    per-line largest neighbour jump (max norm along each line)."""
    jumps = [_line_jumps(pressure, eos, n) for n in levels]
    worst = 0.0
    for k in range(len(levels) - 1):
        for d in range(2):
            coarse, fine = jumps[k][d], jumps[k + 1][d]
            worst = max(worst, float(np.max(fine / np.maximum(coarse, 1e-300))))
    return worst


@pytest.mark.parametrize("name", TILLOTSON_MATERIALS)
def test_tillotson_pressure_continuous_under_refinement(name):
    # Norm: on each grid line, the max over neighbouring points of |Delta P| (max norm of the
    # first difference).  If P is Lipschitz along the line (continuous, piecewise smooth, with
    # kinks allowed) that max is <= L h, so halving h halves it: the ratio tends to 0.5, up to
    # O(h) from the slope varying across a cell (measured: <= 0.506 for all three materials).  A
    # jump J in P keeps the max >= J at every level, and the ratio goes to 1 once L h < J.
    # Tolerance 0.6 sits between the two; the old miluphcuda cut gives 1.000 (checked below, so
    # the test is not vacuous).
    eos = material(name).eos
    assert _refinement_ratios(lambda e, r, u: e.pressure(r, u), eos) < 0.6
    assert _refinement_ratios(_miluphcuda_cut, eos) > 0.95


def test_tillotson_former_discontinuity_now_tiny():
    # basalt, u = 3 MJ/kg: the old cut dropped P from 12.1 GPa to 0 between eta = 0.9001 and 0.8999
    eos = material("basalt").eos
    u = jnp.asarray(3e6)
    hi, lo = jnp.asarray(0.9001 * eos.rho0), jnp.asarray(0.8999 * eos.rho0)
    assert float(_miluphcuda_cut(eos, hi, u)) == pytest.approx(1.2098e10, rel=1e-4)
    assert float(_miluphcuda_cut(eos, lo, u)) == 0.0
    p_hi, p_lo = float(eos.pressure(hi, u)), float(eos.pressure(lo, u))
    # now the difference is the smooth change dP/drho * Delta rho (Delta rho = 2e-4 rho0), 7.5 MPa:
    # 6e-4 of P, against 100 % before
    dpdrho = float(jax.grad(lambda r: eos.pressure(r, u))(jnp.asarray(0.9 * eos.rho0)))
    assert abs(p_hi - p_lo) == pytest.approx(dpdrho * 2e-4 * eos.rho0, rel=1e-3)
    assert abs(p_hi - p_lo) < 1e-3 * p_hi
    # and across u = E_cv at eta = 0.85 the old cut jumped from 0 to P_e (70 GPa); now continuous
    rho = jnp.asarray(0.85 * eos.rho0)
    below, above = jnp.asarray(eos.E_cv * (1 - 1e-7)), jnp.asarray(eos.E_cv * (1 + 1e-7))
    assert float(_miluphcuda_cut(eos, rho, below)) == 0.0 and float(_miluphcuda_cut(eos, rho, above)) > 5e10
    assert float(eos.pressure(rho, below)) == pytest.approx(float(eos.pressure(rho, above)), rel=1e-5)


@pytest.mark.parametrize("name", TILLOTSON_MATERIALS)
def test_tillotson_no_tension_below_rho_limit_and_cut_only_touches_tension(name):
    eos = material(name).eos
    rho = jnp.linspace(0.1, 3.0, 581)[:, None] * eos.rho0
    u = jnp.linspace(0.0, 1e8, 401)[None, :]
    eta = np.broadcast_to(np.asarray(rho / eos.rho0), (581, 401))
    p, p_t = np.asarray(eos.pressure(rho, u)), np.asarray(eos.uncut_pressure(rho, u))
    assert np.all(p[eta <= eos.rho_limit] >= 0.0)  # where the cut applies: no tension, at any u
    assert np.array_equal(p[p_t >= 0], p_t[p_t >= 0])  # positive pressure is never cut
    full = eta >= eos.rho_limit + eos.tension_ramp + 1e-12
    assert np.array_equal(p[full], p_t[full])  # full Tillotson tension above the ramp
    ramp = (eta > eos.rho_limit + 1e-6) & (eta < eos.rho_limit + eos.tension_ramp - 1e-6) & (p_t < 0)
    assert ramp.any() and np.all((p[ramp] < 0) & (p[ramp] > p_t[ramp]))  # partial tension in the ramp


@pytest.mark.parametrize("name", TILLOTSON_MATERIALS)
def test_tillotson_sound_speed_finite_and_floored_over_the_range(name):
    eos = material(name).eos
    rho = jnp.linspace(0.1, 3.0, 291)[:, None] * eos.rho0
    u = jnp.concatenate([jnp.zeros(1), jnp.geomspace(1.0, 1e8, 200)])[None, :]
    p, c = eos.pressure_and_sound_speed(rho, u)
    floor = float(eos.sound_speed_floor())
    assert np.all(np.isfinite(np.asarray(p))) and np.all(np.isfinite(np.asarray(c)))
    assert np.all(np.asarray(c) >= floor * (1 - 1e-12))


def test_tillotson_cut_options_validated():
    kw = {k: getattr(BASALT, k) for k in ("rho0", "A", "B", "a", "b", "alpha", "beta", "E0", "E_iv", "E_cv")}
    with pytest.raises(ValueError, match="'rho_limit'"):
        Tillotson(**kw, rho_limit=1.2)
    with pytest.raises(ValueError, match="'tension_ramp'"):
        Tillotson(**kw, rho_limit=0.97, tension_ramp=0.05)
    off = Tillotson(**kw, rho_limit=0.0)  # switched off: full tension everywhere
    r, u = jnp.asarray(2000.0), jnp.asarray(1e5)
    assert float(off.pressure(r, u)) == float(off.uncut_pressure(r, u)) < 0


# ---------------------------------------------------------------------------
# Mie-Grueneisen

AL2024 = dict(rho0=2785.0, c0=5328.0, s=1.338, gamma0=2.0)


def test_mie_gruneisen_on_the_hugoniot_equals_p_h():
    eos = MieGruneisen(**AL2024)
    rho = jnp.linspace(1.0, 2.5, 16) * eos.rho0
    p_h, e_h = eos.hugoniot(rho)
    assert np.allclose(np.asarray(eos.pressure(rho, e_h)), np.asarray(p_h), rtol=1e-13, atol=0.0)


def test_mie_gruneisen_aluminium_known_numbers():
    # Rankine-Hugoniot jump conditions with Us = c0 + s up (aluminium 2024: rho0 2785, c0 5328 m/s,
    # s 1.338, gamma0 2.0): rho = rho0 Us/(Us - up), P = rho0 Us up, E = up^2/2.
    eos = MieGruneisen(**AL2024)
    for up, rho_ref, p_ref in ((1000.0, 3276.528415, 18.56481e9), (2000.0, 3712.714857, 44.58228e9)):
        us = 5328.0 + 1.338 * up
        rho = 2785.0 * us / (us - up)
        assert rho == pytest.approx(rho_ref, rel=1e-9)
        assert 2785.0 * us * up == pytest.approx(p_ref, rel=1e-6)
        p_h, e_h = eos.hugoniot(jnp.asarray(rho))
        assert float(p_h) == pytest.approx(p_ref, rel=1e-6)
        assert float(e_h) == pytest.approx(up**2 / 2, rel=1e-12)
        assert float(eos.pressure(jnp.asarray(rho), jnp.asarray(up**2 / 2))) == pytest.approx(p_ref, rel=1e-6)
    # off the Hugoniot, at u = 0 and up = 1 km/s: P = P_H - gamma0 rho0 E_H = 18.56481e9 - 2.785e9
    assert float(eos.pressure(jnp.asarray(3276.528415), jnp.asarray(0.0))) == pytest.approx(15.77981e9, rel=1e-6)
    # Steinberg's compressed form as Spheral writes it (S2 = S3 = b = 0), mu = rho/rho0 - 1:
    # P = rho0 c0^2 mu (1 + (1 - gamma0/2) mu) / (1 - (s - 1) mu)^2 + gamma0 rho0 u
    for rho, u in ((3000.0, 0.0), (3500.0, 4e5), (4500.0, 3e6)):
        mu = rho / 2785.0 - 1.0
        ref = 2785.0 * 5328.0**2 * mu * (1 + (1 - 1.0) * mu) / (1 - 0.338 * mu) ** 2 + 2.0 * 2785.0 * u
        assert float(eos.pressure(jnp.asarray(rho), jnp.asarray(u))) == pytest.approx(ref, rel=1e-12)
    # expansion, linear reference (Steinberg/Spheral): rho = 0.9 rho0, u = 1e5 J/kg
    # P = 2785 * 5328^2 * (-0.1) + 2 * 2785 * 1e5 = -7.906e9 + 5.57e8
    assert float(eos.pressure(jnp.asarray(0.9 * 2785.0), jnp.asarray(1e5))) == pytest.approx(
        -2785.0 * 5328.0**2 * 0.1 + 2.0 * 2785.0 * 1e5, rel=1e-12)


@pytest.mark.parametrize("name", MIE_GRUNEISEN_MATERIALS + ["al2024"])
def test_mie_gruneisen_sound_speed_at_reference_is_c0(name):
    eos = MieGruneisen(**AL2024) if name == "al2024" else material(name).eos
    p, c = eos.pressure_and_sound_speed(jnp.asarray(eos.rho0), jnp.asarray(0.0))
    assert float(p) == 0.0
    assert float(c) == pytest.approx(float(eos.c0), rel=1e-12)
    # P and c continuous across rho0, where the expansion branch takes over
    eps = 1e-7
    pc = [eos.pressure_and_sound_speed(jnp.asarray(eos.rho0 * (1 + d)), jnp.asarray(1e5)) for d in (-eps, eps)]
    # both branches have dP/drho = c0^2 at rho0, so P changes by c0^2 * 2 eps rho0 across it
    dp = float(pc[1][0]) - float(pc[0][0])
    assert dp == pytest.approx(float(eos.c0) ** 2 * 2 * eps * float(eos.rho0), rel=1e-3)
    assert float(pc[0][1]) == pytest.approx(float(pc[1][1]), rel=1e-5)


@pytest.mark.parametrize("name", MIE_GRUNEISEN_MATERIALS)
def test_mie_gruneisen_library_sound_speed_positive_in_documented_range(name):
    eos = material(name).eos
    eta_min, eta_max, u_max = eos.valid_range()
    rho = jnp.linspace(eta_min, eta_max, 200)[:, None] * eos.rho0
    u = jnp.linspace(0.0, u_max, 50)[None, :]
    _, c2 = eos.pressure_and_sound_speed_squared(rho, u)
    assert np.all(np.asarray(c2) > 0)


def test_mie_gruneisen_bad_parameters():
    for key in ("rho0", "c0", "s", "gamma0"):
        with pytest.raises(ValueError, match=f"'{key}'"):
            MieGruneisen(**{**AL2024, key: -1.0})
    # gamma0 = 2: c^2 = c0^2 (1 + gamma0 mu / eta^2) < 0 at u = 0 below eta = 0.732
    with pytest.raises(ValueError, match=r"c\^2 = .* <= 0 at rho/rho0 = 0\.6.*eta_min = 0\.6"):
        MieGruneisen(**AL2024, eta_min=0.6)
    with pytest.raises(ValueError, match=r"gamma0 = 4.*<= 0"):  # same, at the default eta_min = 0.8
        MieGruneisen(**{**AL2024, "gamma0": 4.0})
    with pytest.raises(ValueError, match="'eta_max'.*singularity"):  # s/(s - 1) = 3.96
        MieGruneisen(**AL2024, eta_max=4.5)
    MieGruneisen(**AL2024, eta_min=0.75)  # just above eta* = 0.732: fine
    with pytest.raises(ValueError, match="unknown parameter"):
        eos_from_dict({"kind": "mie_gruneisen", **AL2024, "S1": 1.3})


def test_mie_gruneisen_parameters_are_differentiable_and_jittable():
    def p_of(c0, gamma0):
        return MieGruneisen(rho0=2785.0, c0=c0, s=1.338, gamma0=gamma0).pressure(jnp.asarray(3000.0),
                                                                              jnp.asarray(2e5))
    g = jax.jit(jax.grad(p_of, argnums=(0, 1)))(5328.0, 2.0)  # traced parameters: check skipped
    assert all(np.isfinite(float(x)) and float(x) > 0 for x in g)
    # dP/dgamma0 = rho0 (u - E_H)
    _, e_h = MieGruneisen(**AL2024).hugoniot(jnp.asarray(3000.0))
    assert float(g[1]) == pytest.approx(2785.0 * (2e5 - float(e_h)), rel=1e-10)


# ---------------------------------------------------------------------------
# Tabulated EOS

BASALT_TABLE = DATA / "basalt_compressed_eos.txt"


def basalt_table_nodes():
    """Nodes of the shipped test table: 20 log-spaced rho in [1, 1.5] rho0, 20 u in [0, 2e7] J/kg
    (compressed basalt, where Tillotson is the single smooth branch P_c)."""
    return np.geomspace(2700.0, 4050.0, 20), np.linspace(0.0, 2.0e7, 20)


def write_basalt_table(path):
    """The generator of tests/data/basalt_compressed_eos.txt:
    python -c "import sys; sys.path.insert(0, 'tests'); import jax; jax.config.update('jax_enable_x64', True);
               import test_eos; test_eos.write_basalt_table('tests/data/basalt_compressed_eos.txt')"
    """
    rho, u = basalt_table_nodes()
    Tabulated.from_eos(material("basalt").eos, rho, u).write(
        path, digits=12, comment="Basalt Tillotson EOS (jaxsph library, Benz & Asphaug 1999 parameters),\n"
        "compressed states only: 20 log-spaced rho x 20 uniform u; c = autodiff sound speed.\n"
        "Generated by tests/test_eos.py::write_basalt_table (12 significant digits).")


def test_shipped_table_is_reproducible_and_small(tmp_path):
    assert BASALT_TABLE.stat().st_size < 50_000
    write_basalt_table(tmp_path / "t.txt")
    for a, b in zip(read_table(BASALT_TABLE), read_table(tmp_path / "t.txt")):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=0.0)


def test_table_reproduces_tillotson_within_the_bilinear_error_bound():
    # Bilinear interpolation error in a cell h_r x h_u: |f - I f| <= h_r^2/8 max|f_rr| + h_u^2/8 max|f_uu|
    # (tensor product of two 1-d linear interpolants).  The max is taken over a 5 x 5 sample of each
    # cell, times 1.25 for what the sampling misses (P and c vary smoothly on the cell scale here).
    ana = material("basalt").eos
    tab = Tabulated.from_file(BASALT_TABLE)
    rn, un = np.asarray(tab.rho), np.asarray(tab.u)
    t = np.linspace(0.0, 1.0, 5)
    r = (rn[:-1, None] + np.diff(rn)[:, None] * t[None, :]).ravel()
    e = (un[:-1, None] + np.diff(un)[:, None] * t[None, :]).ravel()
    R, E = np.meshgrid(r, e, indexing="ij")
    flat = lambda f: lambda x, y: f(x, y).reshape(())
    c_of = lambda x, y: ana.pressure_and_sound_speed(x, y)[1]
    second = {}
    for label, f in (("P", ana.pressure), ("c", c_of)):
        d_rr = jax.jit(jax.vmap(jax.grad(jax.grad(flat(f), 0), 0)))(R.ravel(), E.ravel())
        d_uu = jax.jit(jax.vmap(jax.grad(jax.grad(flat(f), 1), 1)))(R.ravel(), E.ravel())
        second[label] = (np.abs(np.asarray(d_rr)).reshape(R.shape), np.abs(np.asarray(d_uu)).reshape(R.shape))
    p_tab, c_tab = tab.pressure_and_sound_speed(jnp.asarray(R), jnp.asarray(E))
    p_ana, c_ana = ana.pressure_and_sound_speed(jnp.asarray(R), jnp.asarray(E))
    ana_vals = {"P": np.abs(np.asarray(p_ana)), "c": np.asarray(c_ana)}
    err = {"P": np.abs(np.asarray(p_tab - p_ana)), "c": np.abs(np.asarray(c_tab - c_ana))}
    hr, hu = np.diff(rn), np.diff(un)
    for label in ("P", "c"):
        drr, duu = second[label]
        for i in range(len(rn) - 1):
            for j in range(len(un) - 1):
                sl = (slice(5 * i, 5 * i + 5), slice(5 * j, 5 * j + 5))
                bound = 1.25 * (hr[i] ** 2 / 8 * drr[sl].max() + hu[j] ** 2 / 8 * duu[sl].max())
                rounding = 1e-11 * ana_vals[label][sl].max()  # the table file keeps 12 digits
                assert err[label][sl].max() <= bound + rounding, (label, i, j)
    # and the test is not vacuous: the interpolation error is visible (3e-5 of max |P| at cell centres)
    assert 1e-6 < float(err["P"].max() / np.abs(np.asarray(p_ana)).max()) < 1e-2


def test_table_of_ideal_gas_is_exact_clamped_and_jittable():
    gas = IdealGas(gamma=1.4)
    tab = Tabulated.from_eos(gas, np.geomspace(0.1, 10.0, 7), np.linspace(1.0, 5.0, 5))
    rho = jnp.asarray([0.1, 0.37, 2.2, 9.99])
    u = jnp.asarray([1.0, 1.3, 4.1, 5.0])
    # P = 0.4 rho u is bilinear in (rho, u): reproduced to rounding inside the table
    np.testing.assert_allclose(np.asarray(tab.pressure(rho, u)), 0.4 * np.asarray(rho * u), rtol=1e-13)
    # outside: clamped to the edge, with zero derivative there
    assert float(tab.pressure(jnp.asarray(20.0), jnp.asarray(7.0))) == pytest.approx(0.4 * 10.0 * 5.0, rel=1e-13)
    assert float(tab.pressure(jnp.asarray(0.01), jnp.asarray(0.0))) == pytest.approx(0.4 * 0.1 * 1.0, rel=1e-13)
    assert float(jax.grad(lambda r: tab.pressure(r, jnp.asarray(3.0)))(jnp.asarray(20.0))) == 0.0
    assert not bool(tab.in_table(jnp.asarray(20.0), jnp.asarray(3.0)))
    # c comes from the c column (sqrt(gamma (gamma-1) u) at the nodes), not from autodiff
    p, c = jax.jit(lambda t, r, e: t.pressure_and_sound_speed(r, e))(tab, jnp.asarray(1.0), jnp.asarray(5.0))
    assert float(c) == pytest.approx(np.sqrt(1.4 * 0.4 * 5.0), rel=1e-12)


def test_table_round_trip(tmp_path):
    tab = Tabulated.from_eos(material("basalt").eos, *basalt_table_nodes())
    tab.write(tmp_path / "rt.txt", comment="round trip")
    back = Tabulated.from_file(tmp_path / "rt.txt")
    for name in ("rho", "u", "P", "c"):
        assert np.array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(tab, name)))


def test_table_from_material_dict_relative_to_cwd(tmp_path, monkeypatch):
    write_table(tmp_path / "g.txt", [1.0, 2.0], [1.0, 2.0], [[1.0, 2.0], [3.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]])
    monkeypatch.chdir(tmp_path)
    eos = eos_from_dict({"kind": "table", "file": "g.txt", "c_min": 2.0}, "materials.x.eos")
    p, c = eos.pressure_and_sound_speed(jnp.asarray(1.5), jnp.asarray(1.5))
    assert float(p) == pytest.approx(2.5) and float(c) == 2.0  # c floored at c_min
    with pytest.raises(ValueError, match=r"materials\.x\.eos\.file = 'nope\.txt'.*cannot read.*working directory"):
        eos_from_dict({"kind": "table", "file": "nope.txt"}, "materials.x.eos")
    with pytest.raises(ValueError, match=r"materials\.x\.eos\.file: required"):
        eos_from_dict({"kind": "table"}, "materials.x.eos")
    with pytest.raises(ValueError, match=r"materials\.x\.eos\.rho0: unknown parameter for EOS 'table'"):
        eos_from_dict({"kind": "table", "file": "g.txt", "rho0": 1.0}, "materials.x.eos")


GOOD = ["# test table", "# rho[kg/m^3] u[J/kg] P[Pa] c[m/s]", "1 0 1 1", "1 1 2 1", "2 0 3 1", "2 1 4 1"]


@pytest.mark.parametrize("lines, message", [
    (GOOD[2:], r"bad\.txt:1: missing header"),
    (["# rho u P c"] + GOOD[2:], r"bad\.txt:1: wrong header '# rho u P c'"),
    (["# rho[g/cm^3] u[J/kg] P[Pa] c[m/s]"] + GOOD[2:], r"bad\.txt:1: wrong header"),
    (GOOD[:3] + ["1 1 2"] + GOOD[4:], r"bad\.txt:4: expected 4 columns .* found 3"),
    (GOOD[:3] + ["1 1 2 1 5"] + GOOD[4:], r"bad\.txt:4: expected 4 columns .* found 5"),
    (GOOD[:3] + ["1 1 abc 1"] + GOOD[4:], r"bad\.txt:4, column 3 \(P\[Pa\]\): cannot read 'abc'"),
    (GOOD[:3] + ["1 1 nan 1"] + GOOD[4:], r"bad\.txt:4, column 3 \(P\[Pa\]\): non-finite value 'nan'"),
    (GOOD[:3] + ["1 1 2 inf"] + GOOD[4:], r"bad\.txt:4, column 4 \(c\[m/s\]\): non-finite"),
    (GOOD[:3] + ["1 1 2 -1"] + GOOD[4:], r"bad\.txt:4, column 4 \(c\[m/s\]\): negative sound speed -1\.0"),
    (GOOD[:2] + ["2 0 3 1", "2 1 4 1", "1 0 1 1", "1 1 2 1"], r"bad\.txt:5, column 1 \(rho\[kg/m\^3\]\): rho = 1\.0 "
                                                              r"after rho = 2\.0"),
    (GOOD[:2] + ["1 1 1 1", "1 0 2 1"] + GOOD[4:], r"bad\.txt:4, column 2 \(u\[J/kg\]\): u = 0\.0 after u = 1\.0"),
    (GOOD[:4] + ["2 0 3 1", "2 0 4 1"], r"bad\.txt:6, column 2 \(u\[J/kg\]\): u = 0\.0 after u = 0\.0"),
    (GOOD[:4] + ["2 1 3 1", "2 0 4 1"], r"bad\.txt:5, column 2 \(u\[J/kg\]\): u = 1\.0 where the first rho block "
                                        r"has u = 0\.0: the grid is not rectilinear"),
    (GOOD[:4] + ["2 0 3 1", "2 2 4 1"], r"bad\.txt:6, column 2 \(u\[J/kg\]\): u = 2\.0 where the first rho block "
                                        r"has u = 1\.0: the grid is not rectilinear"),
    (GOOD[:5], r"bad\.txt:5: the last block rho = 2\.0 has 1 rows .* not rectilinear"),
    (GOOD[:4] + ["2 0 3 1", "3 0 3 1", "3 1 3 1"], r"bad\.txt:5: the block rho = 2\.0 has 1 rows .* not rectilinear"),
    (GOOD + ["2 2 5 1"], r"bad\.txt:7: the block rho = 2\.0 .* more rows .* not rectilinear"),
    (GOOD[:4], r"bad\.txt: a table needs at least 2 rho and 2 u values, found 1 x 2"),
    (GOOD[:2], r"bad\.txt: no data lines"),
    (GOOD[:2] + ["0 0 1 1", "0 1 2 1"] + GOOD[4:], r"bad\.txt:3, column 1 \(rho\[kg/m\^3\]\): rho = 0\.0 must be > 0"),
])
def test_table_bad_input_names_file_line_and_column(tmp_path, lines, message):
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=message):
        read_table(path)
    with pytest.raises(ValueError, match=r"eos\.file = '.*bad\.txt': .*" + message):
        eos_from_dict({"kind": "table", "file": str(path)})


def test_good_table_with_comments_anywhere(tmp_path):
    path = tmp_path / "ok.txt"
    path.write_text("\n".join(GOOD[:4] + ["", "# a comment between blocks"] + GOOD[4:]) + "\n")
    rho, u, p, c = read_table(path)
    assert rho.tolist() == [1.0, 2.0] and u.tolist() == [0.0, 1.0] and p.tolist() == [[1.0, 2.0], [3.0, 4.0]]
