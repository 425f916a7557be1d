"""Results summary of one VLM-1 solve as plain, JSON-serialisable Python, and its JSON files.

`summarize` turns an `OCPSolution` into a flat record of what the paper reports for each case: payload and
propellant masses (paper Tables 4/7), the final orbit from the transcription and from the independent
re-simulation against the target (Tables 5/8), the NLP size (Tables 3/6) and the per-cycle history
(Figs. 4-5/10-11). Every number is a plain float or int, so `json.dump` takes the record as it is.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

ORBIT_KEYS = (
    "altitude_m",
    "speed_m_s",
    "radial_velocity_m_s",
    "flight_path_angle_deg",
    "inclination_deg",
    "eccentricity",
)

REQUIRED_KEYS = (
    "scenario",
    "transcription",
    "segments",
    "payload_kg",
    "mp1_kg",
    "mp2_kg",
    "ms3_kg",
    "liftoff_mass_kg",
    "converged",
    "status",
    "cycles",
    "compile_s",
    "solve_s",
    "nlp",
    "final",
    "resim_final",
    "target",
    "phase_end_times_s",
    "propellant_margins_kg",
    "yaw_branch",
    "history",
    "max_q_pa",
    "max_axial_g",
    "resim_max_q_pa",
    "resim_max_axial_g",
)


def _float(x) -> float:
    return float(np.asarray(x))


def _orbit_values(earth, x) -> dict:
    from ..physics import orbit_of

    orbit = orbit_of(earth, x)
    return {
        "altitude_m": orbit.altitude,
        "speed_m_s": orbit.speed,
        "radial_velocity_m_s": orbit.radial_velocity,
        "flight_path_angle_deg": orbit.flight_path_angle,
        "inclination_deg": orbit.inclination,
        "eccentricity": orbit.eccentricity,
    }


def _orbit_record(values: dict) -> dict[str, float]:
    out = {key: _float(values[key]) for key in ORBIT_KEYS}
    for key in ("flight_path_angle_deg", "inclination_deg"):
        out[key] = math.degrees(out[key])
    return out


def orbit_record(earth, x) -> dict[str, float]:
    """Final-orbit quantities of one state in the units of the paper's Tables 5/8.

    Arguments:
        earth: the central body (`stagejax.physics.earth.Earth`).
        x: state (R, l, lat, V_R, V_l, V_lat, ...) in SI units and radians.

    Returns:
        dict with the keys of `ORBIT_KEYS` (metres, m/s, degrees, eccentricity [-]).
    """
    return _orbit_record(_orbit_values(earth, np.asarray(x)))


def _target_values(data) -> dict:
    return {
        "altitude_m": data.target.altitude,
        "speed_m_s": data.target.speed(data.earth),
        "inclination_deg": data.target.inclination,
    }


def _target(values: dict) -> dict[str, float]:
    return {
        "altitude_m": _float(values["altitude_m"]),
        "speed_m_s": _float(values["speed_m_s"]),
        "radial_velocity_m_s": 0.0,
        "flight_path_angle_deg": 0.0,
        "inclination_deg": math.degrees(_float(values["inclination_deg"])),
        "eccentricity": 0.0,
    }


def target_record(data) -> dict[str, float]:
    """The target orbit (paper Eq. 27) with the keys of `orbit_record`: circular, so V_R = gamma = e = 0."""
    return _target(_target_values(data))


def _summary_numbers(data, p, x_final, x_resim) -> dict:
    # Everything the summary computes with the model's JAX functions, as one compiled program.
    vehicle = data.vehicle
    sizing = vehicle.sizing_from(p)
    return {
        "mp": vehicle.propellant_mass(sizing),
        "ms": vehicle.structural_mass(sizing),
        "mc_ref": vehicle.mc_ref,
        "ms3": vehicle.ms0[2],
        "liftoff": vehicle.liftoff_mass(sizing, p["kc"]),
        "final": _orbit_values(data.earth, x_final),
        "resim_final": _orbit_values(data.earth, x_resim),
        "target": _target_values(data),
    }


def _loads(problem, phases, p):
    from ..scenarios.ascent import flight_loads

    loads = flight_loads(problem, phases, p)
    return {key: [phase[key] for phase in loads] for key in ("q_pa", "axial_g")}


def load_histories(problem, resim, p) -> dict[str, list[np.ndarray]]:
    """Dynamic pressure [Pa] and axial load factor [-] at the re-simulation's saved points, per phase.

    Arguments:
        problem: the ascent problem.
        resim: its `Resimulation` (saved points: `simulate(..., points=)` per phase, 1001 by default).
        p: the parameter dict of the solution.

    Returns:
        {"t_s": [...], "q_pa": [...], "axial_g": [...]}, one (k,) array per phase.
    """
    loads = jax.tree.map(np.asarray, _loads_program(problem, resim, p)(problem, list(resim.phases), p))
    loads["t_s"] = [np.asarray(h.t) for h in resim.phases]
    return loads


def _loads_program(problem, resim, p):
    from .._cache import compile_program

    return compile_program("ascent_loads", _loads, problem, list(resim.phases), p)


def _summary_args(data, traj, resim) -> tuple:
    return (data, traj.p, traj.phases[-1].x[-1], resim.phases[-1].x[-1])


def _unpack(tp, z):
    return tp.unpack(z)


def compile_summary_programs(tp, z, data=None) -> None:
    """Get the compiled programs `summarize` runs on a solution, from a decision vector `z` of its layout.

    The command line calls it with the guess while the solve's program compiles (`solve(...,
    meanwhile=)`): the re-simulation (of the guess; its integration is the guess's program), the summary
    numbers and the load histories are then compiled while the other core is busy, not after the solve.
    The programs depend on the structure of their arguments only, so the solution's values find them.
    """
    from .._cache import compile_program
    from .._solve import simulate

    problem = tp.problem
    data = _vehicle_data(problem, data)
    traj = compile_program("unpack", _unpack, tp, z)(tp, z)
    resim = simulate(problem, traj)
    compile_program("vlm1_summary", _summary_numbers, *_summary_args(data, traj, resim))
    _loads_program(problem, resim, traj.p)


def _vehicle_data(problem, data=None):
    """`data`, else the vehicle data the problem's constraints were built from, else the packaged data."""
    from ..scenarios.vehicle_data import load_vehicle_data

    if data is None:
        data = _problem_data(problem)
    return load_vehicle_data() if data is None else data


def _problem_data(problem):
    # The VLM-1 constraints carry the vehicle data they were built from; reading it there keeps the
    # summary consistent with a solve from a non-default data file.
    owner = getattr(problem.equality, "__self__", None)
    return getattr(owner, "data", None)


def summarize(solution, scenario: str, transcription: str, data=None, resim=None) -> dict[str, Any]:
    """Summary of one VLM-1 solve in plain Python (JSON-serialisable).

    Arguments:
        solution: the `OCPSolution` of `solve_vlm1`.
        scenario: "nominal", "1" or "2" (recorded as given).
        transcription: "collocation" or "shooting" (recorded as given).
        data: the vehicle data the problem was built from; default the data inside the problem's
            constraints, else the packaged data/vlm1.toml.
        resim: the `Resimulation` of the solution; default `simulate(problem, solution)` (a few seconds).

    Returns:
        dict with the keys of `REQUIRED_KEYS` and a few more: masses in kg, final orbit from the
        transcription's last node (`final`) and from the re-simulation (`resim_final`) against the target,
        NLP size, phase end times [s], propellant margins mp - burnt at the burnout of each stage whose
        burn is optimised (~0 when Eq. 22 is active), the branch of the launch yaw ("north"/"south" of
        east), and the per-cycle history of P, Q and the payload; the structural limits of the problem
        (`max_q_pa`, `max_axial_g`, None where absent) and the largest dynamic pressure and axial load
        factor of the re-simulation at its saved points (1001 per phase by default) with their times
        (`resim_max_q_pa`, `resim_max_axial_g`, `..._time_s`).
    """
    from .._solve import history_arrays, simulate

    problem = solution.problem
    data = _vehicle_data(problem, data)
    if resim is None:
        resim = simulate(problem, solution)
    traj = solution.trajectory
    args = _summary_args(data, traj, resim)
    from .._cache import compile_program

    numbers = compile_program("vlm1_summary", _summary_numbers, *args)(*args)
    numbers = jax.tree.map(np.asarray, numbers)
    vehicle = data.vehicle
    p = {k: _float(v) for k, v in traj.p.items()}
    mp, ms, mc_ref = numbers["mp"], numbers["ms"], _float(numbers["mc_ref"])
    layout = solution.transcribed.layout

    margins = {}
    for stage in range(vehicle.n_stages):
        burning = [i for i, row in enumerate(data.phases) if row.burning == stage + 1]
        if burning and data.stage_burn_times[stage] is None:
            burnt = _float(traj.phases[burning[-1]].x[-1, 6 + stage])
            margins[f"stage_{stage + 1}"] = float(mp[stage]) - burnt

    launch_yaw = _float(traj.phases[0].u[0, 1])
    history = history_arrays(solution.result)
    segments = sorted(set(layout.segments))
    resim_eq = np.asarray(resim.equality, dtype=float)
    from ..scenarios.ascent import problem_limits

    loads = load_histories(problem, resim, traj.p)
    limits = problem_limits(problem)
    return {
        "scenario": str(scenario),
        "transcription": str(transcription),
        "segments": int(segments[0]) if len(segments) == 1 else [int(s) for s in layout.segments],
        "payload_kg": p["kc"] * mc_ref,
        "mp1_kg": float(mp[0]),
        "mp2_kg": float(mp[1]),
        "mp3_kg": float(mp[2]),
        "ms_kg": [float(m) for m in ms],
        "ms3_kg": _float(numbers["ms3"]),
        "liftoff_mass_kg": _float(numbers["liftoff"]),
        "parameters": p,
        "converged": bool(solution.success),
        "status": str(solution.result.message),
        "cycles": int(solution.cycles),
        "compile_s": float(solution.compile_s),
        "solve_s": float(solution.solve_s),
        "nlp": {
            "variables": int(layout.size),
            "equalities": int(solution.transcribed.num_eq),
            "inequalities": int(solution.transcribed.num_ineq),
            "nodes": int(sum(layout.points)),
        },
        "final": _orbit_record(numbers["final"]),
        "resim_final": _orbit_record(numbers["resim_final"]),
        "resim_max_equality_residual": float(np.max(np.abs(resim_eq))) if resim_eq.size else 0.0,
        "resim_integrated": bool(np.all(np.asarray(resim.integrated))),
        "target": _target(numbers["target"]),
        "max_q_pa": limits["max_q_pa"],
        "max_axial_g": limits["max_axial_g"],
        "resim_max_q_pa": float(max(np.max(q) for q in loads["q_pa"])),
        "resim_max_q_time_s": _time_of_max(loads["t_s"], loads["q_pa"]),
        "resim_max_axial_g": float(max(np.max(n) for n in loads["axial_g"])),
        "resim_max_axial_g_time_s": _time_of_max(loads["t_s"], loads["axial_g"]),
        "phase_names": [ph.name for ph in traj.phases],
        "phase_end_times_s": [float(t) for t in np.asarray(traj.phase_end_times)],
        "propellant_margins_kg": margins,
        "launch_yaw_deg": math.degrees(launch_yaw),
        "yaw_branch": "north" if launch_yaw >= 0.0 else "south",
        "history": {
            "P": [float(v) for v in history["P"]],
            "Q": [float(v) for v in history["Q"]],
            "payload_kg": [-float(v) * mc_ref for v in history["f"]],
        },
    }


def _time_of_max(times, values) -> float:
    t, v = np.concatenate(times), np.concatenate(values)
    return float(t[np.argmax(v)])


def _plain(value):
    # Strict JSON has no NaN/Infinity: a diverged run records them as null rather than an invalid file.
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float | np.floating | np.integer):
        value = value.item() if isinstance(value, np.generic) else value
        if isinstance(value, float) and not math.isfinite(value):
            return None
        return value
    raise TypeError(f"cannot write {type(value).__name__} to JSON: {value!r}")


def write_json(record: Mapping[str, Any] | Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """Write a summary (or a list of summaries) as indented, strict JSON (non-finite floats -> null).

    Arguments:
        record: what `summarize` returns, or a list of those.
        path: the file; its folder is created.

    Returns:
        The path written.

    Raises:
        TypeError: for a value that is not plain Python.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_plain(record), indent=2, allow_nan=False) + "\n")
    return path


def read_json(path: str | Path):
    """Read a file written by `write_json`."""
    return json.loads(Path(path).read_text())
