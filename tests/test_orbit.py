"""Tests of orbit_of against Keplerian elements computed independently in inertial Cartesian coordinates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax.physics import Earth, orbit_of

EARTH = Earth.wgs84()
MU = float(EARTH.mu)
RE = float(EARTH.radius)


def _cartesian(x):
    R, lon, lat, v_r, v_l, v_lat = np.asarray(x[:6], dtype=float)
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    east = np.array([-np.sin(lon), np.cos(lon), 0.0])
    north = np.cross(up, east)
    return R * up, v_r * up + v_l * east + v_lat * north


def _kepler(r, v):
    """Textbook elements (Vallado, Alg. 9): h = r x v, e = ((v^2 - mu/r) r - (r.v) v)/mu, vis-viva."""
    h = np.cross(r, v)
    rn, vn = np.linalg.norm(r), np.linalg.norm(v)
    e = ((vn**2 - MU / rn) * r - (r @ v) * v) / MU
    return {
        "inclination": np.arccos(h[2] / np.linalg.norm(h)),
        "eccentricity": np.linalg.norm(e),
        "semi_major_axis": 1.0 / (2.0 / rn - vn**2 / MU),
        "speed": vn,
        "flight_path_angle": np.arcsin((r @ v) / (rn * vn)),
    }


def test_matches_cartesian_kepler_elements():
    # Same quantities by two routes in float64; arccos near i = 0 or pi loses digits, so the states avoid
    # |cos i| > 0.999 and elements are compared at 1e-9 (a few hundred ulps of the worse route).
    rng = np.random.default_rng(5)
    for _ in range(200):
        x = np.array(
            [
                RE + rng.uniform(100e3, 2000e3),
                rng.uniform(-np.pi, np.pi),
                rng.uniform(-1.2, 1.2),
                rng.uniform(-800, 800),
                rng.uniform(-9000, 9000),
                rng.uniform(-9000, 9000),
            ]
        )
        ref = _kepler(*_cartesian(x))
        if abs(np.cos(ref["inclination"])) > 0.999:
            continue
        orbit = orbit_of(EARTH, x)
        for key, value in ref.items():
            np.testing.assert_allclose(getattr(orbit, key), value, rtol=1e-9, atol=1e-12, err_msg=key)
        assert float(orbit.altitude) == x[0] - RE
        assert float(orbit.radial_velocity) == x[3]


def test_circular_equatorial_orbit():
    # R_E + 300 km at the circular speed, eastward on the equator: e, i and the flight-path angle vanish
    # and a = R, all to roundoff (the eccentricity vector's components cancel to ~1e-16).
    R = RE + 300e3
    x = jnp.array([R, 1.0, 0.0, 0.0, np.sqrt(MU / R), 0.0])
    orbit = orbit_of(EARTH, x)
    assert float(orbit.altitude) == pytest.approx(300e3, abs=1e-9)
    assert float(orbit.speed) == pytest.approx(7725.8, abs=0.05)
    assert float(orbit.eccentricity) < 1e-14
    assert float(orbit.inclination) == 0.0
    assert float(orbit.flight_path_angle) == 0.0
    assert float(orbit.semi_major_axis) == pytest.approx(R, rel=1e-14)
    # Westward: retrograde, i = pi.
    assert float(orbit_of(EARTH, x.at[4].multiply(-1.0)).inclination) == pytest.approx(np.pi, rel=1e-15)


def test_target_inclination_from_the_launch_latitude():
    # The VLM-1 target: i = 3 deg crossed at the launch latitude -2.3 deg; the heading follows from
    # cos i = cos(azimuth) cos(lat) (paper Eq. 27). The arctan2 form must agree with the arccos form,
    # which is well conditioned at 3 deg (relative error ~eps / sin^2 i ~ 1e-13), to 1e-11.
    lat = np.radians(-2.3)
    inclination = np.radians(3.0)
    azimuth = np.arccos(np.cos(inclination) / np.cos(lat))
    speed = 7725.8
    for sign in (1.0, -1.0):  # northward and southward crossing
        x = jnp.array([RE + 300e3, 0.0, lat, 0.0, speed * np.cos(azimuth), sign * speed * np.sin(azimuth)])
        orbit = orbit_of(EARTH, x)
        cos_form = np.arccos(x[4] * np.cos(lat) / np.hypot(x[4], x[5]))
        np.testing.assert_allclose(orbit.inclination, inclination, rtol=1e-11)
        np.testing.assert_allclose(orbit.inclination, cos_form, rtol=1e-11)


def test_small_inclination_is_accurate():
    # Near i = 0 the arccos form is limited to ~sqrt(eps) ~ 1e-8 rad; the arctan2 form keeps full relative
    # precision. At i = 1e-7 rad the expected value is exact to 1e-9 relative.
    R = RE + 300e3
    v = np.sqrt(MU / R)
    i = 1e-7
    x = jnp.array([R, 0.0, 0.0, 0.0, v * np.cos(i), v * np.sin(i)])
    np.testing.assert_allclose(orbit_of(EARTH, x).inclination, i, rtol=1e-9)


def test_gradients_are_finite_at_the_circular_target():
    # The final-orbit constraints are differentiated exactly at e = 0 and possibly at i = 0, where the norms
    # inside eccentricity and inclination are not differentiable; the safe norm returns finite (zero)
    # subgradients there instead of NaN.
    R = RE + 300e3
    x = jnp.array([R, 0.0, 0.0, 0.0, np.sqrt(MU / R), 0.0])
    for key in ("eccentricity", "inclination", "semi_major_axis", "flight_path_angle", "speed"):
        grad = jax.grad(lambda x, key=key: getattr(orbit_of(EARTH, x), key))(x)
        assert np.all(np.isfinite(grad)), key
    # And away from the singular points the gradient is the finite-difference one (central differences
    # with a 1e-3 m/s step: truncation ~1e-12 relative, roundoff ~1e-10), compared at 1e-6.
    x = jnp.array([R, 0.0, 0.1, 20.0, 7000.0, 3000.0])
    for key in ("eccentricity", "inclination", "semi_major_axis"):
        f = lambda x, key=key: getattr(orbit_of(EARTH, x), key)
        grad = jax.grad(f)(x)
        for j, h in [(0, 1.0), (2, 1e-7), (3, 1e-3), (4, 1e-3), (5, 1e-3)]:
            fd = (f(x.at[j].add(h)) - f(x.at[j].add(-h))) / (2 * h)
            np.testing.assert_allclose(grad[j], fd, rtol=1e-6, atol=1e-14, err_msg=f"{key}, x[{j}]")


def test_vmap():
    states = jnp.array(
        [[RE + 300e3, 0.0, 0.1, 20.0, 7000.0, 3000.0], [RE + 500e3, 1.0, -0.3, -50.0, 7500.0, -800.0]]
    )
    batched = jax.vmap(lambda x: orbit_of(EARTH, x))(states)
    for k in range(2):
        single = orbit_of(EARTH, states[k])
        np.testing.assert_allclose(batched.eccentricity[k], single.eccentricity, rtol=1e-14)
        np.testing.assert_allclose(batched.inclination[k], single.inclination, rtol=1e-14)
