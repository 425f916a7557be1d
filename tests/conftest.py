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

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from stagejax import _cache  # noqa: E402

# The suite's own process keeps the stored programs (no tracing of a program it met before) but writes
# no XLA executables: serialising one aborted this long-lived process (in
# test_sweeps::test_sensitivities_against_finite_differences, after some 350 tests; alone it passes).
# The notebook kernels and the command-line subprocesses use both layers (tests/test_cache.py checks them).
os.environ[_cache.XLA_ENV] = "off"
_cache.enable_cache()
os.environ.pop(_cache.XLA_ENV)
