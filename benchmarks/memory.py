"""Peak resident memory of one VLM-1 solve, each measurement in a fresh Python process.

`resource.getrusage(RUSAGE_SELF).ru_maxrss` (kilobytes on Linux) is the high-water mark of the whole
process, so every measurement runs in its own subprocess:

* baseline: import jax and stagejax only (the floor every run pays);
* solve: transcribe, guess, compile and run one solve (the peak is usually the XLA compilation);
* sweep: 64 cases (8 x 8 of stage-2 ms0, r) through `stagejax.sweep_vlm1`.

Run:  python benchmarks/memory.py --scenario 1 --segments 10
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def _peak_mib() -> float:
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform != "darwin" else rss / 2**20


def child(kind: str, scenario: str, transcription: str, segments: int, cpus: int = 2) -> dict:
    """The measurement itself (runs inside the subprocess)."""
    sys.path.insert(0, HERE)
    import vlm1_solve

    vlm1_solve.pin_cpus(cpus)
    import jax  # noqa: F401

    import stagejax  # noqa: F401

    out = {"kind": kind}
    if kind == "solve":
        prep = vlm1_solve.prepare(scenario, transcription, segments)
        out["after_compile_mib"] = _peak_mib()
        result, times = vlm1_solve.time_solves(prep, 1)
        out["payload_kg"] = vlm1_solve.summarize(prep, result, times)["payload_kg"]
    elif kind == "sweep":
        # 64 technology levels: 8 x 8 of stage-2 ms0 and r.
        import numpy as np

        from stagejax.scenarios import sweep_vlm1

        grid = {"ms02": np.linspace(300.0, 460.0, 8), "r2": np.linspace(0.11, 0.16, 8)}
        sweep_vlm1(
            scenario,
            grid,
            transcription=transcription,
            segments=segments,
            batch=32,
            out=None,
            progress=False,
            figures=False,
        )
        out["cases"] = 64
    out["peak_mib"] = _peak_mib()
    return out


def measure(kind, scenario, transcription, segments) -> dict:
    """Run `child` in a fresh interpreter and return its record."""
    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        "--child",
        kind,
        "--scenario",
        scenario,
        "--transcription",
        transcription,
        "--segments",
        str(segments),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"kind": kind, "error": (proc.stderr or proc.stdout)[-2000:]}
    return json.loads(lines[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description="peak resident memory of a VLM-1 solve (fresh process each)")
    ap.add_argument("--scenario", default="1", choices=["nominal", "1", "2"])
    ap.add_argument("--transcription", default="collocation", choices=["collocation", "shooting"])
    ap.add_argument("--segments", type=int, default=None, help="default DEFAULT_SEGMENTS")
    ap.add_argument("--skip-sweep", action="store_true")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.segments is None:
        from stagejax.scenarios.vlm1 import DEFAULT_SEGMENTS

        args.segments = DEFAULT_SEGMENTS
    if args.child:
        print(json.dumps(child(args.child, args.scenario, args.transcription, args.segments)))
        return
    kinds = ["baseline", "solve"] + ([] if args.skip_sweep else ["sweep"])
    records = {k: measure(k, args.scenario, args.transcription, args.segments) for k in kinds}
    base = records["baseline"].get("peak_mib", float("nan"))
    print(f"scenario {args.scenario}, {args.transcription}, {args.segments} segments/phase (ru_maxrss, MiB)")
    for kind, rec in records.items():
        if "error" in rec and "peak_mib" not in rec:
            print(f"{kind:<9} failed: {rec['error'].strip().splitlines()[-1]}")
        elif kind == "sweep" and not rec.get("available", True):
            print("sweep     sweep not available (no stagejax.sweep entry point yet)")
        else:
            extra = f"  (+{rec['peak_mib'] - base:.0f} over baseline)" if kind != "baseline" else ""
            if "after_compile_mib" in rec:
                extra += f"; after compile {rec['after_compile_mib']:.0f}"
            if "error" in rec:
                extra += f"; {rec['error']}"
            print(f"{kind:<9} peak {rec['peak_mib']:8.0f} MiB{extra}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=2)


if __name__ == "__main__":
    main()
