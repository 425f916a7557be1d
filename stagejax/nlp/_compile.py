"""XLA compiler options for the programs stagejax compiles (solves, sweeps).

An ESGRA solve is one large program of small operations: most of its compile time is LLVM code
generation, and LLVM's expensive optimisation passes buy nothing on operations of a few hundred elements.
On the CPU stagejax turns them off, and uses XLA's loop emitters rather than its newer fusion emitters.
Measured on the 2-core development machine (scenario 1 multiple shooting, 20 segments, three fresh
processes each, alternating): XLA compile 25.6 / 28.7 / 27.3 s with XLA's defaults against 25.6 / 22.8 /
23.5 s with these (12 % less on average), warm solves unchanged (2.59-2.64 s against 2.54-2.67 s in that
slow phase of the machine), the same cycles and optimum to round-off. Other backends get XLA's defaults.
(`xla_llvm_disable_expensive_passes` alone measured no gain: 18.0 / 16.1 s against 17.6 / 17.3 s.)

They are for single solves only. The vmapped batch of a sweep ran 2.4 times slower with the loop
emitters (benchmarks/sweep_throughput.py, B = 32: 22.9 s against 9.3 s with XLA's defaults), so the
sweep engine compiles with XLA's defaults. The options apply to the outermost compiled function; a
`minimize` called inside a user's own `jax.jit` (or vmap) is compiled with that jit's options.
"""

from __future__ import annotations

import jax

CPU_COMPILER_OPTIONS: dict[str, bool] = {
    "xla_llvm_disable_expensive_passes": True,
    "xla_cpu_use_fusion_emitters": False,
}


def compiler_options() -> dict[str, bool] | None:
    """The compiler options stagejax uses on the default backend (None: XLA's defaults)."""
    if jax.default_backend() == "cpu":
        return dict(CPU_COMPILER_OPTIONS)
    return None


def aot_compile(fun, *args):
    """`fun.lower(*args).compile()` with stagejax's compiler options (`fun` a jitted function)."""
    return fun.lower(*args).compile(compiler_options=compiler_options())
