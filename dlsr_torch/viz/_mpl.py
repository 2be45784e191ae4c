"""matplotlib, imported only when a plot is asked for (the ``plot`` extra), so that the library
imports without it."""

from __future__ import annotations

from types import ModuleType

__all__ = ["require_matplotlib", "new_figure"]


def require_matplotlib() -> ModuleType:
    """The ``matplotlib`` module, or an ImportError that names the extra to install."""
    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError(
            f"plotting needs matplotlib, which is not installed ({exc}); "
            "install the plot extra: pip install -e \".[plot]\" (or pip install 'matplotlib>=3.8')"
        ) from None
    return matplotlib


def new_figure(width: float, height: float):
    """A ``matplotlib.figure.Figure`` not registered with pyplot: nothing leaks between calls and
    no GUI backend is touched (``savefig`` works headless; Jupyter displays it as a PNG)."""
    require_matplotlib()
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")
