"""Drawing of stagejax's figures from plain data: NumPy arrays, numbers and strings, no stagejax import.

`figures.py` turns solutions and summaries into figure specifications (dicts); `draw` turns one into a PNG
with matplotlib's Agg canvas (no pyplot state, no display). The module imports only the standard library,
NumPy and matplotlib, so that a second process can run it by path (`FigureWorker` in figures.py): it
imports matplotlib while the solve runs and draws part of a case's figures on the other core.

Run as a script it reads a pickled list of (spec, path) jobs from standard input, draws them in order and
prints each path written.
"""

from __future__ import annotations

import os
import pickle
import sys
from pathlib import Path

import numpy as np

OPTIMUM = {"color": "C0", "lw": 1.8}
GUESS = {"color": "C7", "lw": 1.5, "ls": (0, (1, 1.5))}


# Margins and gaps between panels [inches]: fixed, and wide enough for the labels of every figure here and
# of the sweeps' (stagejax/sweeps/_figures.py). matplotlib's constrained layout would fit them to each
# figure, at the cost of a second draw, which is most of the drawing time.
_LEFT, _RIGHT, _BOTTOM, _TOP = 0.8, 0.15, 0.5, 0.3
_ROW_GAP, _COLUMN_GAP = 0.55, 0.85


def preload() -> None:
    """Import matplotlib's Figure and Agg canvas in a daemon thread, so that figures drawn after a solve or
    a sweep start at once: the import (about a second) runs while compiled programs, which release the
    GIL, compute."""
    import threading

    def load():
        import matplotlib.backends.backend_agg  # noqa: F401
        import matplotlib.figure  # noqa: F401

    threading.Thread(target=load, daemon=True).start()


