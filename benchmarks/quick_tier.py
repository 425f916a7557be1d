"""The solve program's two tiers: XLA compile time and warm solve time at LLVM level 0 and in full.

The main job's solve (VLM-1, collocation, 20 segments per phase by default) is traced and lowered once,
then compiled with stagejax's solve options plus `xla_backend_optimization_level=0` (the quick tier,
stagejax/_upgrade.py) and with those options alone (the full tier, what the background upgrade compiles),
in the order given; each is run `--runs` times from the forward-simulated guess. The cache is off, so
every compile is done here. Prints compile seconds, the warm solve times, the objective and the cycles.

    python benchmarks/quick_tier.py [--scenario 1] [--transcription collocation] [--segments 20]
                                    [--order quick,full] [--runs 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ["STAGEJAX_CACHE_DIR"] = "off"

import equinox as eqx  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from stagejax._solve import _run  # noqa: E402
from stagejax._upgrade import QUICK_OPTIONS  # noqa: E402
from stagejax.nlp import compiler_options  # noqa: E402
from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_solver, vlm1_transcription  # noqa: E402
from stagejax.transcription import transcribe  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="1")
    ap.add_argument("--transcription", default="collocation", choices=("collocation", "shooting"))
    ap.add_argument("--segments", type=int, default=20)
    ap.add_argument("--order", default="quick,full", help="the tiers to compile, in this order")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    tiers = [t.strip() for t in args.order.split(",") if t.strip()]
    if not tiers or set(tiers) - {"quick", "full"}:
        ap.error("--order takes quick and full, comma-separated")
    tp = transcribe(vlm1_problem(args.scenario), vlm1_transcription(args.transcription, args.segments))
    z0 = tp.guess()
    solver = vlm1_solver()
    t = time.perf_counter()
    lowered = eqx.filter_jit(_run).lower(tp, z0, solver)
    print(f"trace and lower: {time.perf_counter() - t:.2f} s", flush=True)
    for tier in tiers:
        options = dict(compiler_options() or {})
        if tier == "quick":
            options.update(QUICK_OPTIONS)
        t = time.perf_counter()
        compiled = lowered.compile(options)
        compile_s = time.perf_counter() - t
        runs = []
        for _ in range(args.runs):
            t = time.perf_counter()
            result, _, _ = compiled(tp, z0, solver)
            jax.block_until_ready(result.x)
            runs.append(time.perf_counter() - t)
        print(
            f"{tier:5s}: compile {compile_s:6.2f} s, warm solve median {statistics.median(runs):.3f} s "
            f"({', '.join(f'{r:.3f}' for r in runs)}), objective {float(result.objective):.16g}, "
            f"{int(result.iterations)} cycles",
            flush=True,
        )


if __name__ == "__main__":
    main()
