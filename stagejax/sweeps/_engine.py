"""The per-case computation of a sweep and its jitted single and batched (vmapped, sharded) forms.

One case: put the case's vehicle values into the transcribed problem, solve with ESGRA (throw=False),
take the payload sensitivities from the multipliers and re-simulate the optimum with diffrax to measure
the orbit errors independently of the mesh. The same function is jitted alone (`solve_case`) and vmapped
over a batch (`solve_batch`); the vehicle values are array leaves, so neither retraces when they change.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._cache import compile_program
from .._solve import simulate
from ..nlp import ESGRA, Flat, Multipliers, minimize
from ..physics import orbit_of
from ._sensitivity import payload_gradient
from ._values import VehicleValues, find_vehicle, find_vehicle_data, set_vehicle_values


class CaseResult(eqx.Module):
    """What a sweep keeps of one case (arrays; a leading batch axis under vmap).

    Fields:
        z: the returned decision vector.
        payload_kg: kc mc_ref at z.
        mp_kg: (S,) loaded propellant of each stage at z.
        liftoff_kg: lift-off mass at z (paper Eq. 18).
        status: `Status` code of the solve; success: whether it converged.
        cycles: gradient cycles; P, Q: constraint and optimality errors at z.
        dpayload: d payload*/d(vehicle values), a VehicleValues [kg per unit].
        altitude_err_m, speed_err_m_s, inclination_err_deg: re-simulated final orbit minus target.
        integrated: whether every phase of the re-simulation integrated.
        multipliers: the solver's `Multipliers` at z.
    """

    z: Array
    payload_kg: Array
    mp_kg: Array
    liftoff_kg: Array
    status: Array
    success: Array
    cycles: Array
    P: Array
    Q: Array
    dpayload: VehicleValues
    altitude_err_m: Array
    speed_err_m_s: Array
    inclination_err_deg: Array
    integrated: Array
    multipliers: Multipliers


def case_quantities(tp, z):
    """(payload [kg], propellant (S,) [kg], lift-off mass [kg]) of the decision vector z (traceable)."""
    p = tp.decode(z).p
    vehicle = find_vehicle(tp)
    sizing = vehicle.sizing_from(p)
    return (
        vehicle.payload_mass(p["kc"]),
        vehicle.propellant_mass(sizing),
        vehicle.liftoff_mass(sizing, p["kc"]),
    )


def orbit_errors(tp, z):
    """Re-simulated (diffrax, Dopri8) final orbit minus target: altitude [m], speed [m/s], inclination [deg].

    Also returns whether all phases integrated.
    """
    resim = simulate(tp.problem, tp.unpack(z))
    data = find_vehicle_data(tp)
    orbit = orbit_of(data.earth, resim.boundary.x_end[-1])
    return (
        orbit.altitude - data.target.altitude,
        orbit.speed - data.target.speed(data.earth),
        jnp.rad2deg(orbit.inclination - data.target.inclination),
        jnp.all(resim.integrated),
    )


def _case(tp, values: VehicleValues, z0, solver: ESGRA) -> CaseResult:
    case = set_vehicle_values(tp, values)
    sol = minimize(case.nlp, z0, solver=solver, throw=False)
    payload, mp, liftoff = case_quantities(case, sol.x)
    dpayload = payload_gradient(tp, values, sol.x, sol.multipliers)
    alt, speed, inc, ok = orbit_errors(case, sol.x)
    return CaseResult(
        z=sol.x,
        payload_kg=payload,
        mp_kg=mp,
        liftoff_kg=liftoff,
        status=sol.code,
        success=sol.success,
        cycles=sol.iterations,
        P=sol.P,
        Q=sol.Q,
        dpayload=dpayload,
        altitude_err_m=alt,
        speed_err_m_s=speed,
        inclination_err_deg=inc,
        integrated=ok,
        multipliers=sol.multipliers,
    )


_BATCH_AXIS = "cases"

# Module-level jitted functions: their compile caches are keyed on the transcribed problem's structure
# and the solver options, so repeated sweeps of one configuration compile once per process.
solve_case = eqx.filter_jit(_case)


# On the CPU a batch is solved in lanes of at most this many cases: a lax.map over vmapped groups. Wider
# vmaps ran slower per case on the development CPU (benchmarks/results/2026-12-15-flat-batched-loop.md),
# the batched state (a dense Jacobian per case, several copies) outgrowing the caches. Other backends
# vectorise the whole batch.
CPU_LANES = 32


def _lanes(size: int) -> int:
    if jax.default_backend() == "cpu" and size > CPU_LANES and size % CPU_LANES == 0:
        return CPU_LANES
    return size


def _batch(tp, values: VehicleValues, z0, solver: ESGRA) -> CaseResult:
    # ESGRA's flat loop with the batch axis named: the cases do not wait for each other's nested loops,
    # and the re-linearisations are batched (ESGRA.loop = Flat(batch_axis=...)).
    solver = dataclasses.replace(solver, loop=Flat(batch_axis=_BATCH_AXIS))
    vmapped = eqx.filter_vmap(_case, in_axes=(None, 0, 0, None), axis_name=_BATCH_AXIS)
    size = z0.shape[0]
    lanes = _lanes(size)

    def batched(values, z0):
        if lanes == size:
            return vmapped(tp, values, z0, solver)
        groups = jax.tree.map(lambda a: a.reshape(size // lanes, lanes, *a.shape[1:]), (values, z0))
        out = lax.map(lambda g: vmapped(tp, g[0], g[1], solver), groups)
        return jax.tree.map(lambda a: a.reshape(size, *a.shape[2:]), out)

    return batched(values, z0)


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


def _place(values, z0, shard: bool):
    n_dev = len(jax.devices())
    if shard and n_dev > 1:
        if z0.shape[0] % n_dev:
            raise ValueError(f"a batch of {z0.shape[0]} cases cannot be split evenly over {n_dev} devices.")
        return shard_batch((values, z0))
    return values, z0


def compiled(name: str, fun, *args, store: bool = True):
    """(compiled `fun` for arguments like `args`, seconds to get it; 0 when this process had it already).

    Programs go through stagejax's cache (`stagejax._cache`): within a process a second sweep of the
    same configuration reuses the executable, and across processes the stored program and its XLA
    executable are loaded instead of traced and compiled. XLA's default options: stagejax's CPU compiler
    options slow the vmapped batch (nlp/_compile.py).

    Arguments:
        name: the program's name in the cache.
        store: keep the program in the cache; False for arguments sharded over several devices (a
            stored program is lowered for one device).
    """
    program = compile_program(name, fun, *args, store=store)
    return program, (0.0 if program.source == "memory" else program.lower_s + program.compile_s)


def compile_case(tp, values: VehicleValues, z0, solver: ESGRA):
    """(run, compile_s): `run(values, z0)` solves one case with the jitted case function."""
    program, seconds = compiled("sweep_case", _case, tp, values, z0, solver)
    return (lambda values, z0: program(tp, values, z0, solver)), seconds


def compile_batch(tp, values: VehicleValues, z0, solver: ESGRA, shard: bool = True):
    """Compile the vmapped case function for batches shaped (and sharded) like `values`, `z0`.

    Returns:
        (run, compile_s): `run(values, z0)` solves one batch (placing it on the devices first).
    """
    values, z0 = _place(values, z0, shard)
    sharded = shard and len(jax.devices()) > 1
    program, seconds = compiled("sweep_batch", _batch, tp, values, z0, solver, store=not sharded)

    def run(values, z0):
        values, z0 = _place(values, z0, shard)
        return program(tp, values, z0, solver)

    return run, seconds


def solve_batch(tp, values: VehicleValues, z0, solver: ESGRA, shard: bool = True) -> CaseResult:
    """Solve a batch of cases with the vmapped, jitted case function.

    Arguments:
        tp: the nominal TranscribedProblem.
        values: VehicleValues with a leading batch axis B.
        z0: (B, n) initial decision vectors.
        solver: ESGRA options.
        shard: shard the batch axis across all JAX devices (B must be a multiple of the device count).

    Returns:
        CaseResult with a leading batch axis.

    Raises:
        ValueError: when sharding and B is not a multiple of the number of devices.
    """
    values, z0 = _place(values, z0, shard)
    return _solve_batch(tp, values, z0, solver)


_solve_batch = eqx.filter_jit(_batch)


def stack_values(rows: list[VehicleValues]) -> VehicleValues:
    """Stack per-case VehicleValues along a new leading axis."""
    return jax.tree.map(lambda *a: jnp.stack(a), *rows)
