"""Test configuration: every test runs in float64, and compiled programs are cached on disk.

The suite compiles the same VLM-1 solve programs in several files and in the notebooks (each a separate
process); JAX's persistent compilation cache lets the later ones load the executable instead of
recompiling it (VLM-1 solves are the suite's dearest compiles). The cache lives in the checkout (.jax_cache, git-ignored), so a fresh
clone starts cold, and the environment variables reach the notebook kernels too.
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
