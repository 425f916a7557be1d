"""Right-hand side of the ascent: gravity, thrust, axial drag and propellant consumption (paper Eqs. 7-14)."""

from __future__ import annotations

from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .aero import air_velocity, body_axis
from .atmosphere import us1976
from .earth import Earth, j2_gravity
from .eom import local_frame_rates
from .vehicle import Vehicle


def _as_float_array(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=float)


class AscentDynamics(eqx.Module):
    """Ascent dynamics of one flight phase; phases differ only in the array values of the masks.

    The state is x = (R, l, lat, V_R, V_l, V_lat, dmp_1, ..., dmp_S): radius [m], Earth-fixed longitude and
    geocentric latitude [rad], inertial velocity along the local (up, east, north) axes [m/s] and burnt
    propellant of each stage [kg]. The control is u = (pitch, yaw) [rad] of the body axis (paper Eq. 8).
    Thrust is the vacuum thrust of the burning stages along the body axis (the paper neglects the
    atmospheric-pressure correction of Eq. 10); the axial aerodynamic force of Eq. 12 acts along -body axis,
    with density and speed of sound of the US 1976 atmosphere at the equatorial altitude R - R_E.

    Arguments:
        earth: the central body.
        vehicle: stages, payload and aerodynamics.
        attached: (S,) 1 for stages not yet jettisoned, else 0.
        burning: (S,) 1 for the stage that burns in this phase, else 0 (all zero in a coast).
        aero_on: 1 to apply the axial aerodynamic force, 0 to neglect it (exo-atmospheric flight).
    """

    earth: Earth
    vehicle: Vehicle
    attached: Array = eqx.field(converter=_as_float_array)
    burning: Array = eqx.field(converter=_as_float_array)
    aero_on: Array = eqx.field(converter=_as_float_array)

    def __call__(self, t: ArrayLike, x: ArrayLike, u: ArrayLike, p: Mapping[str, ArrayLike]) -> Array:
        """Time derivative of the state.

        Arguments:
            t: time [s] (the dynamics are autonomous; kept for the diffrax/transcription signature).
            x: (6 + S,) state.
            u: (2,) = (pitch, yaw) [rad].
            p: static parameters: "kc" (payload factor, required) and "k1", "k2", ... (sizing, default 1).

        Returns:
            (6 + S,) state derivative.

        Raises:
            ValueError: (at trace time) if p has no "kc" or x has the wrong length.
        """
        del t
        n_stages = self.vehicle.n_stages
        x = jnp.asarray(x)
        if x.shape != (6 + n_stages,):
            raise ValueError(
                f"AscentDynamics: the state x must have shape ({6 + n_stages},) for {n_stages} stages "
                f"(R, l, lat, V_R, V_l, V_lat, dmp_1..dmp_{n_stages}); got {x.shape}"
            )
        if "kc" not in p:
            raise ValueError(
                f"AscentDynamics: the parameter dict p needs 'kc' (payload factor); got keys {sorted(p)}"
            )
        return _state_rate(self, x, u, p)

    def _state_rate(self, x: Array, u: Array, p: Mapping[str, ArrayLike]) -> Array:
        R, lat = x[0], x[2]
        pitch, yaw = u[0], u[1]
        mass, thrust, drag = self._axial_forces(x, p)
        accel = j2_gravity(self.earth, R, lat) + ((thrust - drag) / mass) * body_axis(pitch, yaw)
        return jnp.concatenate(
            [local_frame_rates(self.earth, x[:6], accel), self.vehicle.mass_flow(self.earth.g0, self.burning)]
        )

    def _atmosphere(self, x: Array):
        # The atmosphere is evaluated at a harmless altitude when aerodynamics are off, so that a coast far
        # outside the atmosphere table cannot leak a NaN into the value or the gradient through 0 * NaN.
        altitude = jnp.where(self.aero_on > 0.0, x[0] - self.earth.radius, 0.0)
        return us1976(altitude)

    def _axial_forces(self, x: Array, p: Mapping[str, ArrayLike]) -> tuple[Array, Array, Array]:
        """(mass [kg], vacuum thrust [N], axial aerodynamic force [N]) at state x (paper Eqs. 10-13, 18)."""
        mass = self.vehicle.mass(x[6:], self.vehicle.sizing_from(p), p["kc"], self.attached)
        thrust = jnp.sum(self.burning * self.vehicle.thrust_vac)
        atmosphere = self._atmosphere(x)
        drag = self.aero_on * self.vehicle.aero.axial_force(
            atmosphere.density, air_velocity(self.earth, x), atmosphere.speed_of_sound
        )
        return mass, thrust, drag

    def dynamic_pressure(self, x: ArrayLike) -> Array:
        """Dynamic pressure q = 1/2 rho |V_A|^2 [Pa] at x, the factor of the force of paper Eq. 12.

        rho is the US 1976 density at the equatorial altitude R - R_E and V_A the air-relative velocity of
        Eq. 13 (docs/model.md, Forces). Zero in a phase without aerodynamics (`aero_on` = 0), where the
        model has no atmosphere.

        Arguments:
            x: (6 + S,) state.

        Returns:
            scalar q [Pa].
        """
        return _dynamic_pressure(self, jnp.asarray(x))

    def _dynamic_pressure(self, x: Array) -> Array:
        rho = self._atmosphere(x).density
        return self.aero_on * 0.5 * rho * jnp.sum(jnp.square(air_velocity(self.earth, x)))

    def axial_load_factor(self, x: ArrayLike, p: Mapping[str, ArrayLike]) -> Array:
        """Sensed axial acceleration in units of g0: (T_vac - D) / (m g0) [-] (paper Eqs. 10-12, 18).

        Thrust and axial aerodynamic force both act along the body axis, so this is what an accelerometer
        on the axis reads (gravity is not sensed); it does not depend on the attitude.

        Arguments:
            x: (6 + S,) state.
            p: the parameter dict ("kc", and the sizing factors "k1", "k2", ...).

        Returns:
            scalar load factor [-].
        """
        return _axial_load_factor(self, jnp.asarray(x), p)

    def _axial_load_factor(self, x: Array, p: Mapping[str, ArrayLike]) -> Array:
        mass, thrust, drag = self._axial_forces(x, p)
        return (thrust - drag) / (mass * self.earth.g0)


# The state rate and the two path quantities are jitted functions of the dynamics module (whose fields are
# all arrays or static): a transcription evaluates them many times (nodes and midpoints, constraints and
# their Jacobian, trial points), and JAX then traces each once and re-uses its jaxpr and the
# transformations of it, where a plain method would be traced again at every call. The compiled program is
# about the same size (XLA inlines the calls).
_state_rate = jax.jit(AscentDynamics._state_rate)
_dynamic_pressure = jax.jit(AscentDynamics._dynamic_pressure)
_axial_load_factor = jax.jit(AscentDynamics._axial_load_factor)
