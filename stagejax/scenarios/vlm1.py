"""The VLM-1 staging-optimization problem (paper section "Staging optimization of VLM-1 launch vehicle").

The packaged data/vlm1.toml holds the vehicle of docs/model.md; the three cases of the paper
differ only in which sizing factors are free: nominal (none), scenario 1 (k2) and scenario 2 (k1 and k2
with mp1 + mp2 fixed, Eq. 28). The problem itself is the generic ascent of `ascent.py`.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..problem import Problem
from ._vlm1_cases import DEFAULT_SEGMENTS, SCENARIOS, TRANSCRIPTIONS
from ._vlm1_cases import SWEEP_SEGMENTS as SWEEP_SEGMENTS
from .ascent import AscentConstraints, AscentGuess, ascent_problem, has_limits
from .vehicle_data import VehicleData, load_vehicle_data

_FREE_SIZING = {"nominal": (), "1": ("k2",), "2": ("k1", "k2")}
STATE_NAMES = ("R", "l", "lat", "V_R", "V_l", "V_lat", "dmp1", "dmp2", "dmp3")
# The VLM-1 names of the generic pieces.
VLM1Guess = AscentGuess
VLM1Constraints = AscentConstraints


def vlm1_problem(
    scenario: str = "1",
    data: VehicleData | None = None,
    guess: AscentGuess | None = None,
    free_attitude: bool = False,
    max_q: float | None = None,
    max_axial_g: float | None = None,
) -> Problem:
    """The VLM-1 staging optimization as a multi-phase optimal control problem.

    Arguments:
        scenario: "nominal" (k1 = k2 = 1), "1" (k2 free) or "2" (k1, k2 free, mp1 + mp2 fixed).
        data: vehicle data; default the packaged data/vlm1.toml.
        guess: the initial guess of the named angles, the coast and kc (default AscentGuess()).
        free_attitude: free piecewise-linear pitch and yaw in the exo-atmospheric phases 6-7.
        max_q: dynamic-pressure limit [Pa] in the phases with aerodynamics (1-5), or None (no limit).
        max_axial_g: axial load-factor limit (T_vac - D) / (m g0) [-] in the burning phases, or None.

    Returns:
        The Problem.

    Raises:
        ValueError: for an unknown scenario, data that is not a 3-stage vehicle, or a limit that is not a
            positive finite number.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}.")
    data = load_vehicle_data() if data is None else data
    if data.vehicle.n_stages != 3:
        raise ValueError(f"the VLM-1 problem needs 3 stages; the data has {data.vehicle.n_stages}.")
    propellant_sum = (1, 2) if scenario == "2" else ()
    guess = AscentGuess() if guess is None else guess
    return ascent_problem(
        data,
        _FREE_SIZING[scenario],
        propellant_sum,
        guess,
        free_attitude,
        max_q=max_q,
        max_axial_g=max_axial_g,
    )


def write_calibrated_ms3(ms3: float, note: str, path: str | Path | None = None) -> Path:
    """Rewrite the stage-3 structural mass line `ms3 = ...` of a vehicle data file.

    Arguments:
        ms3: the calibrated value [kg].
        note: how it was obtained (written as the comment line above the value).
        path: the TOML file; default the packaged data/vlm1.toml.

    Returns:
        The path written.

    Raises:
        ValueError: if the file has no single `ms3 = ...` line.
    """
    path = Path(path) if path is not None else Path(__file__).parent / "data" / "vlm1.toml"
    text = path.read_text()
    pattern = re.compile(r"^(#[^\n]*\n)?ms3 = [^\n]*$", re.MULTILINE)
    if len(pattern.findall(text)) != 1:
        raise ValueError(f"{path} must hold exactly one line 'ms3 = ...'.")
    text = pattern.sub(f"# {note}\nms3 = {ms3:.6f}", text)
    path.write_text(text)
    return path


def vlm1_transcription(kind: str = "collocation", segments: int = DEFAULT_SEGMENTS, limits: bool = False):
    """The transcription of a VLM-1 run: "collocation" (Hermite-Simpson) or "shooting" (multiple shooting).

    With `limits` (a problem with structural limits, which are path constraints), shooting enforces them
    at the end of every integration step inside a segment too (`MultipleShooting(path_substeps=True)`),
    not only at its nodes, between which the dynamic pressure would otherwise peak above the limit;
    collocation enforces them at its nodes and midpoints either way.

    Raises:
        ValueError: for an unknown kind or a segment count below 1.
    """
    from ..transcription import HermiteSimpson, MultipleShooting

    if kind not in TRANSCRIPTIONS:
        raise ValueError(f"unknown transcription {kind!r}; choose one of {list(TRANSCRIPTIONS)}.")
    if not isinstance(segments, int) or segments < 1:
        raise ValueError(f"segments must be a positive integer; got {segments!r}.")
    if kind == "collocation":
        return HermiteSimpson(segments=segments)
    return MultipleShooting(segments=segments, path_substeps=bool(limits))


def solve_vlm1(
    scenario: str = "1",
    transcription: str = "collocation",
    segments: int = DEFAULT_SEGMENTS,
    data: VehicleData | None = None,
    solver=None,
    free_attitude: bool = False,
    problem: Problem | None = None,
    max_q: float | None = None,
    max_axial_g: float | None = None,
    guess=None,
    meanwhile=None,
):
    """Solve one VLM-1 case from the default guess (or a given decision vector).

    Arguments:
        scenario: "nominal", "1" or "2".
        transcription: "collocation" or "shooting".
        segments: segments per phase.
        data: vehicle data (default: the packaged file).
        solver: an ESGRA instance (default `vlm1_solver()`).
        free_attitude: free piecewise-linear pitch and yaw in the exo-atmospheric phases.
        problem: the problem of these arguments when the caller built it already (`vlm1_problem`).
        max_q: dynamic-pressure limit [Pa], or None (see `vlm1_problem`).
        max_axial_g: axial load-factor limit [-], or None (see `vlm1_problem`).
        guess: initial decision vector of this mesh (e.g. `solution.z` of the same case without limits,
            whose decision vector has the same layout); default the forward-simulated guess.
        meanwhile: called as `meanwhile(tp, z0)` while the solve's program compiles (see `stagejax.solve`).

    Returns:
        OCPSolution (see `stagejax.solve`).

    Raises:
        ValueError: for a bad scenario, transcription, mesh or limit.
    """
    from .._solve import solve

    if problem is None:
        problem = vlm1_problem(
            scenario, data=data, free_attitude=free_attitude, max_q=max_q, max_axial_g=max_axial_g
        )
    solver = vlm1_solver() if solver is None else solver
    method = vlm1_transcription(transcription, segments, has_limits(problem))
    return solve(problem, method, solver, guess=guess, meanwhile=meanwhile)


def vlm1_solver():
    """ESGRA as used for the VLM-1 runs: the default options (quasi-Newton direction) except eps_q = 1e-8.

    Q measures the optimality of the scaled problem; on VLM-1, Q = 1e-5 corresponds to about 0.001 kg of
    payload (docs/solver.md, Tolerances), so 1e-8 is far below anything the tables show.
    """
    from ..nlp import ESGRA

    return ESGRA(eps_q=1e-8)
