"""Accuracy against the dictionary size d (Fig. 5 of Trottier, Giguère, Chaib-draa, WACV 2017)."""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

from dlsr_torch.errors import ConfigError

__all__ = ["sweep_points", "plot_dictionary_size_sweep"]


def sweep_points(result: Mapping[str, Any]) -> tuple[list[int], list[float], list[float]]:
    """``(d, mean accuracy %, std %)`` of a :func:`dlsr_torch.evaluation.tables.run_dictionary_size_sweep`
    result (or its ``fig5_<split>.json``), sorted by d. A ``null`` accuracy (how the JSON file
    stores a NaN: a point where no fold finished) is NaN, as in memory."""
    points = result.get("points") if isinstance(result, Mapping) else None
    if not points:
        raise ConfigError("result has no 'points'; pass what run_dictionary_size_sweep returns (or its fig5_<split>.json)")

    def value(x):
        return math.nan if x is None else float(x)

    try:
        pts = sorted((int(p["n_components"]), 100 * value(p["accuracy_mean"]), 100 * value(p["accuracy_std"])) for p in points)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"every point needs n_components, accuracy_mean and accuracy_std ({exc})") from None
    d, mean, std = (list(v) for v in zip(*pts))
    return d, mean, std


def plot_dictionary_size_sweep(
    results: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    *,
    labels: Sequence[str] | None = None,
    reference: tuple[float, float, str] | None = None,
    ax=None,
    title: str | None = None,
):
    """Mean nested-CV accuracy (with ± one standard deviation over the outer folds) against d.

    Args:
        results: one sweep result or several (e.g. image-wise and object-wise), each with
            ``points`` (:func:`sweep_points`).
        labels: legend entry per result (default: ``"<LEARNER>-<CODER>, <split>-wise, N images"``).
        reference: an extra marked point ``(d, accuracy %, label)``, e.g. the paper's best cell.
        ax: draw into this matplotlib Axes (default: a new figure).
        title: the axes title.

    Returns:
        The ``matplotlib.figure.Figure`` drawn into (needs the ``plot`` extra).
    """
    from dlsr_torch.viz._mpl import new_figure

    runs = [results] if isinstance(results, Mapping) else list(results)
    if not runs:
        raise ConfigError("results is empty: give at least one sweep result")
    if labels is not None and len(labels) != len(runs):
        raise ConfigError(f"labels has {len(labels)} entries for {len(runs)} results")
    if ax is None:
        fig = new_figure(5.0, 3.4)
        ax = fig.subplots()
    else:
        fig = ax.figure
    for i, run in enumerate(runs):
        d, mean, std = sweep_points(run)
        label = labels[i] if labels is not None else (
            f"{str(run.get('learner', '?')).upper()}-{str(run.get('coder', '?')).upper()}, {run.get('split', '?')}-wise, "
            f"{run.get('n_images', '?')} images")
        ax.errorbar(d, mean, yerr=std, marker="o", capsize=3, label=label)
    if reference is not None:
        rd, racc, rlabel = reference
        ax.plot([rd], [racc], marker="*", markersize=12, linestyle="none", color="black", label=rlabel)
    ax.set_xlabel("dictionary size d (atoms)")
    ax.set_ylabel("recognition accuracy (%)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="lower right")
    if title:
        ax.set_title(title)
    return fig
