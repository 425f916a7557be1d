"""XLA compiler options for the programs stagejax compiles (solves, sweeps, their small companions).

An ESGRA solve is one large program of small operations: most of its compile time is LLVM code
generation, and LLVM's expensive optimisation passes buy nothing on operations of a few hundred elements.
On the CPU stagejax turns them off, and uses XLA's loop emitters rather than its newer fusion emitters.
On the CPU this cuts the XLA compile time of single solves and leaves solve times and iterates
unchanged; the vmapped batch of a sweep runs much slower with the loop emitters, so the sweep engine
compiles its batches with XLA's defaults (measurements: benchmarks/results/2026-12-15-single-solves.md,
"XLA compiler options"), and its single case (a solve) with the solve options. Other backends get XLA's
defaults. A batch states XLA's defaults explicitly (`compiler_options("sweep")`), so that a process whose
`XLA_FLAGS` change them still compiles it as stagejax means to: the test suite sets the solve options as
flags for every program it compiles itself (tests/conftest.py). The options apply to the outermost
compiled function; a `minimize` called inside a user's own `jax.jit` (or vmap) is compiled with that jit's
options.

The solve options also turn off XLA's while-loop-invariant code motion. In a multiple-shooting solve
(diffrax's fixed-step integrals inside ESGRA's nested loops) that pass moves thousands of small
loop-invariant operations out of the inner loops, each one more element of an outer loop's state: the
module grows several times over and the passes after it spend seconds on the copies. Without it the
shooting solves compile faster and run as fast; the collocation solves and the vmapped batches compile as
before.

The small programs around a solve (the forward-simulated guess and the re-simulation, the problem's
derived numbers, the summary's numbers and load histories) are compiled with the solve options too:
their XLA compile is shorter than with XLA's defaults, for slightly slower integration code
(measurements of both: benchmarks/results/2026-12-25-compile-options.md).
"""

from __future__ import annotations

import jax

CPU_COMPILER_OPTIONS: dict[str, bool | str] = {
    "xla_llvm_disable_expensive_passes": True,
    "xla_cpu_use_fusion_emitters": False,
    # A comma-separated list of HLO pass names.
    "xla_disable_hlo_passes": "while-loop-invariant-code-motion",
}
# XLA's own defaults of the same options.
CPU_SWEEP_OPTIONS: dict[str, bool | str] = {
    "xla_llvm_disable_expensive_passes": False,
    "xla_cpu_use_fusion_emitters": True,
    "xla_disable_hlo_passes": "",
}


def compiler_options(kind: str = "solve") -> dict[str, bool | str] | None:
    """The compiler options stagejax uses on the default backend (None: XLA's defaults).

    Arguments:
        kind: "solve" (single solves, the report programs) or "sweep" (the vmapped batches of a sweep).
    """
    if kind not in ("solve", "sweep"):
        raise ValueError(f'compiler_options: kind must be "solve" or "sweep", not {kind!r}.')
    if jax.default_backend() == "cpu":
        return dict(CPU_COMPILER_OPTIONS if kind == "solve" else CPU_SWEEP_OPTIONS)
    return None


def aot_compile(fun, *args):
    """`fun.lower(*args).compile()` with stagejax's compiler options (`fun` a jitted function)."""
    return fun.lower(*args).compile(compiler_options=compiler_options())
