"""matplotlib for figure files: the non-interactive Agg backend, imported on first use
(so importing jaxsph never needs a display or pays matplotlib's import time)."""

from __future__ import annotations


def pyplot():
    """``matplotlib.pyplot`` with the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
