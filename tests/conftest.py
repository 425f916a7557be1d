"""Test configuration: every test runs in float64, and compiled programs go through stagejax's cache.

The suite compiles the same VLM-1 programs in several files and in the notebooks (each a separate
process). stagejax's cache (stagejax/_cache.py: stored programs plus JAX's persistent compilation cache)
lets the later ones load a program instead of tracing and compiling it again. The suite's cache lives in
the checkout (.stagejax_cache, git-ignored), so a fresh clone starts cold; STAGEJAX_CACHE_DIR reaches the
notebook kernels and the command-line subprocesses through the environment.
"""

import os
from pathlib import Path

os.environ.setdefault("STAGEJAX_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".stagejax_cache"))

# Every program the suite compiles with XLA's defaults (its own jitted functions: most ESGRA solves of
# the tests, which stagejax would compile with its CPU options) gets stagejax's CPU options instead, as
# flags: it halves their compile time on one core. The options change how LLVM optimises and which
# emitter generates the loops; results agree to round-off (of the 25 Hock-Schittkowski solves most are
# bit-identical, the others take the same iterations). stagejax's own solves pass the same options, and
# its sweeps pass XLA's defaults explicitly (stagejax/nlp/_compile.py), so both compile as for a user.
# The variable reaches the notebook kernels and the command-line subprocesses.
# (XLA reads the variable when JAX starts its backend, after these imports.)
from stagejax.nlp._compile import CPU_COMPILER_OPTIONS  # noqa: E402

_SOLVE_FLAGS = " ".join(f"--{name}={str(value).lower()}" for name, value in CPU_COMPILER_OPTIONS.items())
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_SOLVE_FLAGS}".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from stagejax import _cache  # noqa: E402

# The suite's own processes use both layers, as the notebook kernels and the command-line subprocesses
# do: a program met before in any of them (the same XLA program under another key, too) is loaded.
_cache.enable_cache()
