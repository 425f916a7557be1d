"""Plain-text and Markdown tables of VLM-1 results beside the paper's values (paper Tables 3-8).

The functions take summaries (`stagejax.report.summarize`) and return strings; printing is the caller's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

MP_REF_KG = 12040.0
PAYLOAD_NOMINAL_KG = 129.0

# What the paper reports (its text around Tables 4/7 and Figs. 4-5; docs/model.md, "The three cases"): the
# paper's tables themselves are not available as data, so only the values stated in its text are here.
PAPER = {
    "nominal": {
        "payload_kg": PAYLOAD_NOMINAL_KG,
        "mp1_kg": MP_REF_KG,
        "mp2_kg": MP_REF_KG,
        "note": "VLM-1 as built (k1 = k2 = 1); the calibration target of ms3",
    },
    "1": {
        "payload_kg": 147.0,
        "mp1_kg": MP_REF_KG,
        "mp2_kg": MP_REF_KG - 3700.0,
        "note": "+14 % payload; mp2 about 3 700 kg (30 %) lower",
        "cycles": {"collocation": 17, "shooting": 15},
    },
    "2": {
        "payload_kg": 1.56 * PAYLOAD_NOMINAL_KG,
        "mp1_kg": None,
        "mp2_kg": None,
        "note": "+56 % payload (about 201 kg) with mp1 + mp2 = 24 080 kg",
    },
}

SCENARIO_LABELS = {"nominal": "nominal", "1": "scenario 1", "2": "scenario 2"}


def _num(value, fmt: str = ".1f", approx: bool = False) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    text = format(value, fmt)
    return f"~{text}" if approx else text


def _numeric(cell: str) -> bool:
    if cell in ("-", ""):
        return True
    try:
        float(cell.lstrip("~").split(" ")[0])
    except ValueError:
        return False
    return True


def format_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], title: str = "") -> str:
    """An aligned plain-text table: numeric columns right-aligned, text columns left-aligned.

    Arguments:
        headers: column titles (with units).
        rows: cells, converted with str().
        title: a line above the table.

    Returns:
        The table as lines joined by newlines (no trailing newline).
    """
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[j]) for row in cells) for j in range(len(headers))]
    right = [j > 0 and all(_numeric(row[j]) for row in cells[1:]) for j in range(len(headers))]

    def line(row):
        parts = [c.rjust(w) if r else c.ljust(w) for c, w, r in zip(row, widths, right, strict=True)]
        return "  ".join(parts).rstrip()

    rule = "  ".join("-" * w for w in widths)
    out = [title] if title else []
    out += [line(cells[0]), rule] + [line(row) for row in cells[1:]]
    return "\n".join(out)


def _paper(summary: Mapping[str, Any]) -> Mapping[str, Any]:
    return PAPER.get(str(summary["scenario"]), {})


def _paper_cycles(summary: Mapping[str, Any]):
    return _paper(summary).get("cycles", {}).get(summary["transcription"])


def mass_table(summary: Mapping[str, Any]) -> str:
    """Payload and propellant masses of one case beside the paper's (paper Tables 4/7)."""
    paper = _paper(summary)
    approx = summary["scenario"] != "nominal"
    total = summary["mp1_kg"] + summary["mp2_kg"]
    paper_total = 2 * MP_REF_KG if summary["scenario"] in ("nominal", "2") else None
    if summary["scenario"] == "1":
        paper_total = paper["mp1_kg"] + paper["mp2_kg"]
    rows = [
        ("payload [kg]", _num(summary["payload_kg"]), _num(paper.get("payload_kg"), ".1f", approx)),
        (
            "payload vs nominal 129.0 kg [%]",
            _num(100.0 * (summary["payload_kg"] / PAYLOAD_NOMINAL_KG - 1.0), "+.1f"),
            _num(100.0 * (paper["payload_kg"] / PAYLOAD_NOMINAL_KG - 1.0) if paper else None, "+.0f", approx),
        ),
        ("mp1 [kg]", _num(summary["mp1_kg"]), _num(paper.get("mp1_kg"))),
        ("mp2 [kg]", _num(summary["mp2_kg"]), _num(paper.get("mp2_kg"), ".1f", approx)),
        ("mp2 - 12 040 kg [kg]", _num(summary["mp2_kg"] - MP_REF_KG, "+.1f"), _paper_mp2_change(paper)),
        ("mp1 + mp2 [kg]", _num(total), _num(paper_total, ".1f", summary["scenario"] == "1")),
        ("ms3 (data file) [kg]", _num(summary["ms3_kg"]), "-"),
        ("lift-off mass [kg]", _num(summary["liftoff_mass_kg"]), "-"),
    ]
    for name, value in summary["propellant_margins_kg"].items():
        stage = name.replace("stage_", "stage-")
        rows.append((f"propellant margin at {stage} burnout [kg]", _num(value, ".3g"), "~0"))
    title = (
        f"Masses, {SCENARIO_LABELS.get(summary['scenario'], summary['scenario'])}, "
        f"{summary['transcription']} (paper Tables 4/7)"
    )
    return format_table(("quantity", "this run", "paper"), rows, title)


