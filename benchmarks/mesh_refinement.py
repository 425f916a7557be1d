"""Mesh refinement of the VLM-1 runs: payload and re-simulated final orbit at N and 2N segments per phase.

For each case and transcription the problem is solved from the default guess at `--segments N` and at
2N, and each optimum is re-simulated with `stagejax.simulate` (Dopri8, rtol 1e-11). Printed per run:
payload, optimal propellant masses, cycles, status, and the re-simulated orbit minus the target (altitude,
inertial speed); then the payload change from N to 2N, which the VLM-1 acceptance wants below 0.5 kg.

Run:  python benchmarks/mesh_refinement.py --segments 20 --cases nominal 1 2 --transcriptions collocation
"""

from __future__ import annotations

import argparse


def run(scenario: str, transcription: str, segments: int) -> dict:
    from stagejax import simulate
    from stagejax.report import summarize
    from stagejax.scenarios.vlm1 import solve_vlm1

    sol = solve_vlm1(scenario, transcription, segments)
    s = summarize(sol, scenario, transcription, resim=simulate(sol.problem, sol))
    return {
        "scenario": scenario,
        "transcription": transcription,
        "segments": segments,
        "payload_kg": s["payload_kg"],
        "mp1_kg": s["mp1_kg"],
        "mp2_kg": s["mp2_kg"],
        "cycles": s["cycles"],
        "status": s["status"],
        "resim_dh_m": s["resim_final"]["altitude_m"] - s["target"]["altitude_m"],
        "resim_dv_m_s": s["resim_final"]["speed_m_s"] - s["target"]["speed_m_s"],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", type=int, default=20, help="the coarse mesh N (the fine one is 2N)")
    ap.add_argument("--cases", nargs="+", default=["nominal", "1", "2"])
    ap.add_argument("--transcriptions", nargs="+", default=["collocation", "shooting"])
    ap.add_argument("--json", default=None, help="write the rows to this file")
    args = ap.parse_args(argv)

    rows = []
    print(
        f"{'case':8s} {'transcription':12s} {'N':>4s} {'payload kg':>11s} {'mp1 kg':>9s} {'mp2 kg':>9s} "
        f"{'cycles':>6s} {'resim dh m':>10s} {'resim dV m/s':>12s}  status"
    )
    for scenario in args.cases:
        for transcription in args.transcriptions:
            pair = []
            for segments in (args.segments, 2 * args.segments):
                r = run(scenario, transcription, segments)
                pair.append(r)
                rows.append(r)
                print(
                    f"{scenario:8s} {transcription:12s} {segments:4d} {r['payload_kg']:11.3f} "
                    f"{r['mp1_kg']:9.1f} {r['mp2_kg']:9.1f} {r['cycles']:6d} "
                    f"{r['resim_dh_m']:10.1f} {r['resim_dv_m_s']:12.3f}  "
                    f"{r['status']}",
                    flush=True,
                )
            change = pair[1]["payload_kg"] - pair[0]["payload_kg"]
            print(
                f"{'':8s} {transcription:12s} payload change {args.segments} -> {2 * args.segments}: "
                f"{change:+.3f} kg"
            )
    if args.json:
        from stagejax.report import write_json

        write_json(rows, args.json)


if __name__ == "__main__":
    main()
