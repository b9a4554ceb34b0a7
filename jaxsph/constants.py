"""Physical constants (SI)."""

G_SI = 6.674e-11  # m^3 kg^-1 s^-2, the gravitational constant (CODATA 2018: 6.67430e-11)

__all__ = ["G_SI"]
