"""U.S. Standard Atmosphere, 1976 (NOAA, NASA, USAF; NOAA-S/T 76-1562, Washington D.C., 1976) in JAX.

Below 86 km (geometric) the standard's own closed-form layer formulas are evaluated exactly; from 86 to
1000 km a table of the standard's high-altitude model is interpolated. The table is package data
(`data/us1976_upper.csv`, read once with numpy when this module is imported); the script that generates
it, `tools/us1976_upper.py` in the repository, needs scipy and is not part of the package. Everything is
pure JAX in SI units and is safe under `jit`, `vmap` and `grad`.
"""

from __future__ import annotations

import math
from importlib import resources

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

# Adopted constants of the standard.
G0 = 9.80665  # m/s^2
R0 = 6356766.0  # m, effective earth radius used for geopotential altitude (eq. 18)
R_STAR = 8314.32  # J/(kmol K)
M0 = 28.9644  # kg/kmol, sea-level mean molecular weight
GAMMA = 1.4  # ratio of specific heats (eq. 50)

#: Geopotential bases [m'] and molecular-scale temperature gradients [K/m'] of the seven layers (Table 4).
_LAYER_BASE = (0.0, 11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0)
_LAYER_GRADIENT = (-6.5e-3, 0.0, 1.0e-3, 2.8e-3, 0.0, -2.8e-3, -2.0e-3)
_T_SEA_LEVEL = 288.15  # K
_P_SEA_LEVEL = 101325.0  # Pa

#: Geometric altitudes [m] where the lower formulas end, where the high-altitude table ends, and below
#: which the first layer is held (the standard tabulates from -5 km).
Z_86KM = 86000.0
Z_1000KM = 1000000.0
Z_MINUS_5KM = -5000.0

#: M/M0 from 80 to 86 km in 0.5 km steps of geometric altitude (Table 8); 1 below 80 km.
_MOLAR_RATIO_Z = tuple(80000.0 + 500.0 * k for k in range(13))
_MOLAR_RATIO = (
    1.000000,
    0.999996,
    0.999989,
    0.999971,
    0.999941,
    0.999909,
    0.999870,
    0.999829,
    0.999786,
    0.999741,
    0.999694,
    0.999641,
    0.999579,
)

_HYDROSTATIC = G0 * M0 / R_STAR  # K/m', the constant g0 M0 / R* of eqs. 33a and 33b


def _layer_bases():
    """Base temperatures [K] and pressures [Pa] of the seven layers and the values at 86 km.

    The base pressures follow from P0 = 101325 Pa by applying eqs. 33a/33b layer by layer, so that
    the pressure is continuous; they agree with the base pressures the standard prints (7 digits).
    """
    h_top = R0 * Z_86KM / (R0 + Z_86KM)  # 84852.05 m'
    edges = (*_LAYER_BASE, h_top)
    temps, pressures = [_T_SEA_LEVEL], [_P_SEA_LEVEL]
    for k, lapse in enumerate(_LAYER_GRADIENT):
        dh = edges[k + 1] - edges[k]
        t_next = temps[k] + lapse * dh
        if lapse == 0.0:
            p_next = pressures[k] * math.exp(-_HYDROSTATIC * dh / temps[k])
        else:
            p_next = pressures[k] * (temps[k] / t_next) ** (_HYDROSTATIC / lapse)
        temps.append(t_next)
        pressures.append(p_next)
    return tuple(temps), tuple(pressures)


_BASE_TEMPERATURE, _BASE_PRESSURE = _layer_bases()


class Atmosphere(eqx.Module):
    """State of the atmosphere at one or more altitudes (all fields have the shape of the altitude).

    Attributes:
        temperature: kinetic temperature T [K].
        pressure: pressure P [Pa].
        density: mass density rho [kg/m^3].
        speed_of_sound: sqrt(gamma R* T_M / M0) [m/s], with T_M the molecular-scale temperature.
    """

    temperature: Array
    pressure: Array
    density: Array
    speed_of_sound: Array


def geopotential_altitude(z: ArrayLike) -> Array:
    """Geopotential altitude H = r0 Z / (r0 + Z) [m'] of the geometric altitude Z [m] (standard eq. 18)."""
    z = jnp.asarray(z, dtype=float)
    return R0 * z / (R0 + z)


def table_index(table: Array, x: Array) -> Array:
    """`jnp.searchsorted(table, x, side="right")` for a short table, by comparing x with every entry.

    The same indices as JAX's default search, a loop of bisection steps: a loop in every evaluation of
    the dynamics costs more to compile than a few comparisons cost to run. (Also the CA(Mach) search of
    `aero.monotone_cubic`.)
    """
    return jnp.searchsorted(table, x, side="right", method="compare_all")


