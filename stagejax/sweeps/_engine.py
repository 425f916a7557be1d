"""The per-case computation of a sweep and its jitted single and batched (vmapped, sharded) forms.

One case: build the family's problem at the case's full value vector (one value per name of the family),
solve it with ESGRA (throw=False), take the derivatives of the optimal objective with respect to every
value from the multipliers (`_sensitivity`), and evaluate the family's own output columns. A case is two
programs, its solve and what is derived from the optimum, compiled side by side; the same two are
compiled alone (`compile_case`) and vmapped over a batch (`compile_batch`). The values are array inputs,
so none recompiles when they change, and a sweep over any names of one family, a single case and a
design loop all use the same programs.

The two compiles overlap where each runs on one core, as the single-case programs do (the solve
options, stagejax/nlp/_compile.py); a vmapped batch compiled with XLA's defaults already spreads its
code generation over the cores, and its two programs take as long side by side as one of both would
(benchmarks/results/2026-12-25-sweep-programs.md).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._cache import compile_program
from .._differentiate import minimize_transcribed
from ..nlp import ESGRA, Flat, Multipliers
from ._family import AbstractFamily
from ._sensitivity import lagrangian_gradient


class CaseResult(eqx.Module):
    """What a sweep keeps of one case (arrays; a leading batch axis under vmap).

    Fields:
        z: the returned decision vector.
        objective: the NLP objective f at z.
        status: `Status` code of the solve; success: whether it converged.
        cycles: gradient cycles; P, Q: constraint and optimality errors at z.
        sensitivities: (len(family.names()),) d f*/d value of every name (envelope theorem).
        multipliers: the solver's `Multipliers` at z.
        outputs: the family's extra columns (`AbstractFamily.outputs`), name -> scalar.
    """

    z: Array
    objective: Array
    status: Array
    success: Array
    cycles: Array
    P: Array
    Q: Array
    sensitivities: Array
    multipliers: Multipliers
    outputs: dict


def _build(family: AbstractFamily, row):
    return family.build(dict(zip(family.names(), row, strict=True)))


def _optimum(family: AbstractFamily, row, z0, solver: ESGRA):
    # A case's solve: the optimum, its status and its multipliers.
    sol = minimize_transcribed(_build(family, row), z0, solver)
    return sol.x, sol.multipliers, (sol.code, sol.success, sol.iterations, sol.P, sol.Q)


def _extras(family: AbstractFamily, row, z, multipliers: Multipliers):
    # What a case derives from its optimum: the objective, its sensitivities and the family's outputs.
    tp = _build(family, row)
    sensitivities = lagrangian_gradient(partial(_build, family), row, z, multipliers)
    return tp.objective(z), sensitivities, family.outputs(tp, z)


def _result(z, multipliers, status, extras) -> CaseResult:
    code, success, cycles, P, Q = status
    objective, sensitivities, outputs = extras
    return CaseResult(
        z=z,
        objective=objective,
        status=code,
        success=success,
        cycles=cycles,
        P=P,
        Q=Q,
        sensitivities=sensitivities,
        multipliers=multipliers,
        outputs=outputs,
    )


_BATCH_AXIS = "cases"

# On the CPU a batch is solved in lanes of at most this many cases: a lax.map over vmapped groups. Wider
# vmaps ran slower per case on the development CPU (benchmarks/results/2026-12-15-flat-batched-loop.md),
# the batched state (a dense Jacobian per case, several copies) outgrowing the caches. Other backends
# vectorise the whole batch.
CPU_LANES = 32


def _lanes(size: int) -> int:
    if jax.default_backend() == "cpu" and size > CPU_LANES and size % CPU_LANES == 0:
        return CPU_LANES
    return size


def _in_lanes(vmapped, size: int, *batched):
    # `vmapped(*batched)` over the leading axis of every leaf, in lanes of `_lanes(size)` cases.
    lanes = _lanes(size)
    if lanes == size:
        return vmapped(*batched)
    groups = jax.tree.map(lambda a: a.reshape(size // lanes, lanes, *a.shape[1:]), batched)
    out = lax.map(lambda g: vmapped(*g), groups)
    return jax.tree.map(lambda a: a.reshape(size, *a.shape[2:]), out)


def _batch_optimum(family: AbstractFamily, rows, z0, solver: ESGRA):
    # ESGRA's flat loop with the batch axis named: the cases do not wait for each other's nested loops,
    # and the re-linearisations are batched (ESGRA.loop = Flat(batch_axis=...)).
    solver = dataclasses.replace(solver, loop=Flat(batch_axis=_BATCH_AXIS))
    vmapped = eqx.filter_vmap(_optimum, in_axes=(None, 0, 0, None), axis_name=_BATCH_AXIS)
    return _in_lanes(lambda r, z: vmapped(family, r, z, solver), z0.shape[0], rows, z0)


def _batch_extras(family: AbstractFamily, rows, z, multipliers: Multipliers):
    vmapped = eqx.filter_vmap(_extras, in_axes=(None, 0, 0, 0))
    return _in_lanes(lambda r, x, m: vmapped(family, r, x, m), z.shape[0], rows, z, multipliers)


def batch_mesh() -> Mesh:
    """A one-axis ("batch") device mesh over all JAX devices."""
    return Mesh(np.asarray(jax.devices()), ("batch",))


def shard_batch(tree, mesh: Mesh | None = None):
    """Place the leading (batch) axis of every array leaf across the devices of `mesh`.

    Every process holds the whole batch (the grid is deterministic), and each device takes its slice by
    `make_array_from_callback`, which works alike on one host and on several (jax.distributed).
    """
    mesh = batch_mesh() if mesh is None else mesh
    sharding = NamedSharding(mesh, PartitionSpec("batch"))

    def put(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])

    return jax.tree.map(put, tree)


def gather(tree):
    """Bring a (possibly multi-host) sharded result to NumPy on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def _place(rows, z0, shard: bool):
    n_dev = len(jax.devices())
    if shard and n_dev > 1:
        if z0.shape[0] % n_dev:
            raise ValueError(f"a batch of {z0.shape[0]} cases cannot be split evenly over {n_dev} devices.")
        return shard_batch((rows, z0))
    return jnp.asarray(rows, dtype=float), jnp.asarray(z0, dtype=float)


