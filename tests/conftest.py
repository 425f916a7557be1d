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

# The jitted helpers of the tests compile through JAX's cache too, not only stagejax's own programs.
_cache.enable_cache()
