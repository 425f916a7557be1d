"""Figures of a sweep: optimal payload and propellant split over the grid axes (matplotlib inside only).

Failed cases are masked (holes in the filled contours, never interpolated across) and marked with red
crosses; converged cases are black dots.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_LABELS = {"payload_kg": "optimal payload [kg]", "split": "propellant split mp2 / (mp1 + mp2) [-]"}


def _axis_label(name: str) -> str:
    units = {"ms0": "[kg]", "r": "[-]", "isp": "[s]", "thrust": "[N]", "mp_ref": "[kg]", "mp12_scale": "[-]"}
    for prefix, unit in sorted(units.items(), key=lambda kv: -len(kv[0])):
        if name.startswith(prefix):
            return f"{name} {unit}"
    return name


def sweep_figures(result, stem) -> list[Path]:
    """Payload and propellant-split figures of a 1-D or 2-D sweep (a grid of more axes: none).

    Arguments:
        result: a SweepResult.
        stem: path prefix; writes `stem`_payload.png and `stem`_split.png.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    stem = Path(stem)
    varying = [i for i, a in enumerate(result.axes) if len(a) > 1]
    if len(varying) > 2 or not varying:
        return []
    ok = np.asarray(result.converged, dtype=bool).reshape(result.shape)
    paths = []
    for column, suffix in (("payload_kg", "payload"), ("split", "split")):
        data = np.asarray(result.table[column], dtype=float).reshape(result.shape)
        fig, ax = plt.subplots(figsize=(6.0, 4.5))
        if len(varying) == 2:
            i, j = varying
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
                fig.colorbar(filled, ax=ax, label=_LABELS[column])
            ax.plot(X[good], Y[good], "k.", markersize=4, label="converged")
            if np.any(~good):
                ax.plot(X[~good], Y[~good], "rx", markersize=8, mew=2, label="failed")
            ax.set_xlabel(_axis_label(result.names[i]))
            ax.set_ylabel(_axis_label(result.names[j]))
        else:
            (i,) = varying
            x = result.axes[i]
            values, good = data.reshape(-1), ok.reshape(-1)
            ax.plot(x, np.where(good, values, np.nan), "k.-", label="converged")
            if np.any(~good):
                ax.plot(
                    x[~good],
                    np.where(np.isfinite(values[~good]), values[~good], np.nanmin(values)),
                    "rx",
                    markersize=8,
                    mew=2,
                    label="failed",
                )
            ax.set_xlabel(_axis_label(result.names[i]))
            ax.set_ylabel(_LABELS[column])
        ax.set_title(f"VLM-1 scenario {result.scenario}: {_LABELS[column].split(' [')[0]}")
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        path = stem.with_name(f"{stem.name}_{suffix}.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths
