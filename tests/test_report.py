"""Tests of stagejax.report that need no solve: table layout, strict JSON, Markdown and the Fig. 3 figure.

The summaries here are synthetic (every key of `REQUIRED_KEYS`, made-up values); `summarize` on a real
solution is tested in test_cli.py, on the one small-mesh solve that the CLI tests run.
"""

import copy
import json
import math

import pytest

from stagejax.report import (
    PAPER,
    REQUIRED_KEYS,
    case_report,
    combined_table,
    convergence_figures,
    format_table,
    markdown_table,
    propellant_figure,
    read_json,
    write_json,
)


def _orbit(altitude=300e3, speed=7725.8, inclination=3.0):
    return {
        "altitude_m": altitude,
        "speed_m_s": speed,
        "radial_velocity_m_s": 0.0,
        "flight_path_angle_deg": 0.0,
        "inclination_deg": inclination,
        "eccentricity": 1e-4,
    }


def _summary(scenario="1", transcription="collocation", payload=150.0, mp1=12040.0, mp2=8400.0):
    return {
        "scenario": scenario,
        "transcription": transcription,
        "segments": 10,
        "payload_kg": payload,
        "mp1_kg": mp1,
        "mp2_kg": mp2,
        "mp3_kg": 800.0,
        "ms3_kg": 120.0,
        "liftoff_mass_kg": 26000.0,
        "converged": True,
        "status": "converged: P <= eps_P and Q <= eps_Q",
        "cycles": 17,
        "compile_s": 50.0,
        "solve_s": 2.5,
        "nlp": {"variables": 800, "equalities": 760, "inequalities": 2, "nodes": 147},
        "final": _orbit(),
        "resim_final": _orbit(altitude=299.5e3, speed=7725.0, inclination=3.001),
        "target": _orbit(),
        "phase_end_times_s": [8.0, 15.0, 25.0, 84.0, 130.0, 400.0, 466.56],
        "propellant_margins_kg": {"stage_1": 0.0, "stage_2": 1e-9},
        "launch_yaw_deg": 2.0,
        "yaw_branch": "north",
        "history": {"P": [1e-20, 1e-22], "Q": [0.5, 1e-9], "payload_kg": [100.0, payload]},
        "max_q_pa": 40000.0,
        "max_axial_g": None,
        "resim_max_q_pa": 40012.0,
        "resim_max_q_time_s": 52.5,
        "resim_max_axial_g": 14.2,
        "resim_max_axial_g_time_s": 130.0,
    }


def _cases():
    return [_summary("nominal", t, 129.0, 12040.0, 12040.0) for t in ("collocation", "shooting")] + [
        _summary("1", t, 147.0) for t in ("collocation", "shooting")
    ]


def test_synthetic_summary_has_the_required_keys():
    # Guards the synthetic record itself: if REQUIRED_KEYS grows, these tests must grow with it.
    assert set(REQUIRED_KEYS) <= set(_summary())


def test_format_table_aligns_columns():
    text = format_table(("name", "value [kg]"), [("a", "1.0"), ("longer name", "123.45")], "Title")
    lines = text.splitlines()
    assert lines[0] == "Title"
    widths = {len(line) for line in lines[1:]}
    assert len(widths) == 1, "every row, the header and the rule have the same width"
    assert lines[3].endswith("   1.0") and lines[4].startswith("longer name")


def test_case_report_shows_run_and_paper_values():
    text = case_report(_summary())
    assert "Masses, scenario 1, collocation (paper Tables 4/7)" in text
    assert "(paper Tables 5/8)" in text and "(paper Tables 3/6)" in text
    payload_row = next(line for line in text.splitlines() if line.startswith("payload [kg]"))
    assert payload_row.split()[-2:] == ["150.0", "~147.0"]
    mp2_row = next(line for line in text.splitlines() if line.startswith("mp2 [kg]"))
    assert mp2_row.split()[-1] == "~8340.0", "paper: about 3 700 kg below 12 040 kg"
    cycles_row = next(line for line in text.splitlines() if line.startswith("cycles"))
    assert cycles_row.split()[-2:] == ["17", "17"], "paper: 17 cycles with collocation in scenario 1"
    altitude_row = next(line for line in text.splitlines() if line.startswith("altitude [km]"))
    assert altitude_row.split()[-4:] == ["300.000", "300.000", "299.500", "-0.500"]
    assert text.rstrip().endswith("status: converged: P <= eps_P and Q <= eps_Q")


