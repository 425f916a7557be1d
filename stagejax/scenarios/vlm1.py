"""The VLM-1 staging-optimization problem (paper section "Staging optimization of VLM-1 launch vehicle").

The vehicle, the launch site, the target and the phase table are data (data/vlm1.toml, every value with
its source); this module only turns them into a `Problem`: one phase per row of the phase table, control
laws from its law columns, the sizing parameters k1, k2, kc (paper Eqs. 15-17), the initial state
(Eq. 20), the final orbit (Eq. 21), the propellant inequalities (Eq. 22) and, in scenario 2, the total
propellant (Eq. 28). Objective: maximise kc (Eq. 24).
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp

from ..physics import air_flight_path_angle, orbit_of
from ..physics.earth import Earth
from ..problem import Constant, Free, GravityTurn, Linear, Parameter, Phase, Problem
from .vehicle_data import VehicleData, load_vehicle_data

SCENARIOS = {
    "nominal": "k1 = k2 = 1 (the vehicle as built): maximise the payload",
    "1": "stage-2 propellant free (k2), stage 1 as built",
    "2": "k1 and k2 free with mp1 + mp2 = mp_ref1 + mp_ref2 (24 080 kg)",
}
# Bounds of the free phase durations [s]: wide enough for any resizing (they never become active), and
# independent of the vehicle data so that new data values do not change the compiled problem.
_DURATION_BOUNDS = (1.0, 2000.0)
_FREE_SIZING = {"nominal": (), "1": ("k2",), "2": ("k1", "k2")}
STATE_NAMES = ("R", "l", "lat", "V_R", "V_l", "V_lat", "dmp1", "dmp2", "dmp3")
CONTROL_NAMES = ("pitch", "yaw")


@dataclasses.dataclass(frozen=True)
class VLM1Guess:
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


class VLM1Constraints(eqx.Module):
    """Boundary equalities and inequalities of the VLM-1 problem (paper Eqs. 20-22 and 28), scaled."""

    data: VehicleData
    x0: jnp.ndarray
    state_scale: jnp.ndarray
    mass_scale: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float))
    fixed_controls: tuple[tuple[int, int, int, float], ...] = eqx.field(static=True)
    burnout: tuple[tuple[int, int], ...] = eqx.field(static=True)
    total_propellant: bool = eqx.field(static=True)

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
        if self.total_propellant:
            vehicle = self.data.vehicle
            mp = vehicle.propellant_mass(vehicle.sizing_from(b.p))
            parts.append(
                jnp.atleast_1d((mp[0] + mp[1] - vehicle.mp_ref[0] - vehicle.mp_ref[1]) / self.mass_scale)
            )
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


def vlm1_problem(
    scenario: str = "1",
    data: VehicleData | None = None,
    guess: VLM1Guess = VLM1Guess(),
    free_attitude: bool = False,
) -> Problem:
    """The VLM-1 staging optimization as a multi-phase optimal control problem.

    Arguments:
        scenario: "nominal" (k1 = k2 = 1), "1" (k2 free) or "2" (k1, k2 free, mp1 + mp2 fixed).
        data: vehicle data; default the packaged data/vlm1.toml.
        guess: the initial guess of the named angles, the coast and kc.
        free_attitude: replace the linear pitch and yaw laws of the exo-atmospheric phases (no
            aerodynamics) by free piecewise-linear controls.

    Returns:
        The Problem.

    Raises:
        ValueError: for an unknown scenario or inconsistent phase data.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}.")
    data = load_vehicle_data() if data is None else data
    earth, vehicle = data.earth, data.vehicle
    n_stages = vehicle.n_stages
    if n_stages != 3:
        raise ValueError(f"the VLM-1 problem needs 3 stages; the data has {n_stages}.")
    free_sizing = _FREE_SIZING[scenario]
    angles = {name: math.radians(v) for name, v in guess.angles_deg}
    angle = AirPathAngle(earth)
    burn_times = vehicle.burn_time(earth.g0, jnp.ones(n_stages))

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
    burned = jnp.zeros(n_stages)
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
            duration = jnp.maximum(burn_times[row.burning - 1] - burned[row.burning - 1], 1.0)
            bounds = _DURATION_BOUNDS
        else:
            duration, bounds = guess.coast_s, _DURATION_BOUNDS
        phases.append(
            Phase(row.name, data.dynamics(row), tuple(laws), duration=duration, duration_bounds=bounds)
        )
        t += duration
        if row.burning > 0:
            burned = burned.at[row.burning - 1].add(duration)

    burnout = []
    for stage in range(n_stages):
        burning = [i for i, row in enumerate(data.phases) if row.burning == stage + 1]
        if burning and data.stage_burn_times[stage] is None:
            burnout.append((burning[-1], stage))

    liftoff = float(vehicle.liftoff_mass(jnp.ones(n_stages), guess.kc))
    v_unit = math.sqrt(float(earth.mu) / float(earth.radius))
    state_scale = jnp.array(
        [float(earth.radius), 1.0, 1.0, v_unit, v_unit, v_unit, liftoff, liftoff, liftoff]
    )
    x0 = data.launch_site.initial_state(earth, n_stages)
    constraints = VLM1Constraints(
        data, x0, state_scale, liftoff, tuple(fixed_controls), tuple(burnout), scenario == "2"
    )
    parameters = [
        Parameter("k1", 1.0, 0.2, 2.0, free="k1" in free_sizing),
        Parameter("k2", 1.0, 0.2, 2.0, free="k2" in free_sizing),
        Parameter("kc", guess.kc, 0.0, 20.0),
    ]
    return Problem(
        phases,
        STATE_NAMES,
        CONTROL_NAMES,
        x0=x0,
        objective=_objective,
        equality=constraints.equality,
        inequality=constraints.inequality,
        parameters=parameters,
        state_scale=state_scale,
        time_scale=jnp.sqrt(earth.radius**3 / earth.mu),
    )