def _compiled(name: str, fun, *args, kind: str, store: bool = True, **hooks):
    # Programs go through stagejax's cache (stagejax._cache): within a process a second sweep of the same
    # configuration reuses the executable, across processes the stored program is loaded. A stored
    # program is lowered for one device, so a batch sharded over several is kept in memory only. One
    # case compiles like a single solve, a vmapped batch with XLA's defaults (stagejax/nlp/_compile.py).
    program = compile_program(name, fun, *args, compiler_options=kind, store=store, **hooks)
    return program, (0.0 if program.source == "memory" else program.lower_s + program.compile_s)


def _stand_ins(family: AbstractFamily, row, z0):
    # Stand-ins of an optimum and its multipliers, shaped like z0 (with its batch axis, if any): only
    # their shapes enter the extras' program. Distinct arrays, as the solve's outputs are (a program is
    # compiled for its arguments' sharing of arrays).
    tp = eqx.filter_eval_shape(_build, family, row)  # the problem's structure: the multipliers' sizes
    batch = z0.shape[:-1]
    multipliers = Multipliers(
        jnp.zeros((*batch, tp.num_eq)),
        jnp.zeros((*batch, tp.num_ineq)),
        jnp.zeros(z0.shape),
        jnp.zeros(z0.shape),
    )
    return jnp.zeros(z0.shape), multipliers


def _two_programs(names, functions, args, extra_args, *, kind, on_traced=None, **options):
    """The solve's program `functions[0](*args)` and the extras' program `functions[1](*extra_args())`.

    The extras are traced once the solve is (`extra_args` is called then), in a second thread, so that
    the two XLA compiles run side by side (XLA compiles without holding Python's GIL): a cold start waits
    for the larger of them instead of their sum. Returns both programs and their summed seconds.
    """
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        pending = []

        def traced():
            extras = (names[1], functions[1], *extra_args())
            pending.append(pool.submit(_compiled, *extras, kind=kind, **options))
            if on_traced is not None:
                on_traced()

        solve, seconds = _compiled(names[0], functions[0], *args, kind=kind, on_traced=traced, **options)
        if not pending:  # a program this process already had: no trace, no call of `traced`
            traced()
        extras, extra_seconds = pending[0].result()
    return solve, extras, seconds + extra_seconds


