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


def save_figure(fig, path: str, *, dpi: int = 120) -> str:
    """Lay ``fig`` out, write it to ``path`` atomically (the format from the extension: .png, .pdf, .svg)
    and close it; returns the path."""
    import os

    from jaxsph.io import atomic_write

    fig.tight_layout()
    fmt = os.path.splitext(os.fspath(path))[1].lstrip(".") or "png"
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))
    pyplot().close(fig)
    return path
