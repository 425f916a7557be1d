"""Tests of stagejax.physics.atmosphere against the U.S. Standard Atmosphere, 1976 (NOAA/NASA/USAF 1976).

Reference numbers are the standard's published values (its main table in geometric altitude, and the
base pressures of the seven layers), typed in from the publication, not produced by this implementation.
"""

import functools
import importlib.util
from importlib import resources
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax.physics import atmosphere
from stagejax.physics.atmosphere import R0, Atmosphere, us1976

GENERATOR = Path(__file__).resolve().parents[1] / "tools" / "us1976_upper.py"


@functools.cache
def _generator():
    """The table's generator, tools/us1976_upper.py (outside the package; it needs scipy)."""
    pytest.importorskip("scipy")
    spec = importlib.util.spec_from_file_location("us1976_upper", GENERATOR)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# Geometric altitude [km]: (T [K], P [Pa], rho [kg/m^3]) as printed in the standard's table.
# 0-86 km: T to 3 decimals, P and rho to 5 significant digits.
PUBLISHED_LOWER = {
    0.0: (288.150, 1.01325e5, 1.2250e0),
    1.0: (281.651, 8.9876e4, 1.1117e0),
    5.0: (255.676, 5.4048e4, 7.3643e-1),
    10.0: (223.252, 2.6500e4, 4.1351e-1),
    11.0: (216.774, 2.2700e4, 3.6480e-1),
    20.0: (216.650, 5.5293e3, 8.8910e-2),
    25.0: (221.552, 2.5492e3, 4.0084e-2),
    30.0: (226.509, 1.1970e3, 1.8410e-2),
    32.0: (228.490, 8.8906e2, 1.3555e-2),
    40.0: (250.350, 2.8714e2, 3.9957e-3),
    50.0: (270.650, 7.9779e1, 1.0269e-3),
    60.0: (247.021, 2.1958e1, 3.0968e-4),
    70.0: (219.585, 5.2209e0, 8.2829e-5),
    80.0: (198.639, None, 1.8458e-5),
}

# 86-1000 km: T to 2 decimals, P to 5 and rho to 4 significant digits.
PUBLISHED_UPPER = {
    86.0: (186.87, 3.7338e-1, 6.958e-6),
    90.0: (186.87, 1.8359e-1, 3.416e-6),
    100.0: (195.08, 3.2011e-2, 5.604e-7),
    110.0: (240.00, 7.1042e-3, 9.708e-8),
    120.0: (360.00, 2.5382e-3, 2.222e-8),
    150.0: (634.39, 4.5422e-4, 2.076e-9),
    200.0: (854.56, 8.4736e-5, 2.541e-10),
    250.0: (941.33, 2.4767e-5, 6.073e-11),
    300.0: (976.01, 8.7704e-6, 1.916e-11),
    400.0: (995.83, 1.4518e-6, 2.803e-12),
    500.0: (999.24, 3.0236e-7, 5.215e-13),
    600.0: (999.85, 8.2130e-8, 1.137e-13),
    700.0: (999.97, 3.1908e-8, 3.070e-14),
    800.0: (999.99, 1.7036e-8, 1.136e-14),
    900.0: (1000.00, 1.0873e-8, 5.759e-15),
    1000.0: (1000.00, 7.5138e-9, 3.561e-15),
}

# Geopotential base altitude [m'] and base pressure [Pa] of each layer, as printed (7 significant digits).
PUBLISHED_BASE_PRESSURE = {
    0.0: 101325.0,
    11000.0: 22632.06,
    20000.0: 5474.889,
    32000.0: 868.0187,
    47000.0: 110.9063,
    51000.0: 66.93887,
    71000.0: 3.956420,
    84852.0: 0.3733836,
}

# Speed of sound [m/s] as printed (5 significant digits); the standard defines it up to 86 km.
PUBLISHED_SPEED_OF_SOUND = {0.0: 340.29, 11.0: 295.15, 20.0: 295.07, 50.0: 329.80, 86.0: 274.10}


def _km(z_km):
    return jnp.asarray(z_km, dtype=float) * 1000.0