def _interp(x: Array, xp: Array, fp: Array) -> Array:
    """`jnp.interp(x, xp, fp)` (constant beyond the ends) for a short table, searched by `table_index`."""
    i = jnp.clip(table_index(xp, x), 1, xp.shape[0] - 1)
    f = fp[i - 1] + (x - xp[i - 1]) / (xp[i] - xp[i - 1]) * (fp[i] - fp[i - 1])
    return jnp.where(x < xp[0], fp[0], jnp.where(x > xp[-1], fp[-1], f))


def _lower(z: Array) -> tuple[Array, Array, Array]:
    """Kinetic temperature, log-pressure and molecular-scale temperature for -5 km <= z <= 86 km."""
    h = geopotential_altitude(z)
    base = jnp.asarray(_LAYER_BASE)
    layer = table_index(base[1:], h)
    lapse = jnp.asarray(_LAYER_GRADIENT)[layer]
    t_base = jnp.asarray(_BASE_TEMPERATURE[:-1])[layer]
    dh = h - base[layer]
    t_m = t_base + lapse * dh  # eq. 23
    isothermal = lapse == 0.0
    # The unselected branch of each where is kept finite so that its (zero-weighted) gradient is too.
    safe_lapse = jnp.where(isothermal, 1.0, lapse)
    safe_ratio = jnp.where(isothermal, 1.0, t_m / t_base)
    log_p = jnp.log(jnp.asarray(_BASE_PRESSURE[:-1]))[layer] + jnp.where(
        isothermal,
        -_HYDROSTATIC * dh / t_base,  # eq. 33b
        -(_HYDROSTATIC / safe_lapse) * jnp.log(safe_ratio),  # eq. 33a
    )
    ratio = _interp(z, jnp.asarray(_MOLAR_RATIO_Z), jnp.asarray(_MOLAR_RATIO))
    return t_m * ratio, log_p, t_m


def _upper(z: Array) -> tuple[Array, Array, Array]:
    """Kinetic temperature, log-pressure and log-density for z >= 86 km from the high-altitude table."""
    z_km = jnp.asarray(_UPPER_Z_KM)
    columns = jnp.asarray(_UPPER_COLUMNS)  # (rows, 3): T, log P, log rho
    inside = jnp.where(z <= Z_1000KM, z, Z_1000KM) / 1000.0
    # One search serves all three columns: linear in T, log-linear in P and rho.
    upper = jnp.clip(_upper_search(z_km, inside), 1, z_km.size - 1)
    weight = ((inside - z_km[upper - 1]) / (z_km[upper] - z_km[upper - 1]))[..., None]
    values = columns[upper - 1] + weight * (columns[upper] - columns[upper - 1])
    # Above 1000 km: isothermal, fixed composition, so P and rho share the last interval's scale height.
    slope = (columns[-1, 2] - columns[-2, 2]) / (z_km[-1] - z_km[-2])
    beyond = slope * jnp.where(z > Z_1000KM, z - Z_1000KM, 0.0) / 1000.0
    return values[..., 0], values[..., 1] + beyond, values[..., 2] + beyond


