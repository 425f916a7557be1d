"""Tests of the `stagejax` command line and of `summarize` on one small-mesh VLM-1 solve.

Argument errors are checked through `main([...])` (exit code 2 and a one-line message, no traceback). One
scenario-1 collocation solve with 5 segments per phase runs once for the module (module-scoped fixture,
about a minute of compilation); the solve, calibrate and report tests reuse it: calibrate and report get it
through a stand-in for `solve_vlm1`, so they test their plumbing, not six more solves.
"""

import contextlib
import io
import shutil

import equinox as eqx
import jax.numpy as jnp
import pytest

import stagejax.scenarios.vlm1 as vlm1_module
from stagejax import cli
from stagejax.report import REQUIRED_KEYS, read_json, summarize
from stagejax.report.json_io import ORBIT_KEYS
from stagejax.scenarios.vehicle_data import DEFAULT_PATH, load_vehicle_data

SEGMENTS = 5


def _error_line(capsys):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["solve", "vlm1", "--scenario", "3"], "argument --scenario: invalid choice: '3'"),
        (["solve", "vlm1", "--transcription", "euler"], "argument --transcription: invalid choice"),
        (["solve", "vlm2"], "invalid choice: 'vlm2'"),
        (["solve", "vlm1", "--segments", "0"], "--segments must be a positive integer"),
        (["solve", "vlm1", "--segments", "-3"], "--segments must be a positive integer"),
        (["report", "vlm1", "--segments", "two"], "--segments must be a positive integer"),
        (["calibrate", "vlm1", "--segments", "-1"], "--segments must be a positive integer"),
        ([], "the following arguments are required"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys):
    assert cli.main(argv) == 2
    err = _error_line(capsys)
    assert err.startswith("stagejax: error: ") and message in err


def test_bad_data_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_PATH.read_text().replace("r = 0.141", "r = 1.5", 1))
    assert cli.main(["solve", "vlm1", "--data", str(bad)]) == 2
    err = _error_line(capsys)
    assert "stages[1].r: got 1.5; expected a structural ratio in [0, 1)" in err
    assert cli.main(["calibrate", "vlm1", "--data", str(tmp_path / "missing.toml")]) == 2
    assert "No such file" in _error_line(capsys)
    (tmp_path / "broken.toml").write_text("mu = = 3\n")
    assert cli.main(["report", "vlm1", "--data", str(tmp_path / "broken.toml")]) == 2
    assert "not valid TOML" in _error_line(capsys)


