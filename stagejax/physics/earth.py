"""Earth model: gravitational constants, rotation and the J2 gravity field (paper Eq. 9)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike


def _as_float_array(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=float)


class Earth(eqx.Module):
    """Constants of the central body, all array leaves so that they may be swept or differentiated.

    Arguments:
        mu: gravitational parameter [m^3/s^2].
        radius: equatorial radius R_E [m]; also the reference radius of J2 and of the equatorial altitude.
        j2: second zonal harmonic [-].
        omega: rotation rate Omega_E [rad/s].
        g0: standard gravity [m/s^2], used only to turn specific impulse into mass flow (paper Eq. 14).
    """

    mu: Array = eqx.field(converter=_as_float_array)
    radius: Array = eqx.field(converter=_as_float_array)
    j2: Array = eqx.field(converter=_as_float_array)
    omega: Array = eqx.field(converter=_as_float_array)
    g0: Array = eqx.field(converter=_as_float_array)

    @classmethod
    def wgs84(cls) -> Earth:
        """Return the constants of docs/model.md (the same values as stagejax/scenarios/data/vlm1.toml).

        Returns:
            Earth with mu and R_E from WGS-84, J2 = 1.08263e-3 (EGM / Vallado), Omega_E = 7.2921159e-5 rad/s
            (IERS) and g0 = 9.80665 m/s^2 (standard gravity).
        """
        return cls(mu=3.986004418e14, radius=6378137.0, j2=1.08263e-3, omega=7.2921159e-5, g0=9.80665)


def j2_gravity(earth: Earth, R: ArrayLike, lat: ArrayLike) -> Array:
    """Gravitational acceleration of a point mass plus J2 in the local (up, east, north) frame, paper Eq. 9.

    Arguments:
        earth: the central body.
        R: radial distance from the Earth's centre [m].
        lat: geocentric latitude [rad].

    Returns:
        (3,) acceleration [m/s^2] along (up, east, north); the east component is zero because J2 is zonal.
    """
    R = jnp.asarray(R)
    sin_lat = jnp.sin(lat)
    cos_lat = jnp.cos(lat)
    ratio2 = (earth.radius / R) ** 2
    scale = -earth.mu / R**2
    up = scale * (1.0 + 1.5 * earth.j2 * ratio2 * (1.0 - 3.0 * sin_lat**2))
    north = scale * 3.0 * earth.j2 * ratio2 * sin_lat * cos_lat
    return jnp.stack([up, jnp.zeros_like(up), north])