def _uniform_runs(z_km: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first altitude, spacing, first row) of each run of equally spaced rows of the table."""
    step = np.diff(z_km)
    first = np.concatenate([[0], np.flatnonzero(~np.isclose(step[1:], step[:-1], rtol=1e-9)) + 1])
    return z_km[first], step[first], first


def _upper_search(z_km: Array, x: Array) -> Array:
    """`jnp.searchsorted(z_km, x, side="right")` for the high-altitude table, without a loop.

    The table is equally spaced in a few runs (`_uniform_runs`): the run is found by comparison with their
    first altitudes, the row below x by arithmetic within the run, and one comparison with each
    neighbouring row corrects the round-off of that division, so the indices are those of the search.
    """
    starts, steps, first = (jnp.asarray(a) for a in _UPPER_RUNS)
    run = jnp.clip(table_index(starts, x) - 1, 0, starts.shape[0] - 1)
    below = first[run] + jnp.floor((x - starts[run]) / steps[run]).astype(first.dtype)
    below = jnp.clip(below, 0, z_km.shape[0] - 2)
    below = below - (z_km[below] > x).astype(below.dtype) + (z_km[below + 1] <= x).astype(below.dtype)
    return jnp.where(x < z_km[0], 0, below + 1)


def us1976(h: ArrayLike) -> Atmosphere:
    """U.S. Standard Atmosphere, 1976 (NOAA/NASA/USAF 1976) at geometric altitude h.

    From -5 to 86 km the standard's layer formulas are used exactly (eqs. 18, 23, 33a, 33b): the
    molecular-scale temperature T_M is linear in geopotential altitude in seven layers, pressure follows
    from hydrostatics with M0 = 28.9644 kg/kmol, R* = 8314.32 J/(kmol K), g0 = 9.80665 m/s^2, and the
    density is rho = P M0 / (R* T_M) (eq. 42). The kinetic temperature is T = T_M (M / M0), where M / M0
    is the standard's Table 8 ratio, 1 below 80 km and linearly interpolated in its 0.5 km tabulation
    from 80 to 86 km (0.999579 at 86 km); pressure and density are unaffected by it since they depend on
    M / T only through T_M.

    From 86 to 1000 km, T, P and rho come from the standard's high-altitude model (kinetic temperature
    segments and species diffusion of N2, O, O2, Ar, He, H), integrated by `tools/us1976_upper.py` onto
    a table every 0.25 km to 130 km, 0.5 km to 200 km, 2.5 km to 300 km and 5 km to 1000 km (the
    packaged `data/us1976_upper.csv`), and interpolated here
    linearly in T and in log P, log rho. The table's 86 km row is the lower formulas' value at 86 km, so
    the model is continuous there. At the standard's tabulated altitudes it reproduces the published
    values to their printed digits (P within 0.01 %, rho within 0.03 %, T within 0.01 K); between table
    rows the interpolation adds at most 0.05 K and 0.02 %.

    The standard defines the speed of sound only up to 86 km (eq. 50); above, the same formula
    sqrt(gamma R* T_M / M0) is applied with T_M = P M0 / (R* rho), which is sqrt(gamma P / rho).

    Outside [-5 km, 1000 km]: below -5 km the -5 km state is held (the standard's tables start there);
    above 1000 km the temperature is held and P and rho decay exponentially with the scale height of the
    table's last interval, so every output is finite for finite h.

    Arguments:
        h: geometric altitude [m], scalar or array of any shape.

    Returns:
        `Atmosphere` whose fields have the shape of h.
    """
    z = jnp.asarray(h, dtype=float)
    below = z < Z_86KM
    # Each branch sees an altitude clamped into its own range, so neither can produce inf or NaN.
    z_low = jnp.where(below, jnp.where(z > Z_MINUS_5KM, z, Z_MINUS_5KM), Z_86KM)
    z_high = jnp.where(below, Z_86KM, z)
    t_low, log_p_low, t_m_low = _lower(z_low)
    t_high, log_p_high, log_rho_high = _upper(z_high)
    log_rho_low = log_p_low + jnp.log(M0 / R_STAR) - jnp.log(t_m_low)
    temperature = jnp.where(below, t_low, t_high)
    log_p = jnp.where(below, log_p_low, log_p_high)
    log_rho = jnp.where(below, log_rho_low, log_rho_high)
    # sqrt(gamma R* T_M / M0) = sqrt(gamma P / rho), computed in logs so that it stays finite when P and
    # rho underflow far above 1000 km.
    speed_of_sound = jnp.sqrt(GAMMA) * jnp.exp(0.5 * (log_p - log_rho))
    return Atmosphere(
        temperature=temperature,
        pressure=jnp.exp(log_p),
        density=jnp.exp(log_rho),
        speed_of_sound=speed_of_sound,
    )


# The high-altitude table is package data (data/us1976_upper.csv, written by tools/us1976_upper.py; that
# script's docstring gives the equations and the choices made). Its 86 km row agrees with the lower
# formulas to 2e-5 and is replaced by them so that the model is continuous at 86 km.
UPPER_TABLE_FILE = "us1976_upper.csv"
UPPER_TABLE_COLUMNS = ("z_km", "temperature_K", "pressure_Pa", "density_kg_m3")


def load_upper_table() -> np.ndarray:
    """The packaged high-altitude table as stored, rows (Z [km], T [K], P [Pa], rho [kg/m^3]).

    Returns:
        float64 array of shape (rows, 4), parsed from the CSV's decimal text with numpy (no JAX).

    Raises:
        ValueError: if the file's header row is not `UPPER_TABLE_COLUMNS`.
    """
    text = resources.files(__package__).joinpath("data", UPPER_TABLE_FILE).read_text(encoding="ascii")
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    header = tuple(lines[0].split(","))
    if header != UPPER_TABLE_COLUMNS:
        raise ValueError(
            f"data/{UPPER_TABLE_FILE}: header {header} is not {UPPER_TABLE_COLUMNS}; regenerate the file "
            "with `python tools/us1976_upper.py`"
        )
    return np.loadtxt(lines[1:], delimiter=",", dtype=np.float64, ndmin=2)


def _upper_arrays():
    """Altitudes [km] and columns (T, log P, log rho), with the 86 km row from the lower formulas."""
    rows = load_upper_table()
    t_m_86 = _BASE_TEMPERATURE[-1]
    p_86 = _BASE_PRESSURE[-1]
    rows[0, 1:] = (t_m_86 * _MOLAR_RATIO[-1], p_86, p_86 * M0 / (R_STAR * t_m_86))
    return rows[:, 0], np.stack([rows[:, 1], np.log(rows[:, 2]), np.log(rows[:, 3])], axis=1)


_UPPER_Z_KM, _UPPER_COLUMNS = _upper_arrays()
_UPPER_RUNS = _uniform_runs(_UPPER_Z_KM)
