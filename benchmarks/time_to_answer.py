"""Time to answer: wall-clock seconds from the command to the answer, in fresh processes, cold and warm.

Each job runs as its own Python process, first with an empty cache directory (cold: every program is
traced and compiled) and then again with the cache that run left (warm: every program is loaded), next to
the CasADi + IPOPT peer's whole process (model build, its own forward-simulated guess and the solve, from
`benchmarks/peers/casadi_vlm1.py --guess own`) in the same run:

- `cli`: the README's main job, `stagejax solve vlm1` (scenario 1, collocation, 20 segments per phase:
  guess, solve, re-simulation, tables, seven figures, JSON);
- `library`: `stagejax.solve` of the same case from a Python script (no re-simulation, no figures);
- `sweep`: `stagejax sweep vlm1 --scenario 2` over a 2 x 2 grid in one batch of 4 (its first batch).

The peer does less than `cli` (no re-simulation, no figures). Every run's wall time includes the Python
start-up and the imports. Compile and solve seconds reported by the jobs themselves are printed beside.
A cold run answers from the solve's quick tier and leaves its full compile to a background worker
(stagejax/_upgrade.py); the script waits for it after the run (not counted in the run's wall time, printed
as `background_upgrade_s`), so the warm run loads the full tier.

    python benchmarks/time_to_answer.py [--jobs cli,library,sweep,peer] [--repeats 1] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from stagejax import _upgrade

HERE = Path(__file__).resolve().parent

LIBRARY = """
import json, sys, time
t = time.perf_counter()
import stagejax as sj
from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_solver
sol = sj.solve(vlm1_problem("1"), sj.HermiteSimpson(segments=20), vlm1_solver())
print(json.dumps({"payload_kg": float(sol.trajectory.p["kc"]) * 100.0, "cycles": sol.cycles,
                  "compile_s": sol.compile_s, "solve_s": sol.solve_s,
                  "programs": [list(p) for p in sol.programs]}))
"""


def _run(argv: list[str], cache: str, cwd: Path) -> tuple[float, str, float]:
    env = {**os.environ, "STAGEJAX_CACHE_DIR": cache, "MPLBACKEND": "Agg"}
    t = time.perf_counter()
    proc = subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    # A cold run leaves the full compiles of its quick programs to a background worker
    # (stagejax/_upgrade.py): waited for here, so that it neither runs beside the next measurement nor
    # is missing from the warm run, and its time is reported.
    t = time.perf_counter()
    if Path(cache, "programs").exists() and not _upgrade.wait(cache, 900):
        raise RuntimeError(f"the background upgrades in {cache} did not finish in 900 s")
    return seconds, proc.stdout, round(time.perf_counter() - t, 1)


def _cli(cache: str, work: Path) -> dict:
    out = work / "cli"
    seconds, _, upgrade_s = _run(
        [sys.executable, "-m", "stagejax", "solve", "vlm1", "--out", str(out)], cache, work
    )
    record = json.loads((out / "vlm1_1_collocation.json").read_text())
    return {
        "wall_s": seconds,
        "background_upgrade_s": upgrade_s,
        "payload_kg": record["payload_kg"],
        "cycles": record["cycles"],
        "compile_s": record["compile_s"],
        "solve_s": record["solve_s"],
        "programs": {p["name"]: f"{p['source']}, {p['tier']}" for p in record["programs"]},
    }


def _library(cache: str, work: Path) -> dict:
    seconds, stdout, upgrade_s = _run([sys.executable, "-c", LIBRARY], cache, work)
    record = json.loads(stdout.strip().splitlines()[-1])
    record["programs"] = {name: f"{source}, {tier}" for name, source, _, tier in record["programs"]}
    return {"wall_s": seconds, "background_upgrade_s": upgrade_s, **record}


def _sweep(cache: str, work: Path) -> dict:
    argv = [sys.executable, "-m", "stagejax", "sweep", "vlm1", "--scenario", "2"]
    argv += ["--grid", "r2=0.12:0.15:2", "--grid", "ms02=350:420:2", "--batch", "4"]
    argv += ["--out", str(work / f"sweep-{time.monotonic_ns()}"), "--no-figures"]
    seconds, stdout, upgrade_s = _run(argv, cache, work)
    summary = [line for line in stdout.splitlines() if "cases converged" in line]
    summary = summary[-1] if summary else stdout[-300:]
    return {"wall_s": seconds, "background_upgrade_s": upgrade_s, "summary": summary}


def _peer(cache: str, work: Path) -> dict:
    out = work / "peer.json"
    argv = [sys.executable, str(HERE / "peers" / "casadi_vlm1.py"), "--scenario", "1", "--segments", "20"]
    seconds, _, _ = _run([*argv, "--guess", "own", "--repeats", "1", "--json", str(out)], cache, work)
    record = json.loads(out.read_text())
    return {
        "wall_s": seconds,
        "payload_kg": record["payload_kg"],
        "iterations": record["iterations"],
        "build_s": record["build_s"] + record["guess_s"],
        "solve_s": record["solve_s"],
    }


JOBS = {"cli": _cli, "library": _library, "sweep": _sweep, "peer": _peer}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", default="cli,library,sweep,peer", help="comma-separated: " + ",".join(JOBS))
    ap.add_argument("--repeats", type=int, default=1, help="cold/warm pairs per job (median reported)")
    ap.add_argument("--json", type=Path, default=None, help="write the measurements to this file")
    args = ap.parse_args(argv)
    jobs = [j.strip() for j in args.jobs.split(",") if j.strip()]
    unknown = set(jobs) - set(JOBS)
    if unknown:
        ap.error(f"unknown jobs {sorted(unknown)}; choose from {sorted(JOBS)}")
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="stagejax-tta-") as tmp:
        work = Path(tmp)
        for job in jobs:
            runs = {"cold": [], "warm": []}
            for k in range(args.repeats):
                cache = str(work / f"cache-{job}-{k}")  # empty: a cold start
                runs["cold"].append(JOBS[job](cache, work))
                if job != "peer":  # the peer caches nothing
                    runs["warm"].append(JOBS[job](cache, work))
            results[job] = runs
            for kind, records in runs.items():
                if records:
                    walls = [r["wall_s"] for r in records]
                    extra = {k: v for k, v in records[-1].items() if k != "wall_s"}
                    print(f"{job:8s} {kind:5s} {statistics.median(walls):6.1f} s   {extra}", flush=True)
    peer = statistics.median(r["wall_s"] for r in results["peer"]["cold"]) if "peer" in results else None
    print()
    print(f"{'job':10s} {'cold [s]':>9s} {'warm [s]':>9s} {'cold/peer':>10s} {'warm/peer':>10s}")
    for job, runs in results.items():
        cold = statistics.median(r["wall_s"] for r in runs["cold"])
        warm = statistics.median(r["wall_s"] for r in runs["warm"]) if runs["warm"] else float("nan")
        ratio = (lambda s: f"{s / peer:10.2f}") if peer else (lambda s: f"{'-':>10s}")
        print(f"{job:10s} {cold:9.1f} {warm:9.1f} {ratio(cold)} {ratio(warm)}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return results


if __name__ == "__main__":
    main()
