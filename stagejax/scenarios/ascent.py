"""A launch-vehicle ascent with staging optimization, built from vehicle data (paper Eqs. 15-28).

The vehicle, the launch site, the target and the phase table are data (a TOML file, every value with its
source); this module only turns them into a `Problem`: one phase per row of the phase table, control
laws from its law columns, the sizing parameters k_j and kc (paper Eqs. 15-17), the initial state
(Eq. 20), the final circular orbit (Eq. 21), the propellant inequalities at each stage's burnout
(Eq. 22) and, optionally, a fixed total propellant of some stages (Eq. 28). Objective: maximise kc (Eq. 24).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..physics import air_flight_path_angle, orbit_of
from ..physics.dynamics import AscentDynamics
from ..physics.earth import Earth
from ..problem import Constant, Free, GravityTurn, Linear, Parameter, Phase, Problem
from ..problem._problem import at_points_by_group, phase_groups
from .vehicle_data import VehicleData

CONTROL_NAMES = ("pitch", "yaw")
# Bounds of the free phase durations [s]: wide enough for any resizing (they never become active), and
# independent of the vehicle data so that new data values do not change the compiled problem.
_DURATION_BOUNDS = (1.0, 2000.0)


@dataclasses.dataclass(frozen=True)
class AscentGuess:
    """The default initial guess: values of the phase table's named angles [deg] and free durations [s].

    One guess serves every scenario and transcription; the burn durations follow from the guessed
    sizing (burn time = mp g0 Isp / T), the pitch at the start of the gravity turn is made continuous by
    fixed-point passes of the forward simulation.
    """

    angles_deg: tuple[tuple[str, float], ...] = (
        ("theta_2", 88.0),
        ("theta_3", 87.0),
        ("theta_6", 10.0),
        ("theta_7", -5.0),
        ("psi_A", 1.9),
        ("psi_6", 1.9),
        ("psi_7", 1.9),
    )
    coast_s: float = 290.0
    kc: float = 1.0


class AirPathAngle(eqx.Module):
    """Pitch of the gravity turn: the flight-path angle of the air-relative velocity, f(t, x, p)."""

    earth: Earth

    def __call__(self, t, x, p):
        return air_flight_path_angle(self.earth, x)


def check_limit(name: str, value, unit: str) -> float | None:
    """A structural limit as a float, or None for no limit.

    Arguments:
        name: the option's name, for the message (e.g. "max_q").
        value: the limit, or None.
        unit: its unit, for the message.

    Raises:
        ValueError: for a limit that is not a positive finite number.
    """
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if isinstance(value, bool) or not math.isfinite(number) or number <= 0.0:
        raise ValueError(
            f"{name} must be a positive finite number [{unit}]; got {value!r}. Give the limit in {unit}, "
            f"or None (no limit)."
        )
    return number


class StructuralLimits(eqx.Module):
    """Path inequalities of one phase: dynamic pressure and axial load factor below their limits.

    Rows, each scaled by its limit so that it is O(1): q / q_max - 1 <= 0 with q = 1/2 rho |V_A|^2
    (docs/model.md, Forces: paper Eqs. 12-13), and n / n_max - 1 <= 0 with n = (T_vac - D) / (m g0) the
    axial load factor. The limits are array leaves: a new value reuses the compiled program. A limit of
    None has no row.

    Arguments:
        dynamics: the phase's `AscentDynamics` (its masks say whether it burns and feels the air).
        max_q: the dynamic-pressure limit [Pa], or None.
        max_axial_g: the axial load-factor limit [-], or None.
    """

    dynamics: AscentDynamics
    max_q: jnp.ndarray | None
    max_axial_g: jnp.ndarray | None

    def __call__(self, t, x, u, p):
        rows = []
        if self.max_q is not None:
            rows.append(self.dynamics.dynamic_pressure(x) / self.max_q - 1.0)
        if self.max_axial_g is not None:
            rows.append(self.dynamics.axial_load_factor(x, p) / self.max_axial_g - 1.0)
        return jnp.stack(rows)


def phase_limits(dynamics: AscentDynamics, aero: bool, burning: bool, max_q, max_axial_g):
    """The `StructuralLimits` of one phase, or None where no limit applies.

    q is limited where the model has aerodynamics (outside them it is zero in the model); the load
    factor where a stage burns (in a coast it is -D / (m g0) <= 0).
    """
    q = jnp.asarray(max_q, dtype=float) if max_q is not None and aero else None
    n = jnp.asarray(max_axial_g, dtype=float) if max_axial_g is not None and burning else None
    if q is None and n is None:
        return None
    return StructuralLimits(dynamics, q, n)


def has_limits(problem: Problem) -> bool:
    """Whether an ascent problem flies under a structural limit (`problem_limits`)."""
    return any(value is not None for value in problem_limits(problem).values())


def problem_limits(problem: Problem) -> dict[str, float | None]:
    """The structural limits of an ascent problem: {"max_q_pa": ..., "max_axial_g": ...}, None if absent."""
    out = {"max_q_pa": None, "max_axial_g": None}
    for phase in problem.phases:
        limits = phase.path_ineq
        if isinstance(limits, StructuralLimits):
            for key, value in (("max_q_pa", limits.max_q), ("max_axial_g", limits.max_axial_g)):
                if value is not None:
                    out[key] = float(np.asarray(value))
    return out


def flight_loads(problem: Problem, phases, p) -> list[dict]:
    """Dynamic pressure [Pa] and axial load factor [-] along sampled phase histories (traceable).

    Arguments:
        problem: an ascent problem (its phases' dynamics are `AscentDynamics`).
        phases: per phase, a history with states `x` (k, n) (e.g. `Resimulation.phases`).
        p: the parameter dict.

    Returns:
        Per phase, {"q_pa": (k,), "axial_g": (k,)}.
    """

    # One vmapped evaluation per group of phases with the same dynamics structure (VLM-1: one group).
    def loads(dyn, x):
        return {"q_pa": dyn.dynamic_pressure(x), "axial_g": dyn.axial_load_factor(x, p)}

    return at_points_by_group(problem, phase_groups(problem), loads, [h.x for h in phases])


class AscentConstraints(eqx.Module):
    """Boundary equalities and inequalities of an ascent (paper Eqs. 20-22 and 28), scaled."""

    data: VehicleData
    x0: jnp.ndarray
    state_scale: jnp.ndarray
    mass_scale: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float))
    fixed_controls: tuple[tuple[int, int, int, float], ...] = eqx.field(static=True)
    burnout: tuple[tuple[int, int], ...] = eqx.field(static=True)
    propellant_sum: tuple[int, ...] = eqx.field(static=True)

    def final_orbit(self, b):
        """Final-orbit residuals (Eq. 21): altitude, speed, radial velocity, inclination."""
        earth, target = self.data.earth, self.data.target
        orbit = orbit_of(earth, b.x_end[-1])
        v_unit = jnp.sqrt(earth.mu / earth.radius)
        return jnp.stack(
            [
                (orbit.altitude - target.altitude) / earth.radius,
                (orbit.speed - target.speed(earth)) / v_unit,
                orbit.radial_velocity / v_unit,
                orbit.inclination - target.inclination,
            ]
        )

    def equality(self, b):
        parts = [(b.x_start[0] - self.x0) / self.state_scale]
        fixed = []
        for phase, channel, at_end, value in self.fixed_controls:
            u = b.u_end if at_end else b.u_start
            fixed.append(u[phase, channel] - value)
        if fixed:
            parts.append(jnp.stack(fixed))
        parts.append(self.final_orbit(b))
        if self.propellant_sum:
            # Eq. 28: the propellant of these stages sums to that of the reference vehicle.
            vehicle = self.data.vehicle
            mp = vehicle.propellant_mass(vehicle.sizing_from(b.p))
            idx = jnp.asarray(self.propellant_sum)
            parts.append(jnp.atleast_1d((jnp.sum(mp[idx]) - jnp.sum(vehicle.mp_ref[idx])) / self.mass_scale))
        return jnp.concatenate(parts)

    def inequality(self, b):
        vehicle = self.data.vehicle
        mp = vehicle.propellant_mass(vehicle.sizing_from(b.p))
        return jnp.stack(
            [(b.x_end[phase, 6 + stage] - mp[stage]) / self.mass_scale for phase, stage in self.burnout]
        )


def _objective(b):
    return -b.p["kc"]


def _law(kind, start, end, angle):
    if kind == "constant":
        return Constant(start)
    if kind == "linear":
        return Linear(start, end)
    if kind == "gravity_turn":
        return GravityTurn(angle=angle)
    raise ValueError(f"unknown control law {kind!r}; expected 'constant', 'linear' or 'gravity_turn'.")


def ascent_problem(
    data: VehicleData,
    free_sizing: tuple[str, ...] = (),
    propellant_sum: tuple[int, ...] = (),
    guess: AscentGuess = AscentGuess(),
    free_attitude: bool = False,
    max_q: float | None = None,
    max_axial_g: float | None = None,
) -> Problem:
    """A launch-vehicle ascent with staging optimization, from vehicle data with a phase table.

    The phases, their burning and attached stages and their pitch/yaw laws come from `data.phases`;
    sizing factors k_j (paper Eq. 15) exist for every stage whose burn time the data does not fix.

    Arguments:
        data: vehicle data (see data/vlm1.toml for the format).
        free_sizing: the sizing factors that are decision variables, e.g. ("k2",).
        propellant_sum: 1-based stages whose total propellant stays that of the reference (Eq. 28).
        guess: the initial guess of the named angles of the phase table, the coast and kc.
        free_attitude: replace the linear pitch and yaw laws of the exo-atmospheric phases (no
            aerodynamics) by free piecewise-linear controls.
        max_q: limit of the dynamic pressure 1/2 rho |V_A|^2 [Pa] in the phases with aerodynamics, or
            None (no limit); a path inequality (`StructuralLimits`).
        max_axial_g: limit of the axial load factor (T_vac - D) / (m g0) [-] in the burning phases, or
            None (no limit).

    Returns:
        The Problem (objective: maximise kc).

    Raises:
        ValueError: for an unknown sizing name, inconsistent phase data, or a limit that is not a positive
            finite number.
    """
    max_q = check_limit("max_q", max_q, "Pa")
    max_axial_g = check_limit("max_axial_g", max_axial_g, "g0")
    earth, vehicle = data.earth, data.vehicle
    n_stages = vehicle.n_stages
    sizable = [f"k{j + 1}" for j in range(n_stages) if data.stage_burn_times[j] is None]
    for name in free_sizing:
        if name not in sizable:
            raise ValueError(f"unknown sizing factor {name!r}; this vehicle has {sizable}.")
    for stage in propellant_sum:
        if f"k{stage}" not in sizable:
            raise ValueError(f"propellant_sum names stage {stage}, which is not resizable ({sizable}).")
    angles = {name: math.radians(v) for name, v in guess.angles_deg}
    angle = AirPathAngle(earth)
    derived = _derived_numbers(data, guess.kc)
    burn_times = derived["burn_times"]

    def value_of(v, fallback):
        if isinstance(v, int | float):
            return float(v)
        if v is None or v == "continuity":
            return fallback
        if v not in angles:
            raise ValueError(f"the phase table names the angle {v!r}, which the guess does not define.")
        return angles[v]

    phases, fixed_controls = [], []
    t = 0.0
    burned = np.zeros(n_stages)
    for i, row in enumerate(data.phases):
        laws = []
        for c, (kind, start, end) in enumerate(
            [(row.pitch_law, row.pitch_start, row.pitch_end), (row.yaw_law, row.yaw_start, row.yaw_end)]
        ):
            s = value_of(start, 0.0)
            e = value_of(end, s)
            if free_attitude and not row.aero and kind == "linear":
                laws.append(Free(guess=lambda tau, s=s, e=e: s + (e - s) * tau))
            else:
                laws.append(_law(kind, s, e, angle))
            if isinstance(start, int | float) and i == 0:
                fixed_controls.append((i, c, 0, float(start)))
            if isinstance(end, int | float):
                fixed_controls.append((i, c, 1, float(end)))
        if row.t_start is not None and abs(row.t_start - t) > 1e-9:
            raise ValueError(
                f"phase {row.name!r} starts at {row.t_start} s but the previous phase ends at {t} s."
            )
        if row.duration is not None:
            duration, bounds = row.duration, None
        elif row.t_end is not None:
            duration, bounds = row.t_end - t, None
        elif row.burning > 0:
            # The guess burns what is left of the stage; the optimizer may stop earlier (Eq. 22).
            duration = max(float(burn_times[row.burning - 1] - burned[row.burning - 1]), 1.0)
            bounds = _DURATION_BOUNDS
        else:
            duration, bounds = guess.coast_s, _DURATION_BOUNDS
        dynamics = data.dynamics(row)
        limits = phase_limits(dynamics, row.aero, row.burning > 0, max_q, max_axial_g)
        phases.append(
            Phase(
                row.name,
                dynamics,
                tuple(laws),
                duration=duration,
                duration_bounds=bounds,
                path_ineq=limits,
            )
        )
        t += duration
        if row.burning > 0:
            burned[row.burning - 1] += float(duration)

    burnout = []
    for stage in range(n_stages):
        burning = [i for i, row in enumerate(data.phases) if row.burning == stage + 1]
        if burning and data.stage_burn_times[stage] is None:
            burnout.append((burning[-1], stage))

    liftoff, state_scale, x0 = derived["liftoff"], derived["state_scale"], derived["x0"]
    constraints = AscentConstraints(
        data,
        x0,
        state_scale,
        liftoff,
        tuple(fixed_controls),
        tuple(burnout),
        tuple(s - 1 for s in propellant_sum),
    )
    parameters = [Parameter(name, 1.0, 0.2, 2.0, free=name in free_sizing) for name in sizable]
    parameters.append(Parameter("kc", guess.kc, 0.0, 20.0))
    return Problem(
        phases,
        ("R", "l", "lat", "V_R", "V_l", "V_lat") + tuple(f"dmp{j + 1}" for j in range(n_stages)),
        CONTROL_NAMES,
        x0=x0,
        objective=_objective,
        equality=constraints.equality,
        inequality=constraints.inequality,
        parameters=parameters,
        state_scale=state_scale,
        time_scale=derived["time_scale"],
    )


def _numbers(data: VehicleData, kc):
    # Non-dimensional units (docs/solver.md, Scaling): R_E, the circular speed at R_E, the reference
    # lift-off mass.
    earth, vehicle = data.earth, data.vehicle
    n_stages = vehicle.n_stages
    liftoff = vehicle.liftoff_mass(jnp.ones(n_stages), kc)
    v_unit = jnp.sqrt(earth.mu / earth.radius)
    state_scale = jnp.concatenate(
        [jnp.stack([earth.radius, 1.0, 1.0, v_unit, v_unit, v_unit]), jnp.full(n_stages, liftoff)]
    )
    return {
        "burn_times": vehicle.burn_time(earth.g0, jnp.ones(n_stages)),
        "liftoff": liftoff,
        "state_scale": state_scale,
        "x0": data.launch_site.initial_state(earth, n_stages),
        "time_scale": jnp.sqrt(earth.radius**3 / earth.mu),
    }


def _derived_numbers(data: VehicleData, kc: float) -> dict:
    """Burn times, lift-off mass, state and time scales, initial state: one compiled program, NumPy out.

    (Evaluated op by op, these few lines would compile a small XLA program per operation.)
    """
    from .._cache import compile_program

    args = (data, np.asarray(kc, dtype=float))
    return jax.tree.map(np.asarray, compile_program("ascent_numbers", _numbers, *args)(*args))
