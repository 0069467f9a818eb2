"""Making and saving matplotlib figures, the one way every picture of the package is drawn.

Why not ``pyplot``: its figures live in a process-wide registry and need a backend, and choosing
one (``matplotlib.use("Agg")``) is process-wide too: library code doing so would switch the
backend of a user's notebook. A :class:`matplotlib.figure.Figure` made directly needs neither:
``savefig`` renders it with the Agg canvas, nothing global is touched, and nothing needs closing.
matplotlib is imported when a figure is made (it is an optional dependency: ``.[plot]``).
"""

from __future__ import annotations

from pathlib import Path

from dcm_torchrl.io import atomic_write

DPI = 110


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize, **subplots):
    """``(figure, axes)`` like ``pyplot.subplots``, without pyplot."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **subplots)


def save_figure(fig, path: str | Path, tight: bool = True) -> Path:
    """Writes ``fig`` as a PNG, atomically (after ``tight_layout`` unless ``tight=False``)."""
    if tight:
        fig.tight_layout()
    return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=DPI))


def colormap(name: str = "tab10"):
    """A qualitative colour map, e.g. ``colormap()(i % 10)``."""
    import matplotlib

    return matplotlib.colormaps[name]
