"""Figures of VLM-1 results (PNG, matplotlib): the paper's Figs. 3-15.

Every function takes solutions or summaries and an output folder and returns the paths it wrote. Each
figure is first reduced to a specification of plain data (arrays, numbers, labels) and then drawn by
`_draw.draw`, which imports matplotlib only when it runs (the library must not need it to solve). A
`FigureWorker`, started before a solve, draws part of a case's figures in a second process.
"""

from __future__ import annotations

import math
import pickle
import sys
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._draw import draw
from .tables import MP_REF_KG, PAPER, PAYLOAD_NOMINAL_KG, SCENARIO_LABELS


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
    jobs = _trajectory_jobs(solution, Path(out_dir), name, resim, guess, title)
    return [draw(spec, path) for spec, path in jobs]


def _trajectory_jobs(solution, out_dir: Path, name, resim, guess, title) -> list[tuple[dict, Path]]:
    from .._solve import simulate

    resim = simulate(solution.problem, solution) if resim is None else resim
    guess = solution.guess if guess is None else guess
    radius = float(np.asarray(solution.problem.phases[0].dynamics.earth.radius))
    end_times = [float(t) for t in np.asarray(solution.trajectory.phase_end_times)]
    jobs = []
    for quantity, (ylabel, label, figs) in _QUANTITIES.items():
        guessed = _series(guess.phases, quantity, radius)
        spec = {
            "kind": "trajectory",
            "guess": guessed,
            "optimum": _series(resim.phases, quantity, radius),
            "nodes": _series(solution.trajectory.phases, quantity, radius),
            "end_times": end_times,
            "ylabel": ylabel,
            "xmax": max(end_times[-1], float(guessed[0][-1])) * 1.01,
            "title": f"{title}{': ' if title else ''}{label} (paper Figs. {figs})",
        }
        jobs.append((spec, out_dir / f"{name}_{quantity}.png"))
    return jobs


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
    return [draw(spec, path) for spec, path in _convergence_jobs(summaries, Path(out_dir), name)]


def _convergence_jobs(summaries, out_dir: Path, name: str) -> list[tuple[dict, Path]]:
    jobs = []
    for key, ylabel, suffix, title in (
        ("Q", "optimality measure Q [-]", "optimality", "Optimality measure Q per cycle (paper Figs. 4/10)"),
        ("payload_kg", "payload [kg]", "payload_history", "Payload per cycle (paper Figs. 5/11)"),
    ):
        lines = []
        for s in summaries:
            y = np.asarray([np.nan if v is None else v for v in s["history"][key]], dtype=float)
            if key == "Q":
                y = np.where(y > 0.0, y, np.nan)
            lines.append((y, _case_label(s)))
        references = []
        if key != "Q":
            for scenario in sorted({s["scenario"] for s in summaries}):
                paper = PAPER.get(scenario, {}).get("payload_kg")
                if paper is not None:
                    references.append(
                        (paper, f"paper {SCENARIO_LABELS.get(scenario, scenario)}: {paper:.0f} kg")
                    )
        spec = {
            "kind": "history",
            "lines": lines,
            "log": key == "Q",
            "references": references,
            "ylabel": ylabel,
            "title": title,
        }
        jobs.append((spec, out_dir / f"{name}_{suffix}.png"))
    return jobs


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
    paper = [PAPER.get(s["scenario"], {}).get("payload_kg") for s in cases]
    spec = {
        "kind": "propellant",
        "labels": [_case_label(s).replace(", ", "\n") for s in cases],
        "stages_t": [
            np.asarray([s.get(f"mp{k}_kg", math.nan) for s in cases], dtype=float) * 1e-3 for k in (1, 2, 3)
        ],
        "payload": np.asarray([s["payload_kg"] for s in cases], dtype=float),
        "colors": [f"C{3 + order.get(s['scenario'], 3)}" for s in cases],
        "paper": (
            [xi for xi, p in enumerate(paper) if p is not None],
            [p for p in paper if p is not None],
        ),
    }
    return [draw(spec, Path(out_dir) / f"{name}.png")]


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
    return [
        draw(spec, path) for spec, path in _loads_jobs(solution, Path(out_dir), name, resim, limits, title)
    ]


