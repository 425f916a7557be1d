"""Test configuration: float64, stagejax's cache, faster compiles, the slowest files first.

The suite compiles the same VLM-1 programs in several files and in the notebooks (each a separate
process). stagejax's cache (stagejax/_cache.py: stored programs plus JAX's persistent compilation cache)
lets the later ones load a program instead of tracing and compiling it again. The suite's cache lives in
the checkout (.stagejax_cache, git-ignored), so a fresh clone starts cold; STAGEJAX_CACHE_DIR reaches the
notebook kernels and the command-line subprocesses through the environment.
"""

import os
from pathlib import Path

os.environ.setdefault("STAGEJAX_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".stagejax_cache"))

# Compile time is most of the suite's time, so every process of the suite (the notebook kernels and the
# command-line subprocesses inherit the variable) compiles with these changes from what a user gets:
# - The programs the tests jit themselves (most ESGRA solves of the tests) get stagejax's CPU options,
#   which stagejax's own solves pass anyway (stagejax/nlp/_compile.py); sweep batches pass XLA's
#   defaults explicitly, so they keep them.
# - LLVM runs at optimisation level 0 instead of XLA's default 3: a solve compiles several times faster
#   and runs slower (benchmarks/results/2026-12-17-suite-time.md).
# - Code generation in one part (below).
# They change the code XLA generates, not the algorithm: results agree to round-off. A test whose
# assertion is sensitive to round-off itself compiles at XLA's default level (`DEFAULT_LEVEL`; in
# tests/test_esgra.py, flat against nested loop).
# (XLA reads the variable when JAX starts its backend, after these imports.)
from stagejax.nlp._compile import CPU_COMPILER_OPTIONS  # noqa: E402

# XLA's default of DebugOptions.xla_backend_optimization_level.
DEFAULT_LEVEL = 3
_FLAGS = [f"--{name}={str(value).lower()}" for name, value in CPU_COMPILER_OPTIONS.items()]
_FLAGS.append("--xla_backend_optimization_level=0")
# One LLVM module per program: XLA splits a program's code generation into parallel parts by default, which
# on the suite's busy cores (a worker per core) only adds work.
_FLAGS.append("--xla_cpu_parallel_codegen_split_count=1")
# Single-threaded Eigen kernels, as notebooks/02_technology_sweeps.ipynb sets where XLA_FLAGS is unset (its
# multi-threaded pool can wedge on a large vmapped solve); one thread per worker also suits one core each.
_FLAGS.append("--xla_cpu_multi_thread_eigen=false")
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *_FLAGS]).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from stagejax import _cache  # noqa: E402

# The suite's own processes use both layers, as the notebook kernels and the command-line subprocesses
# do: a program met before in any of them (the same XLA program under another key, too) is loaded.
_cache.enable_cache()


# The files that take longest, slowest first (their summed test times in a run of the whole suite,
# benchmarks/results/2026-12-24-lbfgs-scans.md). With `--dist loadfile` the workers take whole files in
# collection order (pyproject.toml turns off pytest-xdist's reordering by test count), so the long files
# start first and the short ones fill the ends. pytest-xdist hands each of the n workers two files to begin
# with, worker k files k and n + k: on two workers the second runs test_esgra.py and then test_sweeps.py.
# test_notebooks.py comes after test_sweeps.py, so notebook 02 finds the sweep's single-case program in the
# suite's cache once test_sweeps.py has compiled it (else it compiles it itself).
_SLOW_FILES = (
    "test_differentiate.py",
    "test_esgra.py",
    "test_path.py",
    "test_sweeps.py",
    "test_notebooks.py",
    "test_adjoint.py",
    "test_textbook.py",
    "test_esgra_ocp.py",
    "test_gram.py",
    "test_transcription.py",
    "test_distributed.py",
    "test_cache.py",
    "test_limits.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(_SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
