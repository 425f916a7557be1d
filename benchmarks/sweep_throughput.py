"""Sweep throughput: cases per second of the vmapped batch solve against a loop of single jitted solves.

    .venv/bin/python benchmarks/sweep_throughput.py [--sizes 1,8,32,128] [--segments 4] [--scenario 2]

For each batch size B the same B cases (a random spread of r2 and ms02 around the nominal, all warm-started
from the nominal optimum) are solved by the vmapped, jitted batch function and by a loop of the jitted
single-case function; both are compiled ahead of time (compile times reported separately), run once untimed
(the first call of an executable pays one-off costs), then timed `--repeats` times each, alternating, with
`block_until_ready`; the medians are reported. `--batch-factorisation dense` / `--loop-factorisation dense`
solve the batch / the single cases with ESGRA(gram=DenseGram()) (dense Cholesky of A A^T). The batch runs
ESGRA's flat loop (ESGRA(loop=Flat(...))) as long as its slowest case, so the ratio reflects both the
vectorisation gain and that imbalance; the cycle spread is printed too.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import stagejax  # noqa: F401  (float64)
from stagejax.nlp import ESGRA, DenseGram, StructuredGram
from stagejax.scenarios import vlm1_family
from stagejax.sweeps import compile_batch, compile_case


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,8,32,128", help="comma-separated batch sizes")
    parser.add_argument("--segments", type=int, default=4)
    parser.add_argument("--scenario", default="2")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each (medians reported)")
    choices = ("structured", "dense")
    parser.add_argument(
        "--batch-factorisation",
        default="structured",
        choices=choices,
        help="ESGRA(gram=StructuredGram() or DenseGram()) of the batch",
    )
    parser.add_argument(
        "--loop-factorisation", default="structured", choices=choices, help="... of the single solves"
    )
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    grams = {"structured": StructuredGram(), "dense": DenseGram()}
    batch_solver = ESGRA(gram=grams[args.batch_factorisation])
    solver = ESGRA(gram=grams[args.loop_factorisation])
    print(f"factorisation: batch {args.batch_factorisation}, loop {args.loop_factorisation}")
    print(f"devices: {jax.devices()}; VLM-1 scenario {args.scenario}, {args.segments} segments per phase")

    t = time.perf_counter()
    family = vlm1_family(args.scenario, "collocation", args.segments)
    guess = family.base().guess()
    print(f"transcribe + guess: {time.perf_counter() - t:.1f} s")
    names = ("r2", "ms02")
    nominal_row = np.array([family.nominal()[n] for n in names])
    run_case, compile_single = compile_case(family, names, nominal_row, guess, solver)
    print(f"compile, single case: {compile_single:.1f} s")
    nominal = run_case(nominal_row, guess)
    jax.block_until_ready(nominal.z)
    z_start = nominal.z

    rng = np.random.default_rng(args.seed)
    rows = []
    print(
        f"{'B':>5} {'compile_s':>10} {'vmap_s':>8} {'loop_s':>8} {'vmap/s':>8} {'loop/s':>8} {'ratio':>6} "
        "cycles"
    )
    for size in sizes:
        cases = np.column_stack([rng.uniform(0.126, 0.146, size), rng.uniform(343.0, 423.0, size)])
        values = jnp.asarray(cases)
        z0 = jnp.tile(z_start, (size, 1))
        run_batch, compile_s = compile_batch(family, names, values, z0, batch_solver)

        def run_loop(cases=cases):
            for c in cases:
                jax.block_until_ready(run_case(c, z_start).z)

        batched = run_batch(values, z0)
        jax.block_until_ready(batched.z)
        vmap_times, loop_times = [], []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(run_batch(values, z0).z)
            vmap_times.append(time.perf_counter() - t)
            t = time.perf_counter()
            run_loop()
            loop_times.append(time.perf_counter() - t)
        vmap_s, loop_s = float(np.median(vmap_times)), float(np.median(loop_times))
        cycles = np.asarray(batched.cycles)
        rows.append((size, compile_s, vmap_s, loop_s))
        print(
            f"{size:>5} {compile_s:>10.1f} {vmap_s:>8.2f} {loop_s:>8.2f} {size / vmap_s:>8.2f} "
            f"{size / loop_s:>8.2f} {loop_s / vmap_s:>6.2f} {cycles.min()}-{cycles.max()}",
            flush=True,
        )
    print("ratio = (vmapped cases/s) / (loop cases/s); compile times are not in the rates.")
    return rows


if __name__ == "__main__":
    main()
