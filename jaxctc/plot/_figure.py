"""Figures without pyplot, shared by the plot functions."""

from __future__ import annotations

import numpy as np


def figure(figsize=(7.0, 4.0), **kwargs):
    """An empty `matplotlib.figure.Figure` with an Agg canvas attached, without pyplot: savefig,
    animation and notebook display all work.  Keyword arguments go to `Figure`; add axes with
    ``fig.subplots()``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)