def _loads_jobs(solution, out_dir: Path, name, resim, limits, title) -> list[tuple[dict, Path]]:
    from .._solve import simulate
    from ..scenarios.ascent import problem_limits
    from .json_io import load_histories

    resim = simulate(solution.problem, solution) if resim is None else resim
    limits = problem_limits(solution.problem) if limits is None else limits
    loads = load_histories(solution.problem, resim, solution.trajectory.p)
    end_times = [float(t) for t in np.asarray(solution.trajectory.phase_end_times)]
    t = np.concatenate(loads["t_s"])
    panels = []
    for key, limit, factor, ylabel in (
        ("q_pa", limits.get("max_q_pa"), 1e-3, "dynamic pressure q [kPa]"),
        ("axial_g", limits.get("max_axial_g"), 1.0, "axial load factor (T - D) / (m g0) [-]"),
    ):
        y = np.concatenate(loads[key]) * factor
        # q is zero outside the atmosphere: its panel shows the atmospheric flight only.
        loaded = t[y > 1e-3 * np.max(y)] if key == "q_pa" and np.max(y) > 0.0 else t
        panels.append(
            {
                "y": y,
                "limit": None if limit is None else limit * factor,
                "ylabel": ylabel,
                "xmax": min(float(loaded[-1]) * 1.15, end_times[-1]) * 1.01,
            }
        )
    spec = {
        "kind": "loads",
        "t": t,
        "panels": panels,
        "end_times": end_times,
        "title": f"{title}{': ' if title else ''}Structural loads",
    }
    return [(spec, out_dir / f"{name}_loads.png")]


def case_figures(
    solution, summary: Mapping[str, Any], out_dir: str | Path, resim=None, worker: FigureWorker | None = None
) -> list[Path]:
    """All figures of one case: trajectory, loads and convergence figures, named after the case.

    Arguments:
        worker: a `FigureWorker` to draw about half the figures in a second process (None: all here).
    """
    name = f"vlm1_{summary['scenario']}_{summary['transcription']}"
    out_dir = Path(out_dir)
    title = _case_label(summary)
    limits = {key: summary.get(key) for key in ("max_q_pa", "max_axial_g")}
    jobs = _trajectory_jobs(solution, out_dir, name, resim, None, title)
    jobs += _loads_jobs(solution, out_dir, name, resim, limits, title)
    jobs += _convergence_jobs([summary], out_dir, name)
    if worker is None:
        return [draw(spec, path) for spec, path in jobs]
    # The worker, warmed up while this process solved, takes the log-scale figure (matplotlib's
    # mathtext parser, which draws its tick labels, is slow to start) and every second other one.
    theirs = [k for k, (spec, _) in enumerate(jobs) if spec.get("log")]
    rest = [k for k in range(len(jobs)) if k not in theirs]
    theirs += rest[0::2]
    worker.send([jobs[k] for k in theirs])
    paths = {k: draw(*jobs[k]) for k in rest[1::2]}
    paths.update(zip(theirs, worker.result(), strict=True))
    return [paths[k] for k in range(len(jobs))]


class FigureWorker:
    """A second Python process that draws figures; start it before a solve, send it jobs after.

    It runs `_draw.py` by path (no stagejax, no JAX import), so it starts on the other core while this
    process solves, and has matplotlib imported by the time the figures are due. Whatever it fails to
    draw (it could not start, it crashed) is drawn in this process instead, with one warning.
    """

    def __init__(self):
        import subprocess

        from . import _draw

        self._jobs: list = []
        self._stderr = tempfile.TemporaryFile()  # a file, not a pipe: it cannot fill up and block
        boot = "import runpy, sys; runpy.run_path(sys.argv[1], run_name='__main__')"
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", boot, _draw.__file__],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._stderr,
            )
        except OSError:
            self._proc = None

    def send(self, jobs: list[tuple[dict, Path]]) -> None:
        """Hand `jobs` ((spec, path) pairs) to the worker; it draws them in order."""
        self._jobs = list(jobs)
        if self._proc is not None:
            try:
                self._proc.stdin.write(pickle.dumps(self._jobs))
                self._proc.stdin.close()
            except OSError:
                pass

    def result(self) -> list[Path]:
        """The paths of the jobs sent, once drawn (by the worker, or here where it failed)."""
        written, err = [], b""
        if self._proc is not None:
            # The worker prints each path once its file is written: a crash leaves the rest missing.
            # Only those lines are awaited, not the worker's exit.
            for _ in self._jobs:
                line = self._proc.stdout.readline()
                if not line:
                    break
                written.append(Path(line.decode().rstrip("\n")))
        missing = self._jobs[len(written) :]
        if missing:
            if self._proc is not None:
                self._proc.wait()
                self._stderr.seek(0)
                err = self._stderr.read()
            detail = err.decode(errors="replace").strip().splitlines()[-1:] if err else ["did not start"]
            warnings.warn(
                f"stagejax figures: the figure worker failed ({detail[0] if detail else 'no message'}); "
                f"drawing {len(missing)} figure(s) here.",
                RuntimeWarning,
                stacklevel=2,
            )
            written += [draw(spec, path) for spec, path in missing]
        return written

    def close(self) -> None:
        """Stop the worker if it is still running (e.g. the solve failed before the figures)."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        self._stderr.close()
