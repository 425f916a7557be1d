"""Work-arounds for the JAX version the project pins (jax/jaxlib 0.10.2), confined to the sweep's traces.

Batched Cholesky deadlock on CPU. jaxlib 0.10.2's CPU LAPACK kernels split a batched factorisation into
chunks on XLA:CPU's intra-op thread pool and block on a counter until they finish (`ParallelBatchMap`).
When the thunk executor runs as many independent batched Choleskys at once as the pool has threads (ESGRA
computes several independent factorisations per cycle; under vmap a `lax.cond` becomes a select that runs
both branches), every pool thread waits for chunks queued behind it and the program hangs forever (seen
here on 2 cores: all threads in futex_wait under `lapack_dpotrf_ffi`; jaxlib 0.11 compiles that parallel
path out). While the batched sweep function is traced, `sequential_batched_cholesky` batches the
Cholesky primitive as a `lax.map` of unbatched factorisations instead: the same numbers, one LAPACK call
per case (no chunking, no blocking), and every other operation stays vectorised.
"""

from __future__ import annotations

import contextlib

import jax
from jax._src.interpreters import batching
from jax._src.lax import linalg as lax_linalg


def _cholesky_one_at_a_time(axis_data, vals, dims, **params):
    (x,), (d,) = vals, dims
    if d is None:
        return lax_linalg.cholesky_p.bind(x, **params), None
    x = batching.moveaxis(x, d, 0)
    return jax.lax.map(lambda a: lax_linalg.cholesky_p.bind(a, **params), x), 0


@contextlib.contextmanager
def sequential_batched_cholesky():
    """While active, vmap of a Cholesky factorisation traces to a loop of unbatched ones (see above)."""
    prim = lax_linalg.cholesky_p
    old = batching.fancy_primitive_batchers.get(prim)
    batching.fancy_primitive_batchers[prim] = _cholesky_one_at_a_time
    try:
        yield
    finally:
        if old is None:
            del batching.fancy_primitive_batchers[prim]
        else:
            batching.fancy_primitive_batchers[prim] = old
