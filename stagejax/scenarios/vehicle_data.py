"""Load a vehicle-and-mission data file (TOML) into typed physics modules, validating every value."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..physics.aero import INTERPOLATIONS, AxialAerodynamics
from ..physics.dynamics import AscentDynamics
from ..physics.earth import Earth
from ..physics.vehicle import Vehicle

DEFAULT_PATH = Path(__file__).parent / "data" / "vlm1.toml"

PITCH_LAWS = ("constant", "linear", "gravity_turn")
YAW_LAWS = ("constant", "linear")
CONTINUITY = "continuity"
FREE = "free"


def _as_float_array(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=float)


@dataclasses.dataclass(frozen=True)
class Phase:
    """One row of the phase table: which stage burns, what is attached, and the attitude laws.

    Law values are radians (a fixed angle), the name of an optimized parameter (e.g. "theta_2"), the string
    "continuity" (the value the previous phase ends with, paper Eq. 23), or None where the law needs none.

    Arguments:
        name: phase name.
        burning: 1-based number of the burning stage, 0 for a coast.
        attached: 1-based numbers of the stages not yet jettisoned.
        aero: whether the axial aerodynamic force is applied.
        pitch_law: "constant", "linear" or "gravity_turn" (pitch = air flight-path angle).
        pitch_start: pitch at the phase start (the constant value for a constant law).
        pitch_end: pitch at the phase end (linear laws only).
        yaw_law: "constant" or "linear".
        yaw_start: yaw at the phase start (the constant value for a constant law).
        yaw_end: yaw at the phase end (linear laws only).
        t_start: fixed start time [s], or None when it is optimized.
        t_end: fixed end time [s], or None when it is optimized or set by `duration`.
        duration: fixed phase length [s], or None.
    """

    name: str
    burning: int
    attached: tuple[int, ...]
    aero: bool
    pitch_law: str
    pitch_start: float | str | None
    pitch_end: float | str | None
    yaw_law: str
    yaw_start: float | str | None
    yaw_end: float | str | None
    t_start: float | None
    t_end: float | None
    duration: float | None

    def burning_mask(self, n_stages: int) -> np.ndarray:
        """(S,) float mask: 1 for the burning stage, 0 elsewhere (all zero in a coast)."""
        mask = np.zeros(n_stages)
        if self.burning:
            mask[self.burning - 1] = 1.0
        return mask

    def attached_mask(self, n_stages: int) -> np.ndarray:
        """(S,) float mask: 1 for the stages not yet jettisoned."""
        mask = np.zeros(n_stages)
        mask[[k - 1 for k in self.attached]] = 1.0
        return mask


class LaunchSite(eqx.Module):
    """Launch point on the rotating Earth (paper Eq. 27).

    Arguments:
        altitude: equatorial altitude R0 - R_E [m].
        longitude: Earth-fixed longitude [rad].
        latitude: geocentric latitude [rad].
        name: site name.
    """

    altitude: Array = eqx.field(converter=_as_float_array)
    longitude: Array = eqx.field(converter=_as_float_array)
    latitude: Array = eqx.field(converter=_as_float_array)
    name: str = eqx.field(static=True, default="")

    def initial_state(self, earth: Earth, n_stages: int) -> Array:
        """State of the vehicle at rest on the pad: inertial velocity = Earth rotation (paper Eq. 20, 27).

        Arguments:
            earth: the central body.
            n_stages: number of stages S (the burnt-propellant states are zero).

        Returns:
            (6 + S,) state (R0, l0, lat0, 0, Omega_E R0 cos lat0, 0, 0, ..., 0).
        """
        R0 = earth.radius + self.altitude
        head = jnp.stack(
            [R0, self.longitude, self.latitude, 0.0 * R0, earth.omega * R0 * jnp.cos(self.latitude), 0.0 * R0]
        )
        return jnp.concatenate([head, jnp.zeros(n_stages)])


class TargetOrbit(eqx.Module):
    """Circular target orbit (paper Eq. 21, 27).

    Arguments:
        altitude: equatorial altitude h_f [m].
        inclination: [rad].
    """

    altitude: Array = eqx.field(converter=_as_float_array)
    inclination: Array = eqx.field(converter=_as_float_array)

    def radius(self, earth: Earth) -> Array:
        """Orbit radius R_E + h_f [m]."""
        return earth.radius + self.altitude

    def speed(self, earth: Earth) -> Array:
        """Circular speed sqrt(mu / (R_E + h_f)) [m/s]."""
        return jnp.sqrt(earth.mu / self.radius(earth))


_EARTH_FIELDS = ("mu", "radius", "j2", "omega", "g0")
_VEHICLE_FIELDS = ("thrust_vac", "isp", "mp_ref", "ms0", "r", "mc_ref")
_AERO_FIELDS = ("mach", "ca", "sref")


class VehicleData(eqx.Module):
    """Everything a scenario file holds: the Earth, the vehicle, the launch site, the target and the phases.

    Arguments:
        earth: constants of the central body.
        vehicle: stages, payload reference and aerodynamics.
        launch_site: the launch point.
        target: the target orbit.
        phases: the phase table, in flight order.
        stage_names: one name per stage.
        stage_burn_times: fixed burn time [s] of a stage where the file gives one, else None.
        name: scenario name.
        path: the file it was read from.
    """

    earth: Earth
    vehicle: Vehicle
    launch_site: LaunchSite
    target: TargetOrbit
    phases: tuple[Phase, ...] = eqx.field(static=True)
    stage_names: tuple[str, ...] = eqx.field(static=True)
    stage_burn_times: tuple[float | None, ...] = eqx.field(static=True)
    name: str = eqx.field(static=True, default="")
    path: str = eqx.field(static=True, default="")

    def phase(self, name: str) -> Phase:
        """The phase called `name`.

        Raises:
            ValueError: if there is no such phase.
        """
        for phase in self.phases:
            if phase.name == name:
                return phase
        raise ValueError(f"phase {name!r} not found; expected one of {[p.name for p in self.phases]}")

    def dynamics(self, phase: Phase | str) -> AscentDynamics:
        """Ascent dynamics of one phase (its burning/attached masks and aerodynamics switch).

        Arguments:
            phase: a Phase of this data or its name.

        Returns:
            AscentDynamics; all phases give the same pytree structure.
        """
        if isinstance(phase, str):
            phase = self.phase(phase)
        n = self.vehicle.n_stages
        return AscentDynamics(
            earth=self.earth,
            vehicle=self.vehicle,
            attached=phase.attached_mask(n),
            burning=phase.burning_mask(n),
            aero_on=1.0 if phase.aero else 0.0,
        )

    def with_values(self, **changes: ArrayLike) -> VehicleData:
        """Copy with some array values replaced, for sweeps (works under jit/vmap: no recompilation).

        Keys are field names of Earth (mu, radius, j2, omega, g0), Vehicle (thrust_vac, isp, mp_ref, ms0,
        r, mc_ref) or AxialAerodynamics (mach, ca, sref); e.g. `data.with_values(ms0=..., r=...)`. For any
        other leaf use `eqx.tree_at` directly.

        Arguments:
            **changes: new values, each with the shape of the value it replaces.

        Returns:
            a new VehicleData.

        Raises:
            ValueError: for an unknown name or a changed shape.
        """
        data = self
        for key, value in changes.items():
            if key in _EARTH_FIELDS:
                where = lambda d, key=key: getattr(d.earth, key)
            elif key in _VEHICLE_FIELDS:
                where = lambda d, key=key: getattr(d.vehicle, key)
            elif key in _AERO_FIELDS:
                where = lambda d, key=key: getattr(d.vehicle.aero, key)
            else:
                raise ValueError(
                    f"with_values: unknown name {key!r}; expected one of "
                    f"{_EARTH_FIELDS + _VEHICLE_FIELDS + _AERO_FIELDS}"
                )
            value = jnp.asarray(value, dtype=float)
            old_shape = jnp.shape(where(data))
            if value.shape != old_shape:
                raise ValueError(f"with_values: {key} must keep its shape {old_shape}; got {value.shape}")
            data = eqx.tree_at(where, data, value)
        return data


def load_vehicle_data(path: str | Path | None = None) -> VehicleData:
    """Read and validate a scenario TOML file (default: the packaged VLM-1 data, data/vlm1.toml).

    Arguments:
        path: the TOML file; None for the packaged vlm1.toml.

    Returns:
        VehicleData with angles converted from degrees to radians.

    Raises:
        ValueError: for a missing field or a bad value (NaN, non-positive mass/thrust/Isp, negative ms0,
            r outside [0, 1), a CA table whose Mach column is not strictly increasing or whose columns
            differ in length, an inconsistent phase table); the message names the field, the value and
            what is expected.
        FileNotFoundError: if the file does not exist.
    """
    path = DEFAULT_PATH if path is None else Path(path)
    with open(path, "rb") as f:
        try:
            raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{path}: not valid TOML: {err}") from err
    _reject_nan(raw, "")

    constants = _table(raw, "constants", "")
    earth = Earth(
        mu=_number(constants, "mu", "constants", positive=True),
        radius=_number(constants, "radius", "constants", positive=True),
        j2=_number(constants, "j2", "constants"),
        omega=_number(constants, "omega", "constants"),
        g0=_number(constants, "g0", "constants", positive=True),
    )

    site = _table(raw, "launch_site", "")
    launch_site = LaunchSite(
        altitude=_number(site, "altitude", "launch_site"),
        longitude=math.radians(_number(site, "longitude_deg", "launch_site")),
        latitude=math.radians(_number(site, "latitude_deg", "launch_site", bounds=(-90.0, 90.0))),
        name=str(site.get("name", "")),
    )

    target_table = _table(raw, "target", "")
    target = TargetOrbit(
        altitude=_number(target_table, "altitude", "target", positive=True),
        inclination=math.radians(_number(target_table, "inclination_deg", "target", bounds=(0.0, 180.0))),
    )

    payload = _table(raw, "payload", "")
    mc_ref = _number(payload, "mc_ref", "payload", positive=True)

    aero_table = _table(raw, "aerodynamics", "")
    aero = AxialAerodynamics(
        mach=_mach_column(aero_table),
        ca=_number_list(aero_table, "ca", "aerodynamics"),
        sref=_number(aero_table, "sref", "aerodynamics", positive=True),
        interpolation=_interpolation(aero_table),
    )
    if len(aero.ca) != len(aero.mach):
        raise ValueError(
            f"aerodynamics.ca: has {len(aero.ca)} entries but aerodynamics.mach has {len(aero.mach)}; "
            "expected one CA value per Mach number"
        )

    stages = raw.get("stages")
    if not isinstance(stages, list) or not stages:
        raise ValueError(f"stages: missing or empty (got {stages!r}); expected one [[stages]] table each")
    columns = {key: [] for key in ("thrust_vac", "isp", "mp_ref", "ms0", "r")}
    names, burn_times = [], []
    for k, stage in enumerate(stages, start=1):
        where = f"stages[{k}]"
        if not isinstance(stage, dict):
            raise ValueError(f"{where}: expected a table, got {stage!r}")
        columns["thrust_vac"].append(_number(stage, "thrust_vac", where, positive=True))
        columns["isp"].append(_number(stage, "isp", where, positive=True))
        columns["mp_ref"].append(_number(stage, "mp_ref", where, positive=True))
        columns["ms0"].append(_structural_constant(stage, k, where))
        r = _number(stage, "r", where)
        if not 0.0 <= r < 1.0:
            raise ValueError(f"{where}.r: got {r}; expected a structural ratio in [0, 1)")
        columns["r"].append(r)
        names.append(str(stage.get("name", f"stage {k}")))
        burn_times.append(_number(stage, "burn_time", where, positive=True) if "burn_time" in stage else None)

    vehicle = Vehicle(**{key: np.array(value) for key, value in columns.items()}, mc_ref=mc_ref, aero=aero)

    phase_tables = raw.get("phases")
    if not isinstance(phase_tables, list) or not phase_tables:
        raise ValueError(f"phases: missing or empty (got {phase_tables!r}); expected [[phases]] tables")
    phases = tuple(_phase(table, i, len(stages)) for i, table in enumerate(phase_tables, start=1))

    return VehicleData(
        earth=earth,
        vehicle=vehicle,
        launch_site=launch_site,
        target=target,
        phases=phases,
        stage_names=tuple(names),
        stage_burn_times=tuple(burn_times),
        name=str(raw.get("name", "")),
        path=str(path),
    )


def _reject_nan(value: Any, where: str) -> None:
    # TOML has a `nan` literal; one NaN would silently poison every trajectory, so refuse it anywhere.
    if isinstance(value, float) and math.isnan(value):
        raise ValueError(f"{where or 'file'}: got nan; expected a finite number")
    if isinstance(value, dict):
        for key, item in value.items():
            _reject_nan(item, f"{where}.{key}" if where else key)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _reject_nan(item, f"{where}[{i + 1}]" if isinstance(item, dict) else f"{where}[{i}]")


def _table(raw: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    name = f"{where}.{key}" if where else key
    if key not in raw:
        raise ValueError(f"{name}: missing; expected a [{name}] table")
    if not isinstance(raw[key], dict):
        raise ValueError(f"{name}: got {raw[key]!r}; expected a table")
    return raw[key]


def _number(
    table: Mapping[str, Any],
    key: str,
    where: str,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    bounds: tuple[float, float] | None = None,
) -> float:
    name = f"{where}.{key}"
    if key not in table:
        raise ValueError(f"{name}: missing; expected a number")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: got {value!r}; expected a number")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: got {value}; expected a finite number")
    if positive and value <= 0.0:
        raise ValueError(f"{name}: got {value}; expected a positive number")
    if nonnegative and value < 0.0:
        raise ValueError(f"{name}: got {value}; expected a number >= 0")
    if bounds is not None and not bounds[0] <= value <= bounds[1]:
        raise ValueError(f"{name}: got {value}; expected a number in [{bounds[0]}, {bounds[1]}]")
    return value


def _number_list(table: Mapping[str, Any], key: str, where: str) -> np.ndarray:
    name = f"{where}.{key}"
    if key not in table:
        raise ValueError(f"{name}: missing; expected a list of numbers")
    values = table[key]
    if not isinstance(values, list) or not values:
        raise ValueError(f"{name}: got {values!r}; expected a non-empty list of numbers")
    for i, value in enumerate(values):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"{name}[{i}]: got {value!r}; expected a finite number")
    return np.array(values, dtype=float)


def _interpolation(table: Mapping[str, Any]) -> str:
    value = table.get("interpolation", INTERPOLATIONS[0])
    if value not in INTERPOLATIONS:
        raise ValueError(
            f"aerodynamics.interpolation: got {value!r}; expected one of {list(INTERPOLATIONS)} "
            f"(default {INTERPOLATIONS[0]!r}, C1)"
        )
    return value


def _mach_column(table: Mapping[str, Any]) -> np.ndarray:
    mach = _number_list(table, "mach", "aerodynamics")
    steps = np.diff(mach)
    if np.any(steps <= 0.0):
        i = int(np.argmax(steps <= 0.0))
        raise ValueError(
            f"aerodynamics.mach: not strictly increasing (mach[{i}] = {mach[i]}, mach[{i + 1}] = "
            f"{mach[i + 1]}); expected strictly increasing Mach numbers for the interpolation"
        )
    if mach[0] < 0.0:
        raise ValueError(f"aerodynamics.mach[0]: got {mach[0]}; expected Mach numbers >= 0")
    return mach


def _structural_constant(stage: Mapping[str, Any], k: int, where: str) -> float:
    # A stage that is not resized may give its whole structural mass as ms<k> (VLM-1's calibrated ms3);
    # it means the same as ms0 with r = 0.
    alias = f"ms{k}"
    if "ms0" in stage and alias in stage:
        raise ValueError(f"{where}: both ms0 and {alias} given; expected one structural-mass constant")
    key = alias if alias in stage else "ms0"
    if key not in stage:
        raise ValueError(f"{where}.ms0: missing; expected the structural mass independent of propellant [kg]")
    return _number(stage, key, where, nonnegative=True)


def _angle_value(table: Mapping[str, Any], key: str, where: str, required: bool) -> float | str | None:
    name = f"{where}.{key}"
    if key not in table:
        if required:
            raise ValueError(f"{name}: missing; expected degrees, a parameter name or {CONTINUITY!r}")
        return None
    value = table[key]
    if isinstance(value, str) and value:
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: got {value!r}; expected degrees, a parameter name or {CONTINUITY!r}")
    return math.radians(value)


def _time_value(table: Mapping[str, Any], key: str, where: str) -> float | None:
    name = f"{where}.{key}"
    if key not in table:
        return None
    value = table[key]
    if value == FREE:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: got {value!r}; expected a time in seconds or {FREE!r}")
    return float(value)


def _phase(table: Any, i: int, n_stages: int) -> Phase:
    where = f"phases[{i}]"
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {table!r}")
    if "name" not in table:
        raise ValueError(f"{where}.name: missing; expected the phase name")
    name = str(table["name"])
    burning = table.get("burning")
    if isinstance(burning, bool) or not isinstance(burning, int) or not 0 <= burning <= n_stages:
        raise ValueError(f"{where}.burning: got {burning!r}; expected a stage 1..{n_stages} or 0 (coast)")
    attached = table.get("attached")
    if (
        not isinstance(attached, list)
        or not attached
        or any(isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= n_stages for k in attached)
    ):
        raise ValueError(f"{where}.attached: got {attached!r}; expected a non-empty list of stage numbers")
    if burning and burning not in attached:
        raise ValueError(f"{where}.burning: stage {burning} not in attached = {attached}; expected it there")
    aero = table.get("aero")
    if not isinstance(aero, bool):
        raise ValueError(f"{where}.aero: got {aero!r}; expected true or false")

    pitch_law = table.get("pitch_law")
    if pitch_law not in PITCH_LAWS:
        raise ValueError(f"{where}.pitch_law: got {pitch_law!r}; expected one of {PITCH_LAWS}")
    yaw_law = table.get("yaw_law")
    if yaw_law not in YAW_LAWS:
        raise ValueError(f"{where}.yaw_law: got {yaw_law!r}; expected one of {YAW_LAWS}")

    t_start = _time_value(table, "t_start", where)
    t_end = _time_value(table, "t_end", where)
    duration = _time_value(table, "duration", where)
    if duration is not None and duration <= 0.0:
        raise ValueError(f"{where}.duration: got {duration}; expected a positive time in seconds")
    if t_start is not None and t_end is not None and t_end <= t_start:
        raise ValueError(f"{where}.t_end: got {t_end} <= t_start = {t_start}; expected t_end > t_start")

    return Phase(
        name=name,
        burning=burning,
        attached=tuple(sorted(attached)),
        aero=aero,
        pitch_law=pitch_law,
        pitch_start=_angle_value(table, "pitch_start", where, required=pitch_law != "gravity_turn"),
        pitch_end=_angle_value(table, "pitch_end", where, required=pitch_law == "linear"),
        yaw_law=yaw_law,
        yaw_start=_angle_value(table, "yaw_start", where, required=True),
        yaw_end=_angle_value(table, "yaw_end", where, required=yaw_law == "linear"),
        t_start=t_start,
        t_end=t_end,
        duration=duration,
    )