@pytest.mark.parametrize("z_km", sorted(PUBLISHED_LOWER))
def test_lower_atmosphere_matches_published_table(z_km):
    # Below 86 km the layer formulas are the standard itself, so the only differences are the table's
    # rounding (half a unit in the 5th digit: <= 5e-5 relative) and the arithmetic the 1976 tables were
    # made with, which differs from the defining formulas by up to ~3e-5 (e.g. 60 km: 21.9587 Pa from the
    # formulas, 21.958 printed). Hence 1e-4 relative for P and rho, and 1e-3 K (two units of the printed
    # last decimal) for the temperature, which is linear in geopotential altitude and has no such error.
    t_ref, p_ref, rho_ref = PUBLISHED_LOWER[z_km]
    atm = us1976(_km(z_km))
    assert abs(float(atm.temperature) - t_ref) < 1e-3
    if p_ref is not None:
        assert float(atm.pressure) == pytest.approx(p_ref, rel=1e-4)
    assert float(atm.density) == pytest.approx(rho_ref, rel=1e-4)


@pytest.mark.parametrize("h_base", sorted(PUBLISHED_BASE_PRESSURE))
def test_layer_base_pressures_match_published_values(h_base):
    # The base pressures are derived here from P0 by the layer formulas; the standard prints the same
    # derivation to 7 significant digits, so the agreement must be to the rounding of the 7th digit.
    z = R0 * h_base / (R0 - h_base)
    assert float(us1976(z).pressure) == pytest.approx(PUBLISHED_BASE_PRESSURE[h_base], rel=2e-7)


@pytest.mark.parametrize("z_km", sorted(PUBLISHED_UPPER))
def test_upper_atmosphere_matches_published_table(z_km):
    # Above 86 km the values come from integrating the standard's species diffusion equations
    # (tools/us1976_upper.py). The test altitudes are table rows, so no interpolation error enters here
    # (that is tested separately below). The printed P has 5 digits (rounding <= 5e-5 relative) and the 1976
    # integration itself differs from a converged one by a few 1e-5: 2e-4. The printed rho has 4 digits,
    # whose rounding alone reaches 5e-4 relative (1.0005 vs 1.000): 6e-4. Temperature is an explicit
    # formula: 0.01 K is two units of the printed last decimal.
    t_ref, p_ref, rho_ref = PUBLISHED_UPPER[z_km]
    atm = us1976(_km(z_km))
    assert abs(float(atm.temperature) - t_ref) < 0.01
    assert float(atm.pressure) == pytest.approx(p_ref, rel=2e-4)
    assert float(atm.density) == pytest.approx(rho_ref, rel=6e-4)


@pytest.mark.parametrize("z_km", sorted(PUBLISHED_SPEED_OF_SOUND))
def test_speed_of_sound_matches_published_table(z_km):
    # Five printed significant digits: half a unit is <= 1.7e-5 relative at these magnitudes.
    assert float(us1976(_km(z_km)).speed_of_sound) == pytest.approx(PUBLISHED_SPEED_OF_SOUND[z_km], rel=2e-5)


def test_continuous_at_86_km():
    # The table's 86 km row is the lower formulas' value; across 1 micrometre the fields may only change
    # by their (scale height ~6 km) slope, i.e. ~2e-10 relative.
    below = us1976(jnp.asarray(86000.0 - 1e-6))
    at = us1976(jnp.asarray(86000.0))
    above = us1976(jnp.asarray(86000.0 + 1e-6))
    for name in ("temperature", "pressure", "density", "speed_of_sound"):
        b, a, c = (float(getattr(x, name)) for x in (below, at, above))
        assert b == pytest.approx(a, rel=1e-9), name
        assert c == pytest.approx(a, rel=1e-9), name


def test_density_and_pressure_decrease_monotonically():
    z = jnp.linspace(-5000.0, 2.0e6, 40001)
    atm = us1976(z)
    assert np.all(np.diff(np.asarray(atm.density)) < 0.0)
    assert np.all(np.diff(np.asarray(atm.pressure)) < 0.0)


