"""One VLM-1 solve and vmapped batches on whatever device JAX sees, float64: the GPU check of the sweeps.

    python benchmarks/gpu_check.py [--sizes 256,1024] [--segments 10] [--scenario 2] [--json FILE]

Compiles and times, with `block_until_ready`, (1) the single-case program (the nominal solve of the
sweep's family, from the default guess) and (2) the vmapped batch program (the "vmap" runner's, ESGRA's
flat loop with a batch axis) at each size, B cases with r2 and ms02 spread at random around the nominal,
warm-started from the nominal optimum. Compile and run times are reported apart; each program runs once
untimed before it is timed. Meant for the device tool in one call, e.g.

    python benchmarks/gpu_check.py --json $OUT/gpu_check.json

It runs on the CPU too (small `--sizes` there: a batch of 1024 takes minutes on two cores).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import stagejax  # noqa: F401  (float64)
from stagejax.scenarios import vlm1_family
from stagejax.scenarios.vlm1 import vlm1_solver
from stagejax.sweeps import compile_batch, compile_case


def _timed(fn):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="256,1024", help="comma-separated batch sizes")
    parser.add_argument("--segments", type=int, default=10)
    parser.add_argument("--scenario", default="2")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the numbers to this file")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    assert jnp.zeros(()).dtype == jnp.float64, "x64 is off"
    record = {
        "devices": [str(d) for d in jax.devices()],
        "backend": jax.default_backend(),
        "scenario": args.scenario,
        "segments": args.segments,
        "batches": [],
    }
    print(f"devices: {record['devices']}; VLM-1 scenario {args.scenario}, {args.segments} segments")
    solver = vlm1_solver()
    family = vlm1_family(args.scenario, "collocation", args.segments)
    guess = family.base().guess()
    row0 = family.row()
    run, compile_s = compile_case(family, row0, guess, solver)
    run(row0, guess)  # untimed first call
    nominal, solve_s = _timed(lambda: run(row0, guess))
    record["single"] = {
        "compile_s": compile_s,
        "solve_s": solve_s,
        "status": int(nominal.status),
        "cycles": int(nominal.cycles),
        "payload_kg": float(nominal.outputs["payload_kg"]),
    }
    print(
        f"single solve: compile {compile_s:.1f} s, solve {solve_s:.3f} s, {int(nominal.cycles)} cycles, "
        f"payload {float(nominal.outputs['payload_kg']):.4f} kg"
    )
    columns = [family.names().index(n) for n in ("r2", "ms02")]
    rng = np.random.default_rng(args.seed)
    for size in sizes:
        rows = np.tile(row0, (size, 1))
        rows[:, columns] = np.column_stack([rng.uniform(0.126, 0.146, size), rng.uniform(343.0, 423.0, size)])
        z0 = np.tile(np.asarray(nominal.z), (size, 1))
        run_batch, batch_compile_s = compile_batch(family, rows, z0, solver)
        run_batch(rows, z0)  # untimed first call
        out, batch_s = _timed(lambda run_batch=run_batch, rows=rows, z0=z0: run_batch(rows, z0))
        converged = int(np.sum(np.asarray(out.success)))
        cycles = np.asarray(out.cycles)
        entry = {
            "size": size,
            "compile_s": batch_compile_s,
            "solve_s": batch_s,
            "cases_per_s": size / batch_s,
            "converged": converged,
            "cycles_min": int(cycles.min()),
            "cycles_max": int(cycles.max()),
        }
        record["batches"].append(entry)
        print(
            f"batch {size}: compile {batch_compile_s:.1f} s, solve {batch_s:.2f} s "
            f"({size / batch_s:.1f} cases/s), {converged}/{size} converged, cycles "
            f"{cycles.min()}-{cycles.max()}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(record, f, indent=1)
    return record


if __name__ == "__main__":
    main()
