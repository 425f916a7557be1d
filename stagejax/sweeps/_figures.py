"""Figures of a sweep: chosen columns over one or two grid axes (matplotlib inside only).

Failed cases are masked (holes in the filled contours, never interpolated across) and marked with red
crosses; converged cases are black dots.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np


def _plane(ax, fig, result, data, ok, i, j, label, axis_label):
    index = [0] * len(result.axes)
    index[i] = index[j] = slice(None)
    values, good = data[tuple(index)], ok[tuple(index)]
    if i > j:
        values, good = values.T, good.T
    X, Y = np.meshgrid(result.axes[i], result.axes[j], indexing="ij")
    masked = np.ma.masked_where(~good | ~np.isfinite(values), values)
    # getmaskarray: with nothing masked, .mask is the scalar nomask, not an array.
    if np.count_nonzero(~np.ma.getmaskarray(masked)) >= 4 and min(masked.shape) >= 2:
        filled = ax.contourf(X, Y, masked, levels=12, cmap="viridis")
        lines = ax.contour(X, Y, masked, levels=filled.levels, colors="k", linewidths=0.5)
        ax.clabel(lines, fmt="%.4g", fontsize=7)
        fig.colorbar(filled, ax=ax, label=label)
    ax.plot(X[good], Y[good], "k.", markersize=4, label="converged")
    if np.any(~good):
        ax.plot(X[~good], Y[~good], "rx", markersize=8, mew=2, label="failed")
    ax.set_xlabel(axis_label(result.names[i]))
    ax.set_ylabel(axis_label(result.names[j]))


def _line(ax, result, data, ok, i, label, axis_label):
    x = result.axes[i]
    values, good = data.reshape(-1), ok.reshape(-1)
    ax.plot(x, np.where(good, values, np.nan), "k.-", label="converged")
    if np.any(~good):
        shown = np.where(np.isfinite(values[~good]), values[~good], np.nanmin(values))
        ax.plot(x[~good], shown, "rx", markersize=8, mew=2, label="failed")
    ax.set_xlabel(axis_label(result.names[i]))
    ax.set_ylabel(label)


def sweep_figures(
    result, stem, columns: Mapping[str, str], axis_label: Callable[[str], str] = str
) -> list[Path]:
    """One figure per column of a sweep with one or two varying axes (more axes: none).

    Arguments:
        result: a SweepResult.
        stem: path prefix; writes `stem`_<column>.png.
        columns: column -> axis label (e.g. `AbstractFamily.figure_columns()`).
        axis_label: parameter name -> axis label.

    Returns:
        The paths written.
    """
    from ..report._draw import figure

    stem = Path(stem)
    varying = [i for i, a in enumerate(result.axes) if len(a) > 1]
    if len(varying) > 2 or not varying:
        return []
    ok = np.asarray(result.converged, dtype=bool).reshape(result.shape)
    paths = []
    for column, label in columns.items():
        data = np.asarray(result.table[column], dtype=float).reshape(result.shape)
        fig, axes = figure(size=(6.0, 4.5))
        ax = axes[0, 0]
        if len(varying) == 2:
            _plane(ax, fig, result, data, ok, *varying, label, axis_label)
        else:
            _line(ax, result, data, ok, varying[0], label, axis_label)
        ax.set_title(f"{result.label}: {label.split(' [')[0]}", fontsize=10)
        ax.legend(loc="best", fontsize=8)
        path = stem.with_name(f"{stem.name}_{column.removesuffix('_kg')}.png")
        fig.savefig(path, dpi=120)
        paths.append(path)
    return paths