def test_loads_table_shows_maxima_beside_limits():
    text = case_report(_summary())
    q_row = next(line for line in text.splitlines() if line.startswith("max dynamic pressure [kPa]"))
    assert q_row.split()[-4:] == ["40.012", "52.5", "40.000", "+0.030"]
    g_row = next(line for line in text.splitlines() if line.startswith("max axial load factor"))
    assert g_row.split()[-4:] == ["14.200", "130.0", "none", "-"]
    old = {k: v for k, v in _summary().items() if not k.startswith(("max_", "resim_max"))}
    old_row = next(line for line in case_report(old).splitlines() if line.startswith("max dynamic"))
    assert old_row.split()[-4:] == ["-", "-", "none", "-"], "a summary without the keys still prints"


def test_paper_values_match_the_papers_text():
    assert PAPER["nominal"]["payload_kg"] == 129.0
    assert PAPER["1"]["payload_kg"] == 147.0
    assert PAPER["1"]["mp2_kg"] == 12040.0 - 3700.0
    assert PAPER["2"]["payload_kg"] == pytest.approx(201.0, abs=0.5), "+56 % over 129.0 kg"


def test_combined_and_markdown_tables_have_one_row_per_case():
    cases = _cases()
    text = combined_table(cases)
    assert len(text.splitlines()) == 3 + len(cases)
    md = markdown_table(cases)
    table = [line for line in md.splitlines() if line.startswith("|")]
    assert len(table) == 2 + len(cases)
    assert len({line.count("|") for line in table}) == 1, "every Markdown row has the header's columns"
    assert "| nominal | collocation | 129.0 | 129.0 | +0.0 |" in md


def test_write_json_is_strict_and_round_trips(tmp_path):
    summary = _summary()
    summary["history"]["Q"].append(math.nan)
    path = write_json([summary, summary], tmp_path / "sub" / "r.json")
    json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    back = read_json(path)
    assert back[0]["history"]["Q"][-1] is None, "NaN is written as null"
    expected = copy.deepcopy(summary)
    expected["history"]["Q"][-1] = None
    assert back[1] == expected
    with pytest.raises(TypeError, match="cannot write"):
        write_json({"x": object()}, tmp_path / "bad.json")


def test_propellant_and_convergence_figures_are_written(tmp_path):
    cases = _cases() + [_summary("2", "shooting", 200.0, 10000.0, 14080.0)]
    paths = propellant_figure(cases, tmp_path)
    paths += propellant_figure(cases[2:], tmp_path, "without_nominal")
    paths += convergence_figures(cases[2:4], tmp_path, "scenario_1")
    assert [p.name for p in paths] == [
        "vlm1_propellant.png",
        "without_nominal.png",
        "scenario_1_optimality.png",
        "scenario_1_payload_history.png",
    ]
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


def _history_jobs(folder):
    from stagejax.report.figures import _convergence_jobs

    return _convergence_jobs(_cases()[2:4], folder, "case")


def test_figure_worker_draws_the_same_files_as_this_process(tmp_path):
    from stagejax.report._draw import draw
    from stagejax.report.figures import FigureWorker

    here = [draw(spec, path) for spec, path in _history_jobs(tmp_path / "here")]
    worker = FigureWorker()
    try:
        worker.send(_history_jobs(tmp_path / "there"))
        there = worker.result()
    finally:
        worker.close()
    assert (
        [p.name for p in there]
        == [p.name for p in here]
        == ["case_optimality.png", "case_payload_history.png"]
    )
    for a, b in zip(here, there, strict=True):
        assert a.read_bytes() == b.read_bytes()


def test_figure_worker_that_cannot_start_leaves_the_figures_to_this_process(tmp_path, monkeypatch):
    import sys

    from stagejax.report.figures import FigureWorker

    monkeypatch.setattr(sys, "executable", str(tmp_path / "no-python"))
    worker = FigureWorker()
    worker.send(_history_jobs(tmp_path))
    with pytest.warns(RuntimeWarning, match="figure worker failed .*drawing 2 figure"):
        paths = worker.result()
    worker.close()
    assert [p.name for p in paths] == ["case_optimality.png", "case_payload_history.png"]
    assert all(p.stat().st_size > 5000 for p in paths)


def test_solve_time_row_says_whether_it_ran_on_quick_code():
    def row(programs):
        text = case_report({**_summary(), "programs": programs})
        return next(line for line in text.splitlines() if "solve time" in line)

    quick = [{"name": "solve", "source": "compiled", "seconds": 7.0, "tier": "quick"}]
    full = [{"name": "solve", "source": "loaded", "seconds": 1.0, "tier": "full"}]
    assert row(quick).startswith("solve time [s], quick code")
    assert row(full).startswith("warm solve time [s]")
    assert row([]).startswith("warm solve time [s]")
    program_row = next(
        line
        for line in case_report({**_summary(), "programs": quick}).splitlines()
        if "program solve" in line
    )
    assert "compiled, quick (7.00 s)" in program_row