def _paper_mp2_change(paper):
    if not paper or paper.get("mp2_kg") is None:
        return "-"
    change = paper["mp2_kg"] - MP_REF_KG
    return _num(change, "+.0f", approx=change != 0.0)


_ORBIT_ROWS = (
    ("altitude [km]", "altitude_m", 1e-3, ".3f"),
    ("inertial speed [m/s]", "speed_m_s", 1.0, ".2f"),
    ("radial velocity [m/s]", "radial_velocity_m_s", 1.0, ".3f"),
    ("flight-path angle [deg]", "flight_path_angle_deg", 1.0, ".4f"),
    ("inclination [deg]", "inclination_deg", 1.0, ".4f"),
    ("eccentricity [-]", "eccentricity", 1.0, ".2e"),
)


def orbit_table(summary: Mapping[str, Any]) -> str:
    """Final orbit vs target, from the transcription's last node and from the re-simulation (Tables 5/8)."""
    rows = []
    for label, key, factor, fmt in _ORBIT_ROWS:
        target = summary["target"][key] * factor
        final = summary["final"][key] * factor
        resim = summary["resim_final"][key] * factor
        rows.append((label, _num(target, fmt), _num(final, fmt), _num(resim, fmt), _num(resim - target, fmt)))
    title = (
        f"Final orbit, {SCENARIO_LABELS.get(summary['scenario'], summary['scenario'])}, "
        f"{summary['transcription']} (paper Tables 5/8)"
    )
    return format_table(
        ("quantity", "target", "transcription", "re-simulation", "re-sim - target"), rows, title
    )


def solver_table(summary: Mapping[str, Any]) -> str:
    """NLP size (paper Tables 3/6) and solver outcome: cycles, compile and warm solve time."""
    nlp = summary["nlp"]
    rows = [
        ("segments per phase", summary["segments"], "-"),
        ("nodes", nlp["nodes"], "-"),
        ("variables", nlp["variables"], "-"),
        ("equality constraints", nlp["equalities"], "-"),
        ("inequality constraints", nlp["inequalities"], "-"),
        ("cycles", summary["cycles"], _num(_paper_cycles(summary), "d")),
        ("converged", "yes" if summary["converged"] else "NO", "yes"),
        ("compile time [s]", _num(summary["compile_s"]), "-"),
        (_solve_time_label(summary), _num(summary["solve_s"], ".2f"), "-"),
        ("launch yaw [deg]", _launch_yaw(summary), "-"),
    ]
    for program in summary.get("programs", ()):
        # Where each compiled program came from: compiled here, or loaded from the cache; "quick": code
        # compiled quickly for this run, the full compile done in the background (stagejax/_upgrade.py).
        quick = ", quick" if program.get("tier") == "quick" else ""
        rows.append(
            (f"program {program['name']}", f"{program['source']}{quick} ({program['seconds']:.2f} s)", "-")
        )
    title = (
        f"NLP and solver, {SCENARIO_LABELS.get(summary['scenario'], summary['scenario'])}, "
        f"{summary['transcription']} (paper Tables 3/6)"
    )
    text = format_table(("quantity", "this run", "paper"), rows, title)
    return f"{text}\nstatus: {summary['status']}"


def loads_table(summary: Mapping[str, Any]) -> str:
    """Largest dynamic pressure and axial load factor of the re-simulation beside the limits of the solve.

    A summary without these keys (written before they existed) gives "-" cells.
    """
    rows = []
    for label, key, when, limit, factor, fmt in (
        ("max dynamic pressure [kPa]", "resim_max_q_pa", "resim_max_q_time_s", "max_q_pa", 1e-3, ".3f"),
        (
            "max axial load factor [-]",
            "resim_max_axial_g",
            "resim_max_axial_g_time_s",
            "max_axial_g",
            1.0,
            ".3f",
        ),
    ):
        value, bound, at = summary.get(key), summary.get(limit), summary.get(when)
        rows.append(
            (
                label,
                _num(None if value is None else value * factor, fmt),
                _num(at, ".1f"),
                "none" if bound is None else _num(bound * factor, fmt),
                "-" if value is None or bound is None else _num(100.0 * (value / bound - 1.0), "+.3f"),
            )
        )
    title = (
        f"Structural loads (re-simulation), {SCENARIO_LABELS.get(summary['scenario'], summary['scenario'])}, "
        f"{summary['transcription']}"
    )
    return format_table(("quantity", "this run", "at [s]", "limit", "vs limit [%]"), rows, title)