def test_help_exits_0(capsys):
    assert cli.main(["solve", "--help"]) == 0
    assert "--free-attitude" in capsys.readouterr().out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One `stagejax solve vlm1 --scenario 1 --segments 5` through main(); the OCPSolution is kept."""
    out = tmp_path_factory.mktemp("solve")
    solutions = []
    solve_vlm1 = vlm1_module.solve_vlm1

    def keep(*args, **kwargs):
        solutions.append(solve_vlm1(*args, **kwargs))
        return solutions[-1]

    stdout, stderr = io.StringIO(), io.StringIO()
    with (
        pytest.MonkeyPatch.context() as mp,
        contextlib.redirect_stdout(stdout),
        contextlib.redirect_stderr(stderr),
    ):
        mp.setattr(vlm1_module, "solve_vlm1", keep)  # the command imports it from there when it runs
        code = cli.main(["solve", "vlm1", "--scenario", "1", "--segments", str(SEGMENTS), "--out", str(out)])
    (solution,) = solutions
    return {
        "code": code,
        "stdout": stdout.getvalue(),
        "stderr": stderr.getvalue(),
        "out": out,
        "json": read_json(out / "vlm1_1_collocation.json"),
        "solution": solution,
    }


def _check_orbit(record):
    assert set(ORBIT_KEYS) <= set(record)
    assert all(type(record[k]) is float for k in ORBIT_KEYS)


@pytest.mark.slow
def test_solve_writes_json_with_the_schema(run):
    s = run["json"]
    missing = set(REQUIRED_KEYS) - set(s)
    assert not missing, f"missing keys {missing}"
    assert (s["scenario"], s["transcription"], s["segments"]) == ("1", "collocation", SEGMENTS)
    for key in ("payload_kg", "mp1_kg", "mp2_kg", "ms3_kg", "liftoff_mass_kg", "compile_s", "solve_s"):
        assert type(s[key]) is float, key
    assert type(s["converged"]) is bool and type(s["status"]) is str and s["status"]
    assert type(s["cycles"]) is int and s["cycles"] >= 0
    assert set(s["nlp"]) == {"variables", "equalities", "inequalities", "nodes"}
    assert all(type(v) is int and v > 0 for v in s["nlp"].values())
    assert s["nlp"]["inequalities"] == 2, "Eq. 22 at stage-1 and stage-2 burnout"
    for key in ("final", "resim_final", "target"):
        _check_orbit(s[key])
    assert len(s["phase_end_times_s"]) == 7 and all(type(t) is float for t in s["phase_end_times_s"])
    assert set(s["propellant_margins_kg"]) == {"stage_1", "stage_2"}
    assert s["yaw_branch"] in ("north", "south")
    hist = s["history"]
    assert set(hist) >= {"P", "Q", "payload_kg"}
    assert len(hist["P"]) == len(hist["Q"]) == len(hist["payload_kg"]) == s["cycles"] + 1
    # Exit code and printed status follow convergence, whichever way the solve went.
    assert run["code"] == (0 if s["converged"] else 1)
    if not s["converged"]:
        assert s["status"] in run["stderr"]


@pytest.mark.slow
def test_solve_prints_the_tables_and_writes_the_figures(run):
    text = run["stdout"]
    for title in ("(paper Tables 4/7)", "(paper Tables 5/8)", "Structural loads", "(paper Tables 3/6)"):
        assert title in text
    names = [
        f"vlm1_1_collocation_{k}.png"
        for k in ("pitch", "yaw", "altitude", "velocity", "loads", "optimality", "payload_history")
    ]
    for name in names:
        path = run["out"] / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert path.stat().st_size > 5000, name
        assert f"wrote {path}" in text


@pytest.mark.slow
def test_small_solve_converges(run):
    assert run["json"]["converged"], run["json"]["status"]
    assert run["code"] == 0


@pytest.mark.slow
def test_summarize_masses_orbit_and_margins(run):
    solution = run["solution"]
    s = summarize(solution, "1", "collocation")
    p = solution.trajectory.p
    assert s["payload_kg"] == pytest.approx(float(p["kc"]) * 100.0, rel=1e-14), "mc_ref = 100 kg"
    assert s["mp2_kg"] == pytest.approx(float(p["k2"]) * 12040.0, rel=1e-14)
    assert s["mp1_kg"] == 12040.0, "stage 1 is as built in scenario 1"
    assert s["ms3_kg"] == float(load_vehicle_data().vehicle.ms0[2])
    # The summary of the CLI run is the same record (up to the timing-independent keys).
    assert s["payload_kg"] == run["json"]["payload_kg"] and s["nlp"] == run["json"]["nlp"]
    # With 4-5 Hermite-Simpson segments per phase the mesh is coarse: the re-simulated end state differed by
    # about 2.5 km and 8 m/s from the transcribed one when this test was written. The bounds are a few
    # times that; at the default 20 segments the gap is far smaller.
    resim, target = s["resim_final"], s["target"]
    assert abs(resim["altitude_m"] - target["altitude_m"]) < 10e3
    assert abs(resim["speed_m_s"] - target["speed_m_s"]) < 30.0
    assert abs(resim["radial_velocity_m_s"]) < 30.0
    assert abs(resim["inclination_deg"] - target["inclination_deg"]) < 0.1
    # The transcription's own end node meets Eq. 21 to the solver's feasibility tolerance.
    final = s["final"]
    assert abs(final["altitude_m"] - target["altitude_m"]) < 1.0
    assert abs(final["speed_m_s"] - target["speed_m_s"]) < 1e-2
    # Eq. 22 holds at the returned (feasible) point: burnt <= loaded, to round-off.
    assert all(m >= -1e-6 for m in s["propellant_margins_kg"].values()), s["propellant_margins_kg"]


def _replay(solution):
    """A stand-in for solve_vlm1 that returns the fixture's solution (records what it was asked)."""
    calls = []

    def fake(*args, **kwargs):
        calls.append((args, kwargs))
        return solution

    return fake, calls


