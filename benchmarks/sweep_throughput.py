"""Sweep throughput: cases per second of the vmapped batch solve, of a loop of single jitted solves, and
of the same single solves on a pool of threads (the sweep's "threads" runner).

    .venv/bin/python benchmarks/sweep_throughput.py [--sizes 1,8,32,128] [--segments 4] [--scenario 2]
        [--workers N]

For each batch size B the same B cases (a random spread of r2 and ms02 around the nominal, all warm-started
from the nominal optimum) are solved by the vmapped, jitted batch function, by a loop of the jitted
single-case function, and by that function on `--workers` threads (default: the cores of this process;
each thread takes the next case when its last one is done); the programs are compiled ahead of time
(compile times reported separately), run once untimed (the first call of an executable pays one-off
costs), then timed `--repeats` times each, in turn, with `block_until_ready`; the medians are reported.
`--batch-factorisation dense` / `--loop-factorisation dense` solve the batch / the single cases with
ESGRA(gram=DenseGram()) (dense Cholesky of A A^T). The batch runs ESGRA's flat loop (ESGRA(loop=Flat(...)))
as long as its slowest case, so its ratio reflects both the vectorisation gain and that imbalance; the
cycle spread is printed too.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import time

import jax
import jax.numpy as jnp
import numpy as np

import stagejax  # noqa: F401  (float64)
from stagejax.nlp import ESGRA, DenseGram, StructuredGram
from stagejax.scenarios import vlm1_family
from stagejax.sweeps import compile_batch, compile_case
from stagejax.sweeps._batches import default_workers


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,8,32,128", help="comma-separated batch sizes")
    parser.add_argument("--segments", type=int, default=4)
    parser.add_argument("--scenario", default="2")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each (medians reported)")
    parser.add_argument("--workers", type=int, default=None, help="threads (default: this process's cores)")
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
    # The VLM-1 sweeps' tolerance (vlm1_solver(): eps_q = 1e-8).
    batch_solver = ESGRA(gram=grams[args.batch_factorisation], eps_q=1e-8)
    solver = ESGRA(gram=grams[args.loop_factorisation], eps_q=1e-8)
    print(f"factorisation: batch {args.batch_factorisation}, loop {args.loop_factorisation}")
    print(f"devices: {jax.devices()}; VLM-1 scenario {args.scenario}, {args.segments} segments per phase")

    t = time.perf_counter()
    family = vlm1_family(args.scenario, "collocation", args.segments)
    guess = family.base().guess()
    print(f"transcribe + guess: {time.perf_counter() - t:.1f} s")
    names = ("r2", "ms02")
    row0 = family.row()
    columns = [family.names().index(n) for n in names]
    run_case, compile_single = compile_case(family, row0, guess, solver)
    print(f"compile, single case: {compile_single:.1f} s")
    nominal = run_case(row0, guess)
    jax.block_until_ready(nominal.z)
    z_start = nominal.z
    workers = default_workers() if args.workers is None else args.workers

    rng = np.random.default_rng(args.seed)
    rows = []
    print(
        f"{'B':>5} {'compile_s':>10} {'vmap_s':>8} {'loop_s':>8} {'thread_s':>8} {'vmap/s':>8} {'loop/s':>8} "
        f"{'thread/s':>8} {'vmap:loop':>9} {'thread:loop':>11} cycles  (threads: {workers})"
    )
    for size in sizes:
        cases = np.tile(row0, (size, 1))
        cases[:, columns] = np.column_stack(
            [rng.uniform(0.126, 0.146, size), rng.uniform(343.0, 423.0, size)]
        )
        values = jnp.asarray(cases)
        z0 = jnp.tile(z_start, (size, 1))
        run_batch, compile_s = compile_batch(family, values, z0, batch_solver)

        def one(c):
            jax.block_until_ready(run_case(c, z_start).z)

        def run_vmap(run_batch=run_batch, values=values, z0=z0):
            jax.block_until_ready(run_batch(values, z0).z)

        def run_loop(cases=cases):
            for c in cases:
                one(c)

        def run_threads(cases=cases):
            with concurrent.futures.ThreadPoolExecutor(min(workers, len(cases))) as pool:
                list(pool.map(one, cases))

        batched = run_batch(values, z0)
        jax.block_until_ready(batched.z)
        times = {"vmap": [], "loop": [], "threads": []}
        for _ in range(args.repeats):
            for name, fn in (("vmap", run_vmap), ("loop", run_loop), ("threads", run_threads)):
                t = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t)
        vmap_s, loop_s, thread_s = (float(np.median(times[k])) for k in ("vmap", "loop", "threads"))
        cycles = np.asarray(batched.cycles)
        rows.append((size, compile_s, vmap_s, loop_s, thread_s))
        rates = " ".join(f"{size / x:>8.2f}" for x in (vmap_s, loop_s, thread_s))
        print(
            f"{size:>5} {compile_s:>10.1f} {vmap_s:>8.2f} {loop_s:>8.2f} {thread_s:>8.2f} {rates} "
            f"{loop_s / vmap_s:>9.2f} {loop_s / thread_s:>11.2f} {cycles.min()}-{cycles.max()}",
            flush=True,
        )
    print("vmap:loop, thread:loop = cases/s over the loop's cases/s; compile times are not in the rates.")
    return rows


if __name__ == "__main__":
    main()
