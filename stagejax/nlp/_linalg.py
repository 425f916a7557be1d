"""The Cholesky factorisations and triangular solves of ESGRA, with a batching rule for affected jaxlibs.

jaxlib before 0.11 splits a batched CPU LAPACK factorisation into chunks on XLA:CPU's intra-op thread
pool and blocks until they finish. When a vmapped ESGRA (a sweep batch) runs as many independent batched
Choleskys at once as the pool has threads, every thread waits for chunks queued behind it and the program
hangs (all threads in futex_wait under `lapack_dpotrf_ffi`, then `lapack_dtrsm_ffi`; jaxlib 0.11 compiles
that parallel path out). There, on the CPU, these functions batch as a `lax.map` of unbatched calls
(`jax.custom_batching.custom_vmap`): the same numbers, one LAPACK call per case, every other operation
still vectorised. Elsewhere (a newer jaxlib, a GPU) they are the plain JAX functions.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jaxlib
from jax import lax


def _jaxlib_version() -> tuple[int, ...]:
    parts = []
    for part in jaxlib.__version__.split(".")[:3]:
        digits = "".join(ch for ch in part if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


# The jaxlib releases whose CPU LAPACK kernels can deadlock when batched (see the module docstring).
AFFECTED = _jaxlib_version() < (0, 11)


def _one_at_a_time(fun):
    """`fun` whose vmap runs it case by case (the unbatched arguments broadcast to the batch)."""

    @jax.custom_batching.custom_vmap
    def single(*args):
        return fun(*args)

    @single.def_vmap
    def _rule(axis_size, in_batched, *args):
        front = [
            a if batched else jnp.broadcast_to(a, (axis_size, *a.shape))
            for a, batched in zip(args, in_batched, strict=True)
        ]
        return lax.map(lambda case: single(*case), tuple(front)), True

    return single


def _choose(plain):
    wrapped = _one_at_a_time(plain)

    @functools.wraps(plain)
    def call(*args):
        # Decided when traced: the backend of the program being built.
        if AFFECTED and jax.default_backend() == "cpu":
            return wrapped(*args)
        return plain(*args)

    return call


cholesky = _choose(lambda a: jnp.linalg.cholesky(a))
"""Lower Cholesky factor of a symmetric positive definite matrix (NaN where it is not)."""

cho_solve = _choose(lambda chol, b: jsl.cho_solve((chol, True), b))
"""Solve A x = b from the lower Cholesky factor of A."""

solve_lower = _choose(lambda lower, b: jsl.solve_triangular(lower, b, lower=True))
"""Solve L x = b for a lower-triangular L."""