def write_calibrated_ms3(ms3: float, note: str, path: str | Path | None = None) -> Path:
    """Rewrite the stage-3 structural mass line `ms3 = ...` of a vehicle data file.

    Arguments:
        ms3: the calibrated value [kg].
        note: how it was obtained (written as the comment line above the value).
        path: the TOML file; default the packaged data/vlm1.toml.

    Returns:
        The path written.

    Raises:
        ValueError: if the file has no single `ms3 = ...` line.
    """
    path = Path(path) if path is not None else Path(__file__).parent / "data" / "vlm1.toml"
    text = path.read_text()
    pattern = re.compile(r"^(#[^\n]*\n)?ms3 = [^\n]*$", re.MULTILINE)
    if len(pattern.findall(text)) != 1:
        raise ValueError(f"{path} must hold exactly one line 'ms3 = ...'.")
    text = pattern.sub(f"# {note}\nms3 = {ms3:.6f}", text)
    path.write_text(text)
    return path


TRANSCRIPTIONS = ("collocation", "shooting")
DEFAULT_SEGMENTS = 10


def vlm1_transcription(kind: str = "collocation", segments: int = DEFAULT_SEGMENTS):
    """The transcription of a VLM-1 run: "collocation" (Hermite-Simpson) or "shooting" (multiple shooting).

    Raises:
        ValueError: for an unknown kind or a segment count below 1.
    """
    from ..transcription import HermiteSimpson, MultipleShooting

    if kind not in TRANSCRIPTIONS:
        raise ValueError(f"unknown transcription {kind!r}; choose one of {list(TRANSCRIPTIONS)}.")
    if not isinstance(segments, int) or segments < 1:
        raise ValueError(f"segments must be a positive integer; got {segments!r}.")
    return HermiteSimpson(segments=segments) if kind == "collocation" else MultipleShooting(segments=segments)


def solve_vlm1(
    scenario: str = "1",
    transcription: str = "collocation",
    segments: int = DEFAULT_SEGMENTS,
    data: VehicleData | None = None,
    solver=None,
    free_attitude: bool = False,
):
    """Solve one VLM-1 case from the default guess.

    Arguments:
        scenario: "nominal", "1" or "2".
        transcription: "collocation" or "shooting".
        segments: segments per phase.
        data: vehicle data (default: the packaged file).
        solver: an ESGRA instance (default settings when None).
        free_attitude: free piecewise-linear pitch and yaw in the exo-atmospheric phases.

    Returns:
        OCPSolution (see `stagejax.solve`).
    """
    from .._solve import solve

    problem = vlm1_problem(scenario, data=data, free_attitude=free_attitude)
    return solve(problem, vlm1_transcription(transcription, segments), solver)