def test_outside_range_is_finite():
    z = jnp.asarray([-1.0e6, -5.0e4, -5000.0, 1.0e6, 1.5e6, 1.0e8, 1.0e12])
    atm = us1976(z)
    for name in ("temperature", "pressure", "density", "speed_of_sound"):
        assert np.all(np.isfinite(np.asarray(getattr(atm, name)))), name
    # Below -5 km the -5 km state is held; above 1000 km the temperature is held and rho keeps decaying.
    np.testing.assert_allclose(atm.density[:2], atm.density[2], rtol=0)
    assert float(atm.temperature[4]) == float(atm.temperature[3])
    assert 0.0 < float(atm.density[4]) < float(atm.density[3])


def test_vmap_equals_loop_and_shapes_are_kept():
    z = jnp.asarray(np.random.default_rng(0).uniform(-5000.0, 1.2e6, 64))
    batched = jax.vmap(us1976)(z)
    looped = [us1976(zi) for zi in z]
    for name in ("temperature", "pressure", "density", "speed_of_sound"):
        ref = np.array([float(getattr(a, name)) for a in looped])
        np.testing.assert_allclose(np.asarray(getattr(batched, name)), ref, rtol=1e-14, err_msg=name)
    grid = us1976(z.reshape(8, 8))
    assert isinstance(grid, Atmosphere)
    assert grid.density.shape == (8, 8)
    np.testing.assert_allclose(np.asarray(grid.density).ravel(), np.asarray(batched.density), rtol=1e-14)
    assert us1976(11000.0).pressure.shape == ()


def test_loop_free_search_and_interpolation_equal_the_defaults():
    # The layer search and the Table 8 interpolation compare with every entry instead of bisecting (no
    # loop in the compiled dynamics); they must give numpy's indices and jnp.interp's values exactly, at
    # the entries themselves, between them and beyond both ends (and NaN where the altitude is NaN).
    base = jnp.asarray(atmosphere._LAYER_BASE)[1:]
    xp, fp = jnp.asarray(atmosphere._MOLAR_RATIO_Z), jnp.asarray(atmosphere._MOLAR_RATIO)
    rng = np.random.default_rng(3)
    h = np.concatenate([np.asarray(base), np.asarray(base) - 1e-9, rng.uniform(-6000.0, 90000.0, 200)])
    z = np.concatenate([np.asarray(xp), np.asarray(xp) + 1e-7, rng.uniform(79000.0, 87000.0, 200)])
    np.testing.assert_array_equal(
        np.asarray(atmosphere.table_index(base, jnp.asarray(h))),
        np.searchsorted(np.asarray(base), h, "right"),
    )
    ours = np.asarray(atmosphere._interp(jnp.asarray(z), xp, fp))
    np.testing.assert_array_equal(ours, np.asarray(jnp.interp(jnp.asarray(z), xp, fp)))
    assert np.isnan(float(atmosphere._interp(jnp.asarray(np.nan), xp, fp)))


def test_jit_matches_eager_and_traces_once():
    traced = eqx.debug.assert_max_traces(us1976, max_traces=1)
    jitted = jax.jit(traced)
    z1 = jnp.linspace(0.0, 1.0e6, 101)
    z2 = jnp.linspace(-4000.0, 1.1e6, 101)
    for z in (z1, z2):
        np.testing.assert_allclose(np.asarray(jitted(z).density), np.asarray(us1976(z).density), rtol=1e-13)
    assert jitted(z1).density.dtype == jnp.float64


# Altitudes [m] inside layers / table intervals (where the model is smooth), for finite differences.
FD_ALTITUDES = [3000.0, 15000.0, 25000.0, 44000.0, 65000.0, 83000.0, 95125.0, 140500.0, 412500.0]


@pytest.mark.parametrize("z", FD_ALTITUDES)
def test_density_gradient_matches_central_difference(z):
    # Central difference with step 1 m: truncation error (step / scale height)^2 / 6 < 1e-8 relative,
    # rounding error ~1e-16 * scale height / step < 1e-11 relative; 1e-6 leaves ample margin. Every point
    # is more than 1 m away from a layer boundary or table row, so the difference sees one formula.
    step = 1.0
    grad = float(jax.grad(lambda h: us1976(h).density)(jnp.asarray(z)))
    fd = (float(us1976(z + step).density) - float(us1976(z - step).density)) / (2.0 * step)
    assert grad == pytest.approx(fd, rel=1e-6)


