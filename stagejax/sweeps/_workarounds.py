"""Work-arounds for the JAX version the project pins (jax/jaxlib 0.10.2), confined to the sweep's traces.

Batched Cholesky deadlock on CPU. jaxlib 0.10.2's CPU LAPACK kernels split a batched factorisation into
chunks on XLA:CPU's intra-op thread pool and block on a counter until they finish (`ParallelBatchMap`).
When the thunk executor runs as many independent batched Choleskys at once as the pool has threads (ESGRA
computes several independent factorisations per cycle; under vmap a `lax.cond` becomes a select that runs
both branches), every pool thread waits for chunks queued behind it and the program hangs forever (seen
here on 2 cores: all threads in futex_wait under `lapack_dpotrf_ffi`, then, with only that fixed, under
`lapack_dtrsm_ffi`; jaxlib 0.11 compiles that parallel path out). While the batched sweep function is
traced, `sequential_batched_cholesky` batches the Cholesky and triangular-solve primitives as a `lax.map`
of unbatched calls instead: the same numbers, one LAPACK call per case (no chunking, no blocking), and
every other operation stays vectorised.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from jax._src.interpreters import batching
from jax._src.lax import linalg as lax_linalg


def _one_at_a_time(prim):
    def rule(axis_data, vals, dims, **params):
        if all(d is None for d in dims):
            return prim.bind(*vals, **params), None
        size = next(v.shape[d] for v, d in zip(vals, dims, strict=True) if d is not None)
        front = [
            batching.moveaxis(v, d, 0) if d is not None else jnp.broadcast_to(v, (size, *v.shape))
            for v, d in zip(vals, dims, strict=True)
        ]
        return jax.lax.map(lambda args: prim.bind(*args, **params), front), 0

    return rule


# The LAPACK-backed primitives that ESGRA calls (cholesky, and triangular_solve inside cho_solve).
_PRIMITIVES = (lax_linalg.cholesky_p, lax_linalg.triangular_solve_p)


@contextlib.contextmanager
def sequential_batched_cholesky():
    """While active, vmap of a Cholesky factorisation or a triangular solve traces to a loop of unbatched
    ones (see the module docstring)."""
    old = {prim: batching.fancy_primitive_batchers.get(prim) for prim in _PRIMITIVES}
    for prim in _PRIMITIVES:
        batching.fancy_primitive_batchers[prim] = _one_at_a_time(prim)
    try:
        yield
    finally:
        for prim, rule in old.items():
            if rule is None:
                del batching.fancy_primitive_batchers[prim]
            else:
                batching.fancy_primitive_batchers[prim] = rule