def figure(nrows: int = 1, ncols: int = 1, size=(7.0, 4.2)):
    """A matplotlib Figure on the Agg canvas (no pyplot state) with the fixed margins above, and its
    (nrows, ncols) array of axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    width, height = size
    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    panel_w = (width - _LEFT - _RIGHT - (ncols - 1) * _COLUMN_GAP) / ncols
    panel_h = (height - _BOTTOM - _TOP - (nrows - 1) * _ROW_GAP) / nrows
    fig.subplots_adjust(
        left=_LEFT / width,
        right=1.0 - _RIGHT / width,
        bottom=_BOTTOM / height,
        top=1.0 - _TOP / height,
        wspace=_COLUMN_GAP / panel_w,
        hspace=_ROW_GAP / panel_h,
    )
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    return path


def _style(ax, xlabel: str, ylabel: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, lw=0.4, alpha=0.5)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def _phase_lines(ax, end_times) -> None:
    for i, t in enumerate(end_times[:-1]):
        ax.axvline(
            t, color="0.35", lw=0.8, ls=(0, (4, 3)), zorder=0, label="phase change" if i == 0 else None
        )


def _trajectory(spec: dict, path: Path) -> Path:
    # One quantity vs time: the guess, the re-simulated optimum and the transcription's nodes.
    fig, axes = figure()
    ax = axes[0, 0]
    ax.plot(*spec["guess"], **GUESS, label="initial guess")
    ax.plot(*spec["optimum"], **OPTIMUM, label="optimum (re-simulated)")
    ax.plot(*spec["nodes"], ls="none", marker="o", ms=2.5, color="C1", label="optimum (transcription nodes)")
    _phase_lines(ax, spec["end_times"])
    _style(ax, "time [s]", spec["ylabel"])
    ax.set_xlim(0.0, spec["xmax"])
    ax.set_title(spec["title"], fontsize=10)
    ax.legend(fontsize=8, frameon=False)
    return _save(fig, path)


def _history(spec: dict, path: Path) -> Path:
    # A per-cycle quantity, one line per case, with reference lines (the paper's values).
    fig, axes = figure()
    ax = axes[0, 0]
    for i, (y, label) in enumerate(spec["lines"]):
        ax.plot(np.arange(len(y)), y, marker="o", ms=3, lw=1.3, color=f"C{i}", label=label)
    if spec["log"]:
        ax.set_yscale("log")
    for value, text in spec["references"]:
        ax.axhline(value, color="0.3", lw=0.8, ls=":", zorder=0)
        ax.annotate(
            text,
            (0.0, value),
            xycoords=("axes fraction", "data"),
            xytext=(4, 3),
            textcoords="offset points",
            fontsize=7,
            color="0.3",
        )
    _style(ax, "cycle", spec["ylabel"])
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_title(spec["title"], fontsize=10)
    ax.legend(fontsize=8, frameon=False)
    return _save(fig, path)


def _loads(spec: dict, path: Path) -> Path:
    # Stacked panels of load histories vs time, each with its limit (or none).
    panels = spec["panels"]
    fig, axes = figure(len(panels), 1, size=(7.0, 6.0))
    for ax, panel in zip(axes[:, 0], panels, strict=True):
        ax.plot(spec["t"], panel["y"], **OPTIMUM, label="optimum (re-simulated)")
        if panel["limit"] is not None:
            limit = panel["limit"]
            ax.axhline(limit, color="C3", lw=1.2, ls="--", label=f"limit {limit:g}")
        _phase_lines(ax, spec["end_times"])
        _style(ax, "time [s]", panel["ylabel"])
        ax.set_xlim(0.0, panel["xmax"])
        ax.legend(fontsize=8, frameon=False)
    axes[0, 0].set_title(spec["title"], fontsize=10)
    return _save(fig, path)


def _propellant(spec: dict, path: Path) -> Path:
    # Stacked propellant masses per configuration beside its payload, with the paper's payloads.
    x = np.arange(len(spec["labels"]))
    fig, axes = figure(1, 2, size=(11.0, 4.4))
    ax, bx = axes[0]
    bottom = np.zeros(len(x))
    for k, (mp, color) in enumerate(zip(spec["stages_t"], ("C0", "C1", "C2"), strict=True), start=1):
        ax.bar(x, mp, 0.6, bottom=bottom, color=color, label=f"stage {k}")
        for xi, b, m in zip(x, bottom, mp, strict=True):
            if m > 1.5:
                ax.text(xi, b + m / 2, f"{m:.2f}", ha="center", va="center", fontsize=7, color="white")
        bottom = bottom + mp
    _style(ax, "", "propellant mass [t]")
    ax.set_xticks(x, spec["labels"], fontsize=8)
    ax.set_title("Propellant distribution (paper Fig. 3)", fontsize=10)
    ax.legend(fontsize=8, frameon=False, loc="upper center", ncol=3)
    ax.set_ylim(0.0, bottom.max() * 1.2)

    payload = spec["payload"]
    bars = bx.bar(x, payload, 0.6, color=spec["colors"])
    for bar, value in zip(bars, payload, strict=True):
        bx.text(
            bar.get_x() + bar.get_width() / 2, value, f"{value:.1f}", ha="center", va="bottom", fontsize=7
        )
    px, py = spec["paper"]
    bx.plot(px, py, ls="none", marker="_", ms=22, mew=2, color="k", label="paper")
    _style(bx, "", "payload [kg]")
    bx.set_xticks(x, spec["labels"], fontsize=8)
    bx.set_title("Payload", fontsize=10)
    bx.legend(fontsize=8, frameon=False, loc="upper left")
    bx.set_ylim(0.0, max(np.nanmax(payload), max(py)) * 1.15)
    return _save(fig, path)


_KINDS = {"trajectory": _trajectory, "history": _history, "loads": _loads, "propellant": _propellant}


def draw(spec: dict, path: str | Path) -> Path:
    """Draw one figure specification (its "kind" names the figure) into the PNG file `path`."""
    return _KINDS[spec["kind"]](spec, Path(path))


def warm_up() -> None:
    """Import matplotlib and draw a throw-away log-scale figure: its fonts and mathtext parser (log tick
    labels) are then ready, which the first real figure would otherwise pay for."""
    import io

    fig, axes = figure(size=(2.0, 2.0))
    axes[0, 0].semilogy([0.0, 1.0], [1e-6, 1.0], label="x")
    axes[0, 0].legend()
    fig.savefig(io.BytesIO(), dpi=30)


def main() -> int:
    # Warm up before waiting for the jobs: the parent sends them only when its solve is done.
    warm_up()
    jobs = pickle.load(sys.stdin.buffer)
    for spec, path in jobs:
        print(draw(spec, path), flush=True)
    return 0


if __name__ == "__main__":
    code = main()
    # Every path is printed and flushed: end without tearing down the interpreter and matplotlib (the
    # command reads one line per job, not this process's exit).
    os._exit(code)