def _launch_yaw(summary: Mapping[str, Any]) -> str:
    yaw = summary.get("launch_yaw_deg")
    branch = f"{summary['yaw_branch']} of east"
    return branch if yaw is None else f"{yaw:+.3f} ({branch})"


def case_report(summary: Mapping[str, Any]) -> str:
    """All the tables of one case, separated by blank lines."""
    tables = [mass_table(summary), orbit_table(summary), loads_table(summary), solver_table(summary)]
    return "\n\n".join(tables)


def _combined_rows(summaries: Sequence[Mapping[str, Any]]):
    rows = []
    for s in summaries:
        paper = _paper(s)
        approx = s["scenario"] != "nominal"
        resim, target = s["resim_final"], s["target"]
        rows.append(
            [
                SCENARIO_LABELS.get(s["scenario"], s["scenario"]),
                s["transcription"],
                _num(s["payload_kg"]),
                _num(paper.get("payload_kg"), ".1f", approx),
                _num(100.0 * (s["payload_kg"] / PAYLOAD_NOMINAL_KG - 1.0), "+.1f"),
                _num(s["mp1_kg"], ".0f"),
                _num(s["mp2_kg"], ".0f"),
                _num(paper.get("mp2_kg"), ".0f", approx and paper.get("mp2_kg") is not None),
                _num(1e-3 * (resim["altitude_m"] - target["altitude_m"]), "+.3f"),
                _num(resim["speed_m_s"] - target["speed_m_s"], "+.2f"),
                _num(resim["inclination_deg"] - target["inclination_deg"], "+.4f"),
                s["yaw_branch"],
                str(s["cycles"]),
                _num(_paper_cycles(s), "d"),
                "yes" if s["converged"] else "NO",
                _num(s["compile_s"], ".0f"),
                _num(s["solve_s"], ".2f"),
            ]
        )
    return rows


_COMBINED_HEADERS = (
    "case",
    "transcription",
    "payload [kg]",
    "paper [kg]",
    "vs 129 kg [%]",
    "mp1 [kg]",
    "mp2 [kg]",
    "paper mp2 [kg]",
    "re-sim dh [km]",
    "re-sim dV [m/s]",
    "re-sim di [deg]",
    "yaw",
    "cycles",
    "paper cycles",
    "converged",
    "compile [s]",
    "solve [s]",
)


def combined_table(summaries: Sequence[Mapping[str, Any]]) -> str:
    """One row per case beside the paper's payload, mp2 and cycle counts (paper Tables 4/5/7/8)."""
    title = "VLM-1 staging optimization: all cases (re-sim d*: re-simulated final orbit minus target)"
    return format_table(_COMBINED_HEADERS, _combined_rows(summaries), title)


def markdown_table(summaries: Sequence[Mapping[str, Any]]) -> str:
    """The combined table as GitHub Markdown (for the README), with a note on the paper's values."""
    rows = _combined_rows(summaries)
    lines = [
        "| " + " | ".join(_COMBINED_HEADERS) + " |",
        "|" + "|".join(["---"] * 2 + ["---:"] * 9 + ["---"] + ["---:"] * 2 + ["---"] + ["---:"] * 2) + "|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    segments = sorted({str(s["segments"]) for s in summaries})
    lines += [
        "",
        f"Segments per phase: {', '.join(segments)}. Paper values from its text (docs/model.md): "
        "nominal 129.0 kg; scenario 1: 147 kg, mp2 about 3 700 kg below 12 040 kg; scenario 2: +56 % "
        "(about 201 kg) with mp1 + mp2 = 24 080 kg; cycles 17 (collocation) and 15 (multiple shooting) "
        "in scenario 1. `re-sim d*`: the final orbit of an independent re-simulation of the optimal "
        "controls minus the target.",
    ]
    return "\n".join(lines) + "\n"


def _solve_time_label(summary: Mapping[str, Any]) -> str:
    # A first solve of its structure runs on the quick tier's code (stagejax/_upgrade.py), a few times
    # slower than the full program later runs load: the label says which the time is of.
    programs = summary.get("programs", ())
    quick = any(p["name"] == "solve" and p.get("tier") == "quick" for p in programs)
    return "solve time [s], quick code" if quick else "warm solve time [s]"