def test_gradients_are_finite_everywhere_including_boundaries():
    boundaries = [R0 * h / (R0 - h) for h in PUBLISHED_BASE_PRESSURE]  # layer bases, geometric
    special = [0.0, -5000.0, -6000.0, 80000.0, 86000.0, 91000.0, 110000.0, 120000.0, 1.0e6, 1.0e7]
    z = jnp.asarray(boundaries + special + [1000.0 * k for k in PUBLISHED_UPPER])
    for name in ("temperature", "pressure", "density", "speed_of_sound"):
        g = jax.vmap(jax.grad(lambda h, name=name: getattr(us1976(h), name)))(z)
        assert np.all(np.isfinite(np.asarray(g))), name
    # Analytically at sea level: d(rho)/dh = -rho (g0 M0 / R* + L) / T0 = -1.2250 (0.034163 - 0.0065)
    # / 288.15 = -1.1760e-4 kg/m^4 (dH/dh = 1 at h = 0); 1e-4 covers the 5 digits used.
    assert float(jax.grad(lambda h: us1976(h).density)(0.0)) == pytest.approx(-1.1760e-4, rel=1e-4)


def _packaged_csv_text():
    return resources.files("stagejax.physics").joinpath("data", atmosphere.UPPER_TABLE_FILE).read_text()


def test_packaged_table_is_parsed_exactly():
    # The CSV's decimal strings are the model's values: numpy's parser must give the same float64 bits as
    # Python's correctly rounded float() of each string, so no digit is lost or rounded differently.
    lines = [line for line in _packaged_csv_text().splitlines() if line and not line.startswith("#")]
    assert tuple(lines[0].split(",")) == atmosphere.UPPER_TABLE_COLUMNS
    by_python = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    loaded = atmosphere.load_upper_table()
    assert loaded.shape == (497, 4)
    np.testing.assert_array_equal(loaded, by_python)
    # The interpolated columns are the file's rows, except the 86 km row taken from the lower formulas.
    np.testing.assert_array_equal(atmosphere._UPPER_Z_KM, loaded[:, 0])
    np.testing.assert_array_equal(atmosphere._UPPER_COLUMNS[1:, 0], loaded[1:, 1])
    np.testing.assert_array_equal(atmosphere._UPPER_COLUMNS[1:, 1:], np.log(loaded[1:, 2:]))


def test_packaged_table_is_in_the_generators_format():
    # Formatting the parsed values as the generator does must give back the file byte for byte: the file
    # holds exactly the digits the generator prints and its header, nothing else.
    assert _generator().csv_text(atmosphere.load_upper_table()) == _packaged_csv_text()


def test_shipped_table_is_the_generators_output():
    # The packaged table must be what `python tools/us1976_upper.py` writes: the printed 10 significant
    # digits bound the difference by 5e-10; the 86 km row is replaced by the lower formulas, which agree
    # with the species model there to 2e-5.
    shipped = atmosphere.load_upper_table()
    regenerated = _generator().table(shipped[:, 0])
    np.testing.assert_allclose(regenerated, shipped, rtol=1e-9)
    first = us1976(86000.0)
    np.testing.assert_allclose(
        [float(first.temperature), float(first.pressure), float(first.density)], shipped[0, 1:], rtol=2e-5
    )


def test_interpolation_error_between_table_rows_is_small():
    # Against the generator's model itself at the midpoints of every table interval: the interpolation
    # (linear in T, log-linear in P and rho) errs by at most 0.05 K (near 110 km, where the elliptical
    # segment bends most) and 0.02 % (largest second derivative of log rho times spacing^2 / 8).
    rows = atmosphere.load_upper_table()[:, 0]
    mid = 0.5 * (rows[1:] + rows[:-1])
    exact = _generator().table(mid)
    atm = us1976(jnp.asarray(mid) * 1000.0)
    assert np.max(np.abs(np.asarray(atm.temperature) - exact[:, 1])) < 0.06
    np.testing.assert_allclose(np.asarray(atm.pressure), exact[:, 2], rtol=3e-4)
    np.testing.assert_allclose(np.asarray(atm.density), exact[:, 3], rtol=3e-4)
