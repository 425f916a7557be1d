"""VLM-1 with structural limits (dynamic pressure, axial load factor): the limit functions against the
physics, the refusal of bad limits, and one constrained solve on the small mesh of tests/test_vlm1.py.

The solve is scenario 1, collocation, 5 segments per phase, q_max = 40 kPa (the unconstrained optimum
peaks near 48 kPa, so the limit is active). On this mesh the Hermite-Simpson points of the stage-1 burn
are about 6 s apart and the path inequality holds only there; the re-simulation (Dopri8, 1001 saved points
per phase) flies the optimal controls without the mesh, so its largest q may exceed the limit by the
discretisation error of the coarse mesh. Measured on this mesh: 40.150 kPa (+0.38 %) at 59.8 s, payload
141.29 kg against 144.85 kg without the limit (whose peak is 48.0 kPa at 55.4 s). `RESIM_Q_TOL` = 1.5 %
allows four times that excess; at the default 20 segments the acceptance runs of
benchmarks/results/2026-12-17-vlm1-limits.md are within 0.3 %.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from stagejax import cli
from stagejax._fingerprint import fingerprint
from stagejax._solve import _run
from stagejax.physics import us1976
from stagejax.report import REQUIRED_KEYS, loads_figure, loads_table, read_json, summarize, write_json
from stagejax.scenarios.ascent import StructuralLimits, problem_limits
from stagejax.scenarios.vehicle_data import load_vehicle_data
from stagejax.scenarios.vlm1 import solve_vlm1, vlm1_problem, vlm1_solver, vlm1_transcription
from stagejax.scenarios.vlm1_sweep import sweep_vlm1
from stagejax.transcription import transcribe

SEGMENTS = 5
MAX_Q = 40000.0
# Relative excess of the re-simulated max q over the limit allowed on the 5-segment mesh (module docstring).
RESIM_Q_TOL = 0.015


def _state(problem, altitude=11000.0, v_up=420.0, v_east=650.0, v_north=30.0, burnt=(3000.0, 0.0, 0.0)):
    x = np.array(problem.x0, dtype=float)
    x[0] += altitude
    x[3:6] = (v_up, v_east, v_north)
    x[6:9] = burnt
    return x


def test_limit_rows_match_the_physics_at_a_state():
    problem = vlm1_problem("1", max_q=MAX_Q, max_axial_g=6.0)
    data = load_vehicle_data()
    earth, vehicle = data.earth, data.vehicle
    x = _state(problem)
    p = problem.parameter_values()
    limits = problem.phases[3].path_ineq  # the stage-1 gravity turn: aerodynamics and thrust
    assert isinstance(limits, StructuralLimits)
    # Independently: V_A = V - Omega_E x r in the local frame (docs/model.md, Eq. 13), US 1976 density.
    R, lat = x[0], x[2]
    v_air = np.array([x[3], x[4] - float(earth.omega) * R * math.cos(lat), x[5]])
    rho = float(us1976(R - float(earth.radius)).density)
    q = 0.5 * rho * float(v_air @ v_air)
    assert 30e3 < q < 60e3, "a state near max q"
    mass = float(vehicle.liftoff_mass(jnp.ones(3), p["kc"])) - x[6]
    mach = math.sqrt(float(v_air @ v_air)) / float(us1976(R - float(earth.radius)).speed_of_sound)
    drag = q * float(vehicle.aero.coefficient(mach)) * float(vehicle.aero.sref)
    n = (float(vehicle.thrust_vac[0]) - drag) / (mass * float(earth.g0))
    rows = np.asarray(limits(0.0, jnp.asarray(x), jnp.zeros(2), p))
    np.testing.assert_allclose(rows, [q / MAX_Q - 1.0, n / 6.0 - 1.0], rtol=1e-12, atol=1e-12)


def test_limits_apply_where_they_mean_something():
    problem = vlm1_problem("1", max_q=MAX_Q, max_axial_g=6.0)
    rows = []
    for ph in problem.phases:
        lim = ph.path_ineq
        rows.append(None if lim is None else (lim.max_q is not None, lim.max_axial_g is not None))
    # q in phases 1-5 (aerodynamics), the load factor in the burning phases 1-5 and 7; the coast has none.
    assert rows == [(True, True)] * 5 + [None, (False, True)]
    assert problem_limits(problem) == {"max_q_pa": MAX_Q, "max_axial_g": 6.0}
    assert all(ph.path_ineq is None for ph in vlm1_problem("1").phases)
    assert problem_limits(vlm1_problem("1", max_q=MAX_Q)) == {"max_q_pa": MAX_Q, "max_axial_g": None}


def test_shooting_enforces_limits_between_its_nodes():
    # With limits, shooting checks them at the end of every integration step, not only at the nodes:
    # 4 steps per segment, so 4 * 5 + 1 path points per phase at 5 segments (collocation: 2 * 5 + 1).
    assert not vlm1_transcription("shooting", 5).path_substeps
    with_limits = transcribe(vlm1_problem("1", max_q=MAX_Q), vlm1_transcription("shooting", 5, limits=True))
    assert with_limits.method.path_substeps and with_limits.path.points[0] == 21
    colloc = transcribe(vlm1_problem("1", max_q=MAX_Q), vlm1_transcription("collocation", 5, limits=True))
    assert colloc.path.points[0] == 11


def test_a_new_limit_value_keeps_the_compiled_program():
    # The limits are array leaves: the solve program's key (structure, code, static values) is the same
    # for two values; without a limit the problem has other rows, hence another program.
    def key(**limits):
        tp = transcribe(vlm1_problem("1", **limits), vlm1_transcription("collocation", SEGMENTS))
        return fingerprint("solve", _run, (tp, np.zeros(tp.layout.size), vlm1_solver()), None)

    forty = key(max_q=40000.0, max_axial_g=10.0)
    assert forty is not None
    assert key(max_q=35000.0, max_axial_g=12.0) == forty
    assert key() != forty


@pytest.mark.parametrize("bad", [0.0, -40000.0, math.nan, math.inf, "40 kPa", True])
def test_bad_limits_raise_value_error_naming_the_option(bad):
    with pytest.raises(ValueError, match="max_q must be a positive finite number"):
        vlm1_problem("1", max_q=bad)
    with pytest.raises(ValueError, match="max_axial_g must be a positive finite number"):
        vlm1_problem("2", max_axial_g=bad)
    with pytest.raises(ValueError, match="max_q must be a positive finite number"):
        sweep_vlm1("2", {"r2": [0.13]}, max_q=bad, segments=SEGMENTS, out=None)


@pytest.mark.parametrize(
    "argv",
    [
        ["solve", "vlm1", "--max-q", "0"],
        ["solve", "vlm1", "--max-q", "-40000"],
        ["solve", "vlm1", "--max-q=-1e4"],
        ["solve", "vlm1", "--max-axial-g", "nan"],
        ["solve", "vlm1", "--max-axial-g", "inf"],
        ["solve", "vlm1", "--max-q", "40kPa"],
        ["sweep", "vlm1", "--grid", "r2=0.13", "--max-q", "0"],
    ],
)
def test_bad_limits_exit_2_with_one_line(argv, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    option = "--max-axial-g" if "--max-axial-g" in argv else "--max-q"
    assert err.startswith(f"stagejax: error: {option} must be a positive finite number"), err
    assert f"leave {option} out for no limit" in err


@pytest.fixture(scope="module")
def solves():
    free = solve_vlm1("1", "collocation", SEGMENTS)
    limited = solve_vlm1("1", "collocation", SEGMENTS, max_q=MAX_Q)
    return free, limited


@pytest.mark.slow
def test_max_q_limit_is_active_and_respected(solves):
    free, limited = solves
    assert free.success and limited.success, limited.status
    free_summary, summary = summarize(free, "1", "collocation"), summarize(limited, "1", "collocation")
    assert set(REQUIRED_KEYS) <= set(summary)
    assert summary["max_q_pa"] == MAX_Q and summary["max_axial_g"] is None
    assert free_summary["max_q_pa"] is None
    # Without the limit the peak is well above it; with it the payload is lower.
    assert free_summary["resim_max_q_pa"] > 1.1 * MAX_Q
    assert summary["payload_kg"] < free_summary["payload_kg"] - 0.1
    # At the path points: no row above 0 (beyond the solver's feasibility), and some rows at 0 with a
    # positive multiplier (the constraint is active).
    tp = limited.transcribed
    values = tp.path_values(limited.z)
    rows = np.concatenate([np.ravel(v["ineq"]) for v in values.values()])
    assert rows.max() <= 1e-8
    assert rows.max() >= -1e-8, "active at some point"
    mult = tp.path_multipliers(limited.result)
    assert max(float(np.max(m["ineq"])) for m in mult.values()) > 0.0
    # The dense re-simulation: at the limit, within the coarse mesh's tolerance.
    excess = summary["resim_max_q_pa"] / MAX_Q - 1.0
    assert -RESIM_Q_TOL < excess < RESIM_Q_TOL, excess
    assert 0.0 < summary["resim_max_q_time_s"] < summary["phase_end_times_s"][4]


@pytest.mark.slow
def test_loads_figure_and_json(solves, tmp_path):
    _, limited = solves
    summary = summarize(limited, "1", "collocation")
    (path,) = loads_figure(limited, tmp_path, "limited")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000
    back = read_json(write_json(summary, tmp_path / "limited.json"))
    assert back["max_q_pa"] == MAX_Q and back["max_axial_g"] is None
    assert back["resim_max_q_pa"] == pytest.approx(summary["resim_max_q_pa"])
    assert "max dynamic pressure [kPa]" in loads_table(back)
