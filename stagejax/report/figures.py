"""Figures of VLM-1 results (PNG, matplotlib): the paper's Figs. 3-15.

matplotlib is imported inside the functions only (it is slow to import and the library must not need it
to solve); figures are drawn on `matplotlib.figure.Figure` with the Agg canvas, so no pyplot state or
display is involved. Every function takes solutions or summaries and an output folder and returns the
paths it wrote.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .tables import MP_REF_KG, PAPER, PAYLOAD_NOMINAL_KG, SCENARIO_LABELS

_OPT = {"color": "C0", "lw": 1.8}
_GUESS = {"color": "C7", "lw": 1.5, "ls": (0, (1, 1.5))}


def _figure(nrows: int = 1, ncols: int = 1, size=(7.0, 4.2)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path: Path) -> Path:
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


def _series(phases, quantity, radius: float):
    t = np.concatenate([np.asarray(ph.t) for ph in phases])
    x = np.concatenate([np.asarray(ph.x) for ph in phases])
    u = np.concatenate([np.asarray(ph.u) for ph in phases])
    if quantity == "pitch":
        y = np.degrees(u[:, 0])
    elif quantity == "yaw":
        y = np.degrees(u[:, 1])
    elif quantity == "altitude":
        y = (x[:, 0] - radius) * 1e-3
    else:
        y = np.linalg.norm(x[:, 3:6], axis=1)
    return t, y


_QUANTITIES = {
    "pitch": ("pitch angle [deg]", "Pitch", "6/12"),
    "yaw": ("yaw angle (from east towards north) [deg]", "Yaw", "7/13"),
    "altitude": ("altitude [km]", "Altitude", "8/14"),
    "velocity": ("inertial velocity [m/s]", "Inertial velocity", "9/15"),
}


def trajectory_figures(
    solution,
    out_dir: str | Path,
    name: str = "vlm1",
    resim=None,
    guess=None,
    title: str = "",
) -> list[Path]:
    """Pitch, yaw, altitude and inertial velocity vs time, optimum beside the initial guess (Figs. 6-9/12-15).

    The optimum is drawn as the re-simulated (continuous) trajectory with the transcription's nodes as
    markers; phase changes of the optimum are vertical dashed lines.

    Arguments:
        solution: an `OCPSolution`.
        out_dir: output folder (created).
        name: file-name prefix; files are `<name>_pitch.png`, `_yaw`, `_altitude`, `_velocity`.
        resim: its `Resimulation`; default `simulate(problem, solution)`.
        guess: the initial-guess `Trajectory`; default `solution.guess`.
        title: text prefixed to each figure's title (e.g. the case).

    Returns:
        The four paths written.
    """
    from .._solve import simulate

    out_dir = Path(out_dir)
    resim = simulate(solution.problem, solution) if resim is None else resim
    guess = solution.guess if guess is None else guess
    radius = float(np.asarray(solution.problem.phases[0].dynamics.earth.radius))
    end_times = [float(t) for t in np.asarray(solution.trajectory.phase_end_times)]
    paths = []
    for quantity, (ylabel, label, figs) in _QUANTITIES.items():
        fig, axes = _figure()
        ax = axes[0, 0]
        tg, yg = _series(guess.phases, quantity, radius)
        ax.plot(tg, yg, **_GUESS, label="initial guess")
        tr, yr = _series(resim.phases, quantity, radius)
        ax.plot(tr, yr, **_OPT, label="optimum (re-simulated)")
        tn, yn = _series(solution.trajectory.phases, quantity, radius)
        ax.plot(tn, yn, ls="none", marker="o", ms=2.5, color="C1", label="optimum (transcription nodes)")
        _phase_lines(ax, end_times)
        _style(ax, "time [s]", ylabel)
        ax.set_xlim(0.0, max(end_times[-1], float(tg[-1])) * 1.01)
        ax.set_title(f"{title}{': ' if title else ''}{label} (paper Figs. {figs})", fontsize=10)
        ax.legend(fontsize=8, frameon=False)
        paths.append(_save(fig, out_dir / f"{name}_{quantity}.png"))
    return paths


def _case_label(summary: Mapping[str, Any]) -> str:
    return f"{SCENARIO_LABELS.get(summary['scenario'], summary['scenario'])}, {summary['transcription']}"


def convergence_figures(
    summaries: Sequence[Mapping[str, Any]], out_dir: str | Path, name: str = "vlm1"
) -> list[Path]:
    """Optimality measure Q (log scale) and payload per cycle, one line per case (Figs. 4-5/10-11).

    Cycle 0 is the first feasible point (after the first restoration, the paper's "R").

    Arguments:
        summaries: what `summarize` returns (their `history`), drawn together.
        out_dir: output folder (created).
        name: file-name prefix; files are `<name>_optimality.png` and `<name>_payload_history.png`.

    Returns:
        The two paths written.
    """
    out_dir = Path(out_dir)
    paths = []
    for key, ylabel, suffix, title in (
        ("Q", "optimality measure Q [-]", "optimality", "Optimality measure Q per cycle (paper Figs. 4/10)"),
        ("payload_kg", "payload [kg]", "payload_history", "Payload per cycle (paper Figs. 5/11)"),
    ):
        fig, axes = _figure()
        ax = axes[0, 0]
        for i, s in enumerate(summaries):
            y = np.asarray([np.nan if v is None else v for v in s["history"][key]], dtype=float)
            if key == "Q":
                y = np.where(y > 0.0, y, np.nan)
            ax.plot(np.arange(y.size), y, marker="o", ms=3, lw=1.3, color=f"C{i}", label=_case_label(s))
        if key == "Q":
            ax.set_yscale("log")
        else:
            scenarios = {s["scenario"] for s in summaries}
            for scenario in sorted(scenarios):
                paper = PAPER.get(scenario, {}).get("payload_kg")
                if paper is not None:
                    ax.axhline(paper, color="0.3", lw=0.8, ls=":", zorder=0)
                    ax.annotate(
                        f"paper {SCENARIO_LABELS.get(scenario, scenario)}: {paper:.0f} kg",
                        (0.0, paper),
                        xycoords=("axes fraction", "data"),
                        xytext=(4, 3),
                        textcoords="offset points",
                        fontsize=7,
                        color="0.3",
                    )
        _style(ax, "cycle", ylabel)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8, frameon=False)
        paths.append(_save(fig, out_dir / f"{name}_{suffix}.png"))
    return paths


def propellant_figure(
    summaries: Sequence[Mapping[str, Any]], out_dir: str | Path, name: str = "vlm1_propellant"
) -> list[Path]:
    """Propellant distribution (stacked mp1, mp2, mp3) and payload of each configuration (paper Fig. 3).

    The nominal vehicle is the first bar: the nominal summaries where given, else the vehicle as built
    (12 040 / 12 040 / 800 kg) with the paper's 129.0 kg. The paper's payload of each scenario is drawn as
    a black marker on the payload bars.

    Arguments:
        summaries: what `summarize` returns, one per case.
        out_dir: output folder (created).
        name: file name without extension.

    Returns:
        The one path written.
    """
    cases = list(summaries)
    if not any(s["scenario"] == "nominal" for s in cases):
        mp3 = cases[0].get("mp3_kg", 800.0) if cases else 800.0
        nominal = {
            "scenario": "nominal",
            "transcription": "as built",
            "mp1_kg": MP_REF_KG,
            "mp2_kg": MP_REF_KG,
            "mp3_kg": mp3,
            "payload_kg": PAYLOAD_NOMINAL_KG,
        }
        cases = [nominal, *cases]
    order = {"nominal": 0, "1": 1, "2": 2}
    cases.sort(key=lambda s: (order.get(s["scenario"], 3), s["transcription"]))
    labels = [_case_label(s).replace(", ", "\n") for s in cases]
    x = np.arange(len(cases))
    fig, axes = _figure(1, 2, size=(11.0, 4.4))
    ax, bx = axes[0]
    bottom = np.zeros(len(cases))
    for k, color in zip((1, 2, 3), ("C0", "C1", "C2"), strict=True):
        mp = np.asarray([s.get(f"mp{k}_kg", math.nan) for s in cases], dtype=float) * 1e-3
        ax.bar(x, mp, 0.6, bottom=bottom, color=color, label=f"stage {k}")
        for xi, b, m in zip(x, bottom, mp, strict=True):
            if m > 1.5:
                ax.text(xi, b + m / 2, f"{m:.2f}", ha="center", va="center", fontsize=7, color="white")
        bottom = bottom + mp
    _style(ax, "", "propellant mass [t]")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_title("Propellant distribution (paper Fig. 3)", fontsize=10)
    ax.legend(fontsize=8, frameon=False, loc="upper center", ncol=3)
    ax.set_ylim(0.0, bottom.max() * 1.2)

    payload = np.asarray([s["payload_kg"] for s in cases], dtype=float)
    colors = [f"C{3 + order.get(s['scenario'], 3)}" for s in cases]
    bars = bx.bar(x, payload, 0.6, color=colors)
    for bar, value in zip(bars, payload, strict=True):
        bx.text(
            bar.get_x() + bar.get_width() / 2, value, f"{value:.1f}", ha="center", va="bottom", fontsize=7
        )
    paper = [PAPER.get(s["scenario"], {}).get("payload_kg") for s in cases]
    px = [xi for xi, p in zip(x, paper, strict=True) if p is not None]
    bx.plot(
        px, [p for p in paper if p is not None], ls="none", marker="_", ms=22, mew=2, color="k", label="paper"
    )
    _style(bx, "", "payload [kg]")
    bx.set_xticks(x, labels, fontsize=8)
    bx.set_title("Payload", fontsize=10)
    bx.legend(fontsize=8, frameon=False, loc="upper left")
    bx.set_ylim(0.0, max(np.nanmax(payload), max(p for p in paper if p is not None)) * 1.15)
    return [_save(fig, Path(out_dir) / f"{name}.png")]


def loads_figure(
    solution, out_dir: str | Path, name: str = "vlm1", resim=None, limits=None, title: str = ""
) -> list[Path]:
    """Dynamic pressure q(t) and axial load factor n(t) of the re-simulated optimum, with the limits.

    Arguments:
        solution: an `OCPSolution` of an ascent problem.
        out_dir: output folder (created).
        name: file-name prefix; the file is `<name>_loads.png`.
        resim: its `Resimulation`; default `simulate(problem, solution)`.
        limits: {"max_q_pa": ..., "max_axial_g": ...} (None: no line); default the problem's limits.
        title: text prefixed to the figure's title (e.g. the case).

    Returns:
        The one path written.
    """
    from .._solve import simulate
    from ..scenarios.ascent import problem_limits
    from .json_io import load_histories

    resim = simulate(solution.problem, solution) if resim is None else resim
    limits = problem_limits(solution.problem) if limits is None else limits
    loads = load_histories(solution.problem, resim, solution.trajectory.p)
    end_times = [float(t) for t in np.asarray(solution.trajectory.phase_end_times)]
    t = np.concatenate(loads["t_s"])
    fig, axes = _figure(2, 1, size=(7.0, 6.0))
    for ax, key, limit, factor, ylabel in (
        (axes[0, 0], "q_pa", limits.get("max_q_pa"), 1e-3, "dynamic pressure q [kPa]"),
        (axes[1, 0], "axial_g", limits.get("max_axial_g"), 1.0, "axial load factor (T - D) / (m g0) [-]"),
    ):
        y = np.concatenate(loads[key]) * factor
        ax.plot(t, y, **_OPT, label="optimum (re-simulated)")
        if limit is not None:
            ax.axhline(limit * factor, color="C3", lw=1.2, ls="--", label=f"limit {limit * factor:g}")
        _phase_lines(ax, end_times)
        _style(ax, "time [s]", ylabel)
        # q is zero outside the atmosphere: its panel shows the atmospheric flight only.
        loaded = t[y > 1e-3 * np.max(y)] if key == "q_pa" and np.max(y) > 0.0 else t
        ax.set_xlim(0.0, min(float(loaded[-1]) * 1.15, end_times[-1]) * 1.01)
        ax.legend(fontsize=8, frameon=False)
    axes[0, 0].set_title(f"{title}{': ' if title else ''}Structural loads", fontsize=10)
    return [_save(fig, Path(out_dir) / f"{name}_loads.png")]


def case_figures(solution, summary: Mapping[str, Any], out_dir: str | Path, resim=None) -> list[Path]:
    """All figures of one case: trajectory, loads and convergence figures, named after the case."""
    name = f"vlm1_{summary['scenario']}_{summary['transcription']}"
    paths = trajectory_figures(solution, out_dir, name, resim=resim, title=_case_label(summary))
    limits = {key: summary.get(key) for key in ("max_q_pa", "max_axial_g")}
    paths += loads_figure(solution, out_dir, name, resim=resim, limits=limits, title=_case_label(summary))
    return paths + convergence_figures([summary], out_dir, name)