def compile_case(family: AbstractFamily, row, z0, solver: ESGRA, quick: bool = False, *, on_traced=None):
    """Compile one case of `family`.

    A case is two programs, compiled side by side: its solve, and what is derived from the optimum (the
    objective, the sensitivities, the family's outputs, which may re-simulate the trajectory).

    Arguments:
        family: the problem family.
        row: (len(family.names()),) a case's values (`family.row(...)`; only its shape matters here).
        z0: (n,) start.
        solver: ESGRA options.
        quick: the quick tier where the programs are compiled (stagejax/_upgrade.py): for a sweep of a
            few cases, which run a few times slower on it.
        on_traced: called once the solve's program is traced (see `stagejax._cache.compile_program`).

    Returns:
        (run, compile_s): `run(row, z0)` solves the case at `row` from `z0` (a CaseResult); compile_s sums
        both programs' tracing and compiling (0 for programs this process already had).
    """
    row, z0 = jnp.asarray(row, dtype=float), jnp.asarray(z0, dtype=float)
    optimum, extras, seconds = _two_programs(
        ("sweep_optimum", "sweep_extras"),
        (_optimum, _extras),
        (family, row, z0, solver),
        lambda: (family, row, *_stand_ins(family, row, z0)),
        kind="solve",
        quick=quick,
        on_traced=on_traced,
    )

    def run(row, z0):
        row = jnp.asarray(row, dtype=float)
        z, multipliers, status = optimum(family, row, jnp.asarray(z0, dtype=float), solver)
        return _result(z, multipliers, status, extras(family, row, z, multipliers))

    return run, seconds


def compile_batch(family: AbstractFamily, rows, z0, solver: ESGRA, shard: bool = True):
    """Compile the vmapped case computation for batches shaped like `rows` (B, len(family.names())) and
    `z0` (B, n): two programs, as for one case (`compile_case`), each vmapped.

    Arguments:
        shard: shard the batch axis across all JAX devices (B must be a multiple of the device count).

    Returns:
        (run, compile_s): `run(rows, z0)` solves one batch (placing it on the devices first).

    Raises:
        ValueError: when sharding and B is not a multiple of the number of devices.
    """
    row = np.asarray(rows, dtype=float)[0]  # before placing: a sharded array may span other processes
    rows, z0 = _place(rows, z0, shard)
    sharded = shard and len(jax.devices()) > 1

    target = NamedSharding(batch_mesh(), PartitionSpec("batch"))

    def on_devices(tree):
        # The solve's outputs as the extras' program was compiled for them: sharded over the batch axis.
        def put(a):
            return a if a.sharding.is_equivalent_to(target, a.ndim) else jax.device_put(a, target)

        return jax.tree.map(put, tree) if sharded else tree

    def extra_args():
        stand_ins = _stand_ins(family, row, z0)
        return (family, rows, *(shard_batch(stand_ins) if sharded else stand_ins))

    optimum, extras, seconds = _two_programs(
        ("sweep_batch", "sweep_batch_extras"),
        (_batch_optimum, _batch_extras),
        (family, rows, z0, solver),
        extra_args,
        kind="sweep",
        store=not sharded,
    )

    def run(rows, z0):
        rows, z0 = _place(rows, z0, shard)
        z, multipliers, status = optimum(family, rows, z0, solver)
        return _result(z, multipliers, status, extras(family, rows, *on_devices((z, multipliers))))

    return run, seconds


def solve_batch(family: AbstractFamily, rows, z0, solver: ESGRA, shard: bool = True) -> CaseResult:
    """Solve a batch of cases (compiling first when this process has not); see `compile_batch`."""
    run, _ = compile_batch(family, rows, z0, solver, shard=shard)
    return run(rows, z0)