def _converged(solution):
    return eqx.tree_at(lambda s: s.result.success, solution, jnp.asarray(True))


@pytest.mark.slow
def test_calibrate_writes_ms3_from_payload_plus_ms3(run, tmp_path, monkeypatch, capsys):
    data = tmp_path / "vlm1.toml"
    shutil.copy(DEFAULT_PATH, data)
    solution = _converged(run["solution"])
    fake, calls = _replay(solution)
    monkeypatch.setattr(vlm1_module, "solve_vlm1", fake)
    payload = float(solution.trajectory.p["kc"]) * 100.0
    ms3 = float(load_vehicle_data(data).vehicle.ms0[2])
    expected = payload + ms3 - 129.0

    before = data.read_text()
    assert cli.main(["calibrate", "vlm1", "--segments", "4", "--data", str(data), "--dry-run"]) == 0
    assert data.read_text() == before, "--dry-run writes nothing"
    assert (
        f"calibrated ms3 = ({payload + ms3:.3f} - 129.000) kg = {expected:.3f} kg" in capsys.readouterr().out
    )

    assert cli.main(["calibrate", "vlm1", "--segments", "4", "--data", str(data)]) == 0
    assert float(load_vehicle_data(data).vehicle.ms0[2]) == pytest.approx(expected, abs=1e-6)
    text = data.read_text()
    assert "by `stagejax calibrate vlm1`" in text and "collocation, 4 segments per phase" in text
    assert f"payload + ms3 = {payload + ms3:.6f} kg" in text
    assert [c[0][0] for c in calls] == ["nominal"] * 3, "two calibration solves and one check"
    assert "check: nominal payload" in capsys.readouterr().out


@pytest.mark.slow
def test_calibrate_refuses_an_unconverged_solve(run, tmp_path, monkeypatch, capsys):
    data = tmp_path / "vlm1.toml"
    shutil.copy(DEFAULT_PATH, data)
    unconverged = eqx.tree_at(lambda s: s.result.success, run["solution"], jnp.asarray(False))
    monkeypatch.setattr(vlm1_module, "solve_vlm1", _replay(unconverged)[0])
    before = data.read_text()
    assert cli.main(["calibrate", "vlm1", "--segments", "4", "--data", str(data)]) == 1
    assert data.read_text() == before
    assert "did not converge" in capsys.readouterr().err


@pytest.mark.slow
def test_report_runs_six_cases_and_writes_json_markdown_figures(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(vlm1_module, "solve_vlm1", _replay(_converged(run["solution"]))[0])
    assert cli.main(["report", "vlm1", "--segments", "4", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "VLM-1 staging optimization: all cases" in out
    results = read_json(tmp_path / "results.json")
    assert [(r["scenario"], r["transcription"]) for r in results] == [
        (s, t) for s in ("nominal", "1", "2") for t in ("collocation", "shooting")
    ]
    md = (tmp_path / "results.md").read_text()
    assert sum(line.startswith("| ") for line in md.splitlines()) == 7
    assert (tmp_path / "vlm1_propellant.png").stat().st_size > 5000
    # Per case: pitch, yaw, altitude, velocity, loads, optimality, payload history; per scenario the two
    # convergence figures; the propellant figure.
    assert len(list(tmp_path.glob("*.png"))) == 6 * 7 + 3 * 2 + 1
