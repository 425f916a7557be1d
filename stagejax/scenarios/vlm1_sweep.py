"""VLM-1 technology-level sweeps: the VLM-1 problem as a family over its vehicle values.

`VLM1Family` is the VLM-1 staging optimization of one scenario as a `stagejax.sweeps.AbstractFamily`: its
parameters are the stage values ms0<k> [kg], r<k> [-], isp<k> [s], thrust<k> [N], mp_ref<k> [kg] (k the
1-based stage) and mp12_scale [-] (`_vehicle_values`), and each case adds the payload, the propellant
split, the lift-off mass, d payload*/d value and the re-simulated orbit errors to the sweep's table.
`sweep_vlm1` is the sweep the command line runs; `payload_sensitivities` gives the same derivatives for
one solve.

The VLM-1 objective is f = -kc and the payload kc mc_ref (docs/model.md), so
d payload*/d theta = -mc_ref df*/d theta, with df*/d theta from the multipliers (envelope theorem,
`stagejax.sweeps.lagrangian_gradient`); the bounds of the VLM-1 NLP do not depend on the vehicle values.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._solve import simulate
from ..nlp import ESGRA
from ..physics import orbit_of
from ..sweeps import AbstractFamily, SweepResult, lagrangian_gradient, sweep
from ..transcription import TranscribedProblem, transcribe
from ._vehicle_values import (
    SCALE_NAME,
    VehicleValues,
    find_vehicle,
    find_vehicle_data,
    named_derivatives,
    parse_name,
    set_vehicle_values,
    values_for,
)
from .ascent import flight_loads, has_limits
from .vehicle_data import VehicleData, load_vehicle_data
from .vlm1 import SWEEP_SEGMENTS, vlm1_problem, vlm1_solver, vlm1_transcription

_UNITS = {"ms0": "[kg]", "r": "[-]", "isp": "[s]", "thrust": "[N]", "mp_ref": "[kg]", "mp12_scale": "[-]"}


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


def orbit_errors(tp, z, resim=None):
    """Re-simulated (diffrax, Dopri8) final orbit minus target: altitude [m], speed [m/s], inclination [deg].

    Also returns whether all phases integrated. `resim`: the re-simulation of z when the caller has it.
    """
    resim = simulate(tp.problem, tp.unpack(z)) if resim is None else resim
    data = find_vehicle_data(tp)
    orbit = orbit_of(data.earth, resim.boundary.x_end[-1])
    return (
        orbit.altitude - data.target.altitude,
        orbit.speed - data.target.speed(data.earth),
        jnp.rad2deg(orbit.inclination - data.target.inclination),
        jnp.all(resim.integrated),
    )


def flight_load_maxima(tp, z, resim=None):
    """Largest dynamic pressure [Pa] and axial load factor [-] of the re-simulated case (traceable).

    Taken at the re-simulation's saved points (1001 per phase, `stagejax.simulate`); the sweep table's
    `resim_max_q_pa` and `resim_max_axial_g`. `resim`: the re-simulation of z when the caller has it.
    """
    traj = tp.unpack(z)
    resim = simulate(tp.problem, traj) if resim is None else resim
    loads = flight_loads(tp.problem, resim.phases, traj.p)
    return {
        "resim_max_q_pa": jnp.max(jnp.stack([jnp.max(ph["q_pa"]) for ph in loads])),
        "resim_max_axial_g": jnp.max(jnp.stack([jnp.max(ph["axial_g"]) for ph in loads])),
    }


class VLM1Family(AbstractFamily):
    """The transcribed VLM-1 problem of one scenario as a family over its vehicle values.

    Arguments:
        tp: the nominal TranscribedProblem (`vlm1_problem` transcribed).
        scenario: its scenario name (for labels).
    """

    tp: TranscribedProblem
    scenario: str = eqx.field(static=True, default="nominal")

    def _values(self) -> VehicleValues:
        return VehicleValues.of(find_vehicle(self.tp))

    def names(self) -> tuple[str, ...]:
        # From the stage count (a shape), so that it works on a traced family too.
        stages = range(1, self._values().ms0.shape[-1] + 1)
        names = [f"{prefix}{k}" for prefix in ("ms0", "r", "isp", "thrust", "mp_ref") for k in stages]
        return (*names, SCALE_NAME) if len(stages) >= 2 else tuple(names)

    def nominal(self) -> dict[str, float]:
        base = self._values()
        values = [np.asarray(getattr(base, f)) for f in ("ms0", "r", "isp", "thrust_vac", "mp_ref")]
        flat = [float(v) for field in values for v in field]
        if len(flat) < len(self.names()):
            flat.append(1.0)  # mp12_scale
        return dict(zip(self.names(), flat, strict=True))

    def build(self, values: Mapping[str, Array]) -> TranscribedProblem:
        # In `names()` order, so mp12_scale (last) scales the mp_ref values set before it.
        names = tuple(n for n in self.names() if n in values)
        row = jnp.stack([jnp.asarray(values[n], dtype=float) for n in names])
        return set_vehicle_values(self.tp, values_for(self._values(), names, row))

    def base(self) -> TranscribedProblem:
        return self.tp

    def check(self, names: tuple[str, ...]) -> None:
        n_stages = int(np.asarray(self._values().ms0).size)
        for name in names:
            parse_name(name, n_stages)

    def outputs(self, tp, z):
        payload, mp, liftoff = case_quantities(tp, z)
        # One re-simulation serves the orbit errors and the load maxima.
        resim = simulate(tp.problem, tp.unpack(z))
        alt, speed, inc, _ = orbit_errors(tp, z, resim)
        out = {"payload_kg": payload, "mp1_kg": mp[0], "mp2_kg": mp[1]}
        out["split"] = mp[1] / (mp[0] + mp[1])
        out["liftoff_kg"] = liftoff
        out.update(altitude_err_m=alt, speed_err_m_s=speed, inclination_err_deg=inc)
        return out | flight_load_maxima(tp, z, resim)

    def payload_derivatives(self, sensitivities):
        """d payload*/d value [kg per unit] from d f*/d value (f = -kc, payload = kc mc_ref)."""
        return -float(np.asarray(find_vehicle(self.tp).mc_ref)) * np.asarray(sensitivities)

    def derived(self, names, table):
        return {f"dpayload_d{n}": self.payload_derivatives(table[f"dobjective_d{n}"]) for n in names}

    def figure_columns(self) -> dict[str, str]:
        return {"payload_kg": "optimal payload [kg]", "split": "propellant split mp2 / (mp1 + mp2) [-]"}

    def axis_label(self, name: str) -> str:
        for prefix, unit in sorted(_UNITS.items(), key=lambda kv: -len(kv[0])):
            if name.startswith(prefix):
                return f"{name} {unit}"
        return name

    @property
    def label(self) -> str:
        return f"VLM-1 scenario {self.scenario}"


def vlm1_family(
    scenario: str = "2",
    transcription: str = "collocation",
    segments: int = SWEEP_SEGMENTS,
    data: VehicleData | None = None,
    max_q: float | None = None,
    max_axial_g: float | None = None,
) -> VLM1Family:
    """The VLM-1 family of a scenario, transcription and mesh (data: default the packaged vlm1.toml).

    max_q [Pa] and max_axial_g [-] are the structural limits of `vlm1_problem` (None: no limit); every
    case of the family flies under them, and they are part of the sweep's checkpoint key.

    Raises:
        ValueError: for an unknown scenario or transcription, or a limit that is not a positive finite
            number.
    """
    data = load_vehicle_data() if data is None else data
    problem = vlm1_problem(scenario, data=data, max_q=max_q, max_axial_g=max_axial_g)
    tp = transcribe(problem, vlm1_transcription(transcription, segments, has_limits(problem)))
    return VLM1Family(tp, scenario)


def sweep_vlm1(
    scenario: str,
    grid: Mapping[str, Sequence[float]],
    transcription: str = "collocation",
    segments: int = SWEEP_SEGMENTS,
    batch: int = 32,
    out: str | os.PathLike | None = None,
    warm_start: str | np.ndarray = "auto",
    data: VehicleData | None = None,
    solver: ESGRA | None = None,
    shard: bool = True,
    runner: str = "auto",
    workers: int | None = None,
    progress: bool = True,
    figures: bool = True,
    max_q: float | None = None,
    max_axial_g: float | None = None,
) -> SweepResult:
    """Full-factorial technology-level sweep of the VLM-1 staging optimization (`stagejax.sweep` of
    `VLM1Family`).

    Arguments:
        scenario: "nominal", "1" or "2" (see `stagejax.scenarios.vlm1.SCENARIOS`).
        grid: parameter name -> values; names ms0<k> [kg], r<k> [-], isp<k> [s], thrust<k> [N],
            mp_ref<k> [kg] (k the 1-based stage) or mp12_scale [-] (mp_ref of stages 1 and 2 together).
        transcription: "collocation" (Hermite-Simpson) or "shooting".
        segments: segments per phase.
        data: vehicle data (default the packaged vlm1.toml); the nominal point of the grid.
        solver: ESGRA options (default `vlm1_solver()`, eps_q = 1e-8, as every VLM-1 run: about 1e-6 kg
            of payload, docs/solver.md, Tolerances; ESGRA's own 1e-10 is at the round-off floor of some
            points of the map, where a case may end with `step_failed`).
        batch, out, warm_start, shard, runner, workers, progress, figures: as in `stagejax.sweep`.
        max_q: dynamic-pressure limit [Pa] of every case (`vlm1_problem`), or None (no limit).
        max_axial_g: axial load-factor limit [-] of every case, or None (no limit).

    Returns:
        SweepResult whose table adds payload_kg, mp1_kg, mp2_kg, split, liftoff_kg, dpayload_d<name>,
        altitude_err_m, speed_err_m_s, inclination_err_deg, resim_max_q_pa and resim_max_axial_g;
        `nominal["payload_kg"]` is the warm start's payload.

    Raises:
        ValueError: for an unknown scenario, transcription, parameter name, warm start or runner, a bad
            grid, a batch or a worker count below 1, a warm-start vector of the wrong size, or a limit
            that is not a positive finite number.
    """
    family = vlm1_family(scenario, transcription, segments, data, max_q=max_q, max_axial_g=max_axial_g)
    solver = vlm1_solver() if solver is None else solver
    return sweep(
        family,
        grid,
        batch=batch,
        out=out,
        stem=f"sweep_{scenario}",
        warm_start=warm_start,
        solver=solver,
        shard=shard,
        runner=runner,
        workers=workers,
        progress=progress,
        figures=figures,
    )


def payload_gradient(tp, values: VehicleValues, z, multipliers) -> VehicleValues:
    """d payload*/d(values) [kg per unit of each value] at the optimum z (traceable)."""
    mc_ref = find_vehicle(tp).mc_ref
    grads = lagrangian_gradient(lambda v: set_vehicle_values(tp, v), values, z, multipliers)
    return jax.tree.map(lambda g: -mc_ref * g, grads)


@eqx.filter_jit
def _payload_gradient(tp, z, multipliers):
    return payload_gradient(tp, VehicleValues.of(find_vehicle(tp)), z, multipliers)


def payload_sensitivities(solution, names: Sequence[str] = ("ms01", "ms02", "r1", "r2")) -> dict[str, float]:
    """d payload*/d theta of one solve, from its multipliers (envelope theorem, see the module docstring).

    Arguments:
        solution: an `OCPSolution` of a VLM-1 problem (`stagejax.solve`, `solve_vlm1`).
        names: parameter names (ms0<k> [kg], r<k> [-], isp<k> [s], thrust<k> [N], mp_ref<k> [kg],
            mp12_scale [-]; k 1-based).

    Returns:
        name -> d payload*/d theta in kg per unit of theta. Meaningful only when the solve converged.

    Raises:
        ValueError: for an unknown parameter name.
    """
    tp = solution.transcribed
    base = VehicleValues.of(find_vehicle(tp))
    names = tuple(names)
    named_derivatives(base, base, names)  # validates the names before the compile
    grads = _payload_gradient(tp, solution.z, solution.result.multipliers)
    d = np.asarray(named_derivatives(base, grads, names))
    return {name: float(v) for name, v in zip(names, d, strict=True)}
