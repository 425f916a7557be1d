"""Air-relative velocity, attitude axis and the axial aerodynamic force (paper Eqs. 8, 12, 13)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .atmosphere import table_index
from .earth import Earth


def _as_float_array(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=float)


def safe_norm(v: ArrayLike) -> Array:
    """Euclidean norm whose value and gradient are finite at the zero vector.

    The optimizer differentiates the dynamics on the launch pad, where the air velocity is exactly zero;
    the plain norm has a 0/0 gradient there. The double `where` keeps the value exact everywhere and
    gives the zero subgradient at the origin.

    Arguments:
        v: (..., n) vectors; the norm is taken over the last axis.

    Returns:
        (...,) norms.
    """
    squared = jnp.sum(jnp.square(v), axis=-1)
    positive = squared > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def air_velocity(earth: Earth, x: ArrayLike) -> Array:
    """Velocity relative to the atmosphere that co-rotates with the Earth (no wind), paper Eq. 13.

    Arguments:
        earth: the central body (its rotation rate).
        x: state whose first six entries are (R, l, lat, V_R, V_l, V_lat) in SI units.

    Returns:
        (3,) air velocity [m/s] along (up, east, north).
    """
    x = jnp.asarray(x)
    R, lat = x[0], x[2]
    return jnp.stack([x[3], x[4] - earth.omega * R * jnp.cos(lat), x[5]])


def air_speed(earth: Earth, x: ArrayLike) -> Array:
    """Magnitude of the air velocity, with a finite gradient at rest (see `safe_norm`).

    Arguments:
        earth: the central body.
        x: state whose first six entries are (R, l, lat, V_R, V_l, V_lat).

    Returns:
        scalar air speed [m/s].
    """
    return safe_norm(air_velocity(earth, x))


def air_flight_path_angle(earth: Earth, x: ArrayLike) -> Array:
    """Elevation of the air velocity above the local horizontal: the pitch of a zero-incidence gravity turn.

    At rest relative to the air the angle is undefined; there it is pi/2 (vertical), the limit of a vehicle
    that has just started a vertical climb, with zero gradient, so that neither value nor gradient is NaN.

    Arguments:
        earth: the central body.
        x: state whose first six entries are (R, l, lat, V_R, V_l, V_lat).

    Returns:
        scalar angle [rad] in [-pi/2, pi/2].
    """
    v_a = air_velocity(earth, x)
    horizontal = safe_norm(v_a[1:])
    moving = jnp.sum(jnp.square(v_a)) > 0.0
    angle = jnp.arctan2(jnp.where(moving, v_a[0], 0.0), jnp.where(moving, horizontal, 1.0))
    return jnp.where(moving, angle, 0.5 * jnp.pi)


def body_axis(pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """Unit vector of the vehicle's longitudinal axis in the local (up, east, north) frame, paper Eq. 8.

    Arguments:
        pitch: theta, elevation above the local horizontal [rad] (pi/2 = vertical).
        yaw: psi, azimuth measured from east towards north [rad].

    Returns:
        (3,) = (sin theta, cos theta cos psi, cos theta sin psi).
    """
    cos_pitch = jnp.cos(pitch)
    return jnp.stack([jnp.sin(pitch), cos_pitch * jnp.cos(yaw), cos_pitch * jnp.sin(yaw)])


def mach_number(speed: ArrayLike, speed_of_sound: ArrayLike) -> Array:
    """Mach number.

    Arguments:
        speed: air speed [m/s].
        speed_of_sound: local speed of sound [m/s].

    Returns:
        speed / speed_of_sound.
    """
    return jnp.asarray(speed) / speed_of_sound


# The CA(Mach) interpolants, default first.
INTERPOLATIONS = ("monotone-cubic", "linear")


def monotone_cubic(x: ArrayLike, xp: Array, fp: Array) -> Array:
    """Monotone piecewise-cubic Hermite interpolation, held constant beyond the ends (C1 everywhere).

    The node slopes are Fritsch and Carlson's weighted harmonic mean of the adjacent secants (zero where
    the secants change sign or one vanishes), so the interpolant passes through every table value, adds
    no overshoot between them (it is monotone wherever the data are) and has a continuous derivative.
    The end slopes are zero, which makes the constant extrapolation beyond the ends C1 as well.

    Arguments:
        x: where to evaluate.
        xp: (K,) strictly increasing nodes, K >= 2.
        fp: (K,) values at the nodes.

    Returns:
        the interpolated values, shape of `x`.
    """
    h = jnp.diff(xp)
    secant = jnp.diff(fp) / h
    w_left = 2.0 * h[1:] + h[:-1]
    w_right = h[1:] + 2.0 * h[:-1]
    same_sign = secant[:-1] * secant[1:] > 0
    left = jnp.where(same_sign, secant[:-1], 1.0)
    right = jnp.where(same_sign, secant[1:], 1.0)
    inner = jnp.where(same_sign, (w_left + w_right) / (w_left / left + w_right / right), 0.0)
    zero = jnp.zeros((1,), inner.dtype)
    slope = jnp.concatenate([zero, inner, zero])

    xc = jnp.clip(jnp.asarray(x, dtype=h.dtype), xp[0], xp[-1])
    k = jnp.clip(table_index(xp, xc) - 1, 0, xp.shape[0] - 2)
    t = (xc - xp[k]) / h[k]
    one_minus = 1.0 - t
    return (
        (1.0 + 2.0 * t) * one_minus**2 * fp[k]
        + t * one_minus**2 * h[k] * slope[k]
        + t**2 * (3.0 - 2.0 * t) * fp[k + 1]
        - t**2 * one_minus * h[k] * slope[k + 1]
    )


class AxialAerodynamics(eqx.Module):
    """Axial-force coefficient table CA(Mach) and reference area (paper Eq. 12, Fig. 2).

    Arguments:
        mach: (K,) strictly increasing Mach numbers of the table.
        ca: (K,) axial-force coefficients at those Mach numbers.
        sref: aerodynamic reference area [m^2].
        interpolation: "monotone-cubic" (default) or "linear"; both pass through the table values and hold
            them constant beyond the ends. The linear interpolant has a kink at every Mach node, so the
            constraints of a transcription are only piecewise smooth and the gradient phase of
            ESGRA stalls on multiple shooting (Q jumps between two values as an integrator stage crosses a
            node); the monotone cubic is C1 and adds no overshoot (see `monotone_cubic`).
    """

    mach: Array = eqx.field(converter=_as_float_array)
    ca: Array = eqx.field(converter=_as_float_array)
    sref: Array = eqx.field(converter=_as_float_array)
    interpolation: str = eqx.field(static=True, default="monotone-cubic")

    def __check_init__(self):
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"AxialAerodynamics(interpolation={self.interpolation!r}): use one of {list(INTERPOLATIONS)}."
            )

    def coefficient(self, mach: ArrayLike) -> Array:
        """Axial-force coefficient interpolated in the table, held constant beyond its ends.

        Arguments:
            mach: Mach number(s).

        Returns:
            CA with the shape of `mach`.
        """
        if self.interpolation == "linear":
            return jnp.interp(mach, self.mach, self.ca)
        return monotone_cubic(mach, self.mach, self.ca)

    def axial_force(self, density: ArrayLike, air_vel: ArrayLike, speed_of_sound: ArrayLike) -> Array:
        """Magnitude of the axial aerodynamic force 0.5 rho |V_A|^2 CA(Mach) Sref, paper Eq. 12.

        The force acts along -body axis (the caller applies the direction).

        Arguments:
            density: air density [kg/m^3].
            air_vel: (3,) air velocity [m/s].
            speed_of_sound: [m/s], for the Mach number.

        Returns:
            scalar force [N], >= 0 for CA >= 0.
        """
        # |V_A|^2 from the components, not from the norm, so that the dynamic pressure is exact and smooth.
        dynamic_pressure = 0.5 * density * jnp.sum(jnp.square(air_vel))
        mach = mach_number(safe_norm(air_vel), speed_of_sound)
        return dynamic_pressure * self.coefficient(mach) * self.sref
