"""matplotlib for figure files: the non-interactive Agg backend, imported on first use
(so importing jaxsph never needs a display or pays matplotlib's import time)."""

from __future__ import annotations


def pyplot():
    """``matplotlib.pyplot`` with the Agg backend, unless a Jupyter kernel already chose its
    inline backend (switching it would leave a notebook's own figures blank)."""
    import matplotlib

    if "inline" not in matplotlib.get_backend():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
