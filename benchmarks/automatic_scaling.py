"""Automatic scaling (`NLP.scale`, `Problem(automatic_scale=...)`): what it changes, measured.

Part 1, Betts' Goddard rocket with nothing scaled (tests/helpers/goddard.py: ft, ft/s, slug, thrust in
lbf, objective in ft), 40 segments, `ESGRA()` defaults, both transcriptions: scaling off
(`state_scale=1`), automatic (the default for a problem without `state_scale`) and the user's scales
h0, sqrt(g h0), m0.

Part 2, VLM-1 scenarios 1 and 2 at 20 segments with `vlm1_solver()`: VLM-1's own non-dimensional scales
as given (the default), and the same problem with `automatic_scale=True` on top of them. Payload,
cycles, restoration steps and the best of three warm solves.

Run:  python benchmarks/automatic_scaling.py [--part goddard|vlm1|both] [--segments 20]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

# Solve times are of the fully optimised code: without this, a structure's first solve in a process runs
# on the quick tier (stagejax/_upgrade.py), and so does a second solve until the background upgrade lands.
os.environ.setdefault("STAGEJAX_QUICK_COMPILE", "off")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def goddard() -> None:
    from helpers.goddard import H0, H_FINAL_OPT, M0, T_MAX, G, goddard_problem

    import stagejax as sj

    print("| transcription | scaling | status | cycles | h(tf) [ft] | minus Betts [ft] |")
    print("|---|---|---|---:|---:|---:|")
    modes = [
        ("off (`state_scale=1`)", {"state_scale": 1.0}),
        ("automatic (default)", {}),
        ("the user's h0, sqrt(g h0), m0", {"state_scale": [H0, math.sqrt(G * H0), M0]}),
    ]
    for name, tr in [
        ("collocation", sj.HermiteSimpson(segments=40)),
        ("shooting", sj.MultipleShooting(segments=40)),
    ]:
        for mode, kw in modes:
            sol = sj.solve(goddard_problem(0.5 * T_MAX, 40.0, **kw), tr, sj.ESGRA())
            h = -float(sol.result.objective)
            print(
                f"| {name} | {mode} | {sol.status_name} | {sol.cycles} | {h:.3f} | {h - H_FINAL_OPT:+.3f} |",
                flush=True,
            )


def vlm1(segments: int) -> None:
    import stagejax as sj
    from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_solver, vlm1_transcription

    print("| scenario | transcription | scaling | status | payload [kg] | cycles | restorations | warm [s] |")
    print("|---|---|---|---|---:|---:|---:|---:|")
    for scenario in ("1", "2"):
        for transcription in ("collocation", "shooting"):
            for mode in ("VLM-1's own", "automatic on top"):
                problem = vlm1_problem(scenario)
                if mode != "VLM-1's own":
                    problem = problem.replace(automatic_scale=True)
                method = vlm1_transcription(transcription, segments)
                sol = sj.solve(problem, method, vlm1_solver())
                warm = min(sj.solve(problem, method, vlm1_solver()).solve_s for _ in range(3))
                print(
                    f"| {scenario} | {transcription} | {mode} | {sol.status_name} | "
                    f"{100.0 * float(sol.trajectory.p['kc']):.9f} | {sol.cycles} | "
                    f"{int(sol.result.restoration_steps)} | {warm:.3f} |",
                    flush=True,
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=["goddard", "vlm1", "both"], default="both")
    parser.add_argument("--segments", type=int, default=20, help="VLM-1 segments per phase (default 20)")
    args = parser.parse_args()
    if args.part in ("goddard", "both"):
        goddard()
    if args.part in ("vlm1", "both"):
        vlm1(args.segments)


if __name__ == "__main__":
    main()
