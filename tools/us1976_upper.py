"""Generator of the 86-1000 km table of the U.S. Standard Atmosphere, 1976.

Source: NOAA, NASA, USAF, *U.S. Standard Atmosphere, 1976*, NOAA-S/T 76-1562 (U.S. Government Printing
Office, Washington D.C., 1976), Part 1, the high-altitude (86-1000 km) model.

Above 86 km the standard defines the atmosphere through its kinetic temperature T(Z) (four segments in
geometric altitude Z: isothermal, elliptical, linear, exponential; eqs. 25-32) and through the number
densities of N2, O, O2, Ar, He and H, which follow from the vertical diffusion equations (with f_i of
eq. 36, the vertical-flow terms of eq. 37, hydrogen by eqs. 39-40), the diffusion coefficients of
Tables 6 and 7 and the boundary values at 86 km (Table 9) and, for H, at 500 km. Pressure and density then
follow from P = n k T and rho = sum(n_i M_i) / N_A.

This script integrates those equations with scipy and writes the table that `stagejax.physics.atmosphere`
interpolates, the package data file `stagejax/physics/data/us1976_upper.csv`. It is a development tool,
not part of the installed package (the library reads the CSV and never needs scipy). From the repository
root::

    python tools/us1976_upper.py            # rewrites stagejax/physics/data/us1976_upper.csv
    python tools/us1976_upper.py --stdout   # prints the CSV instead

The printed digits (10 significant in P and rho, 7 decimals in T) are the stored values: the library
parses them as they are, so regenerating the file changes the model only if the integration changes.

Choices where the standard's text leaves room, stated so that the table can be checked:

* N2 follows the mixed-gas law with M = M0 from 86 to 100 km and M = M(N2) above 100 km.
* O and O2 diffuse through N2, Ar and He through N2 + O + O2: that background gas sets both the n of the
  molecular-diffusion coefficient D_i = a_i / n (T / 273.15)^b_i and, above 100 km, the mean molecular
  weight M of the eddy term (M(N2), resp. the N2 + O + O2 mean); below 100 km M = M0 for all, as for N2.
  For H, n is the sum of the five other species. (Using M(N2) for Ar and He as well moves P and rho at
  1000 km by 0.07 % away from the published table.)
* The eddy coefficient K is 120 m^2/s to 95 km, K7 exp(1 - 400 / (400 - (Z - 95)^2)) to 115 km and 0
  above; the vertical-flow terms of eq. 37 are used to 150 km (they are below 1e-9 km^-1 there), with
  O's second term only below 97 km.
* H is zero below 150 km; from 150 to 500 km it carries the escape flux phi = 7.2e11 m^-2 s^-1 (eq. 39)
  and above 500 km it is in diffusive equilibrium, with n(H) = 8.0e10 m^-3 at 500 km.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

# Adopted constants of the standard, SI units unless a name says km.
G0 = 9.80665  # m/s^2
R0_KM = 6356.766  # km, effective earth radius of the geopotential conversion
R_STAR = 8.31432e3  # J/(kmol K)
N_A = 6.022169e26  # 1/kmol
K_BOLTZMANN = 1.380622e-23  # J/K
M0 = 28.9644  # kg/kmol

SPECIES = ("N2", "O", "O2", "Ar", "He", "H")
MOLAR_MASS = {"N2": 28.0134, "O": 15.9994, "O2": 31.9988, "Ar": 39.948, "He": 4.0026, "H": 1.00797}
N_86KM = {"N2": 1.129794e20, "O": 8.6e16, "O2": 3.030898e19, "Ar": 1.351400e18, "He": 7.5817e14}
N_H_500KM = 8.0e10  # m^-3
PHI_H = 7.2e11  # m^-2 s^-1, upward escape flux of H

# Table 6: thermal-diffusion factor alpha_i, and a_i [m^-1 s^-1], b_i of the diffusion coefficient.
ALPHA = {"O": 0.0, "O2": 0.0, "Ar": 0.0, "He": -0.40, "H": -0.25}
A_DIFF = {"O": 6.986e20, "O2": 4.863e20, "Ar": 4.487e20, "He": 1.700e21, "H": 3.305e21}
B_DIFF = {"O": 0.750, "O2": 0.750, "Ar": 0.870, "He": 0.691, "H": 0.500}

# Table 7: vertical-flow terms, Q_i, q_i, W_i, w_i in km^-3 and U_i, u_i in km.
FLOW = {
    "O": (-5.809644e-4, 56.90311, 2.706240e-5, -3.416248e-3, 97.0, 5.008765e-4),
    "O2": (1.366212e-4, 86.0, 8.333333e-5, 0.0, 97.0, 0.0),
    "Ar": (9.434079e-5, 86.0, 8.333333e-5, 0.0, 97.0, 0.0),
    "He": (-2.457369e-4, 86.0, 6.666667e-4, 0.0, 97.0, 0.0),
}

# Temperature segments above 86 km (eqs. 25-32).
Z7, Z8, Z9, Z10, Z11, Z12 = 86.0, 91.0, 110.0, 120.0, 500.0, 1000.0  # km
T7 = 186.8673  # K
T_C, A_ELLIPSE, a_ELLIPSE = 263.1905, -76.3232, -19.9429  # K, K, km (eq. 27)
T9, LK9 = 240.0, 12.0  # K, K/km
T10, T_INF = 360.0, 1000.0  # K
LAMBDA = LK9 / (T_INF - T10)  # 1/km, = 0.01875

K7_EDDY = 1.2e2  # m^2/s

#: Breakpoints where an integrand changes formula; the integration restarts at each one.
BREAKS = (Z7, Z8, 95.0, 97.0, 100.0, Z9, 115.0, Z10, 150.0, Z11, Z12)

#: Table altitudes [km]: fine where the temperature profile bends (86-150 km), coarser above.
TABLE_Z_KM = np.concatenate(
    [
        np.arange(86.0, 130.0, 0.25),
        np.arange(130.0, 200.0, 0.5),
        np.arange(200.0, 300.0, 2.5),
        np.arange(300.0, 1000.0 + 1e-9, 5.0),
    ]
)


def temperature(z):
    """Kinetic temperature [K] at geometric altitude z [km], 86 <= z <= 1000 (standard eqs. 25-32)."""
    z = np.asarray(z, dtype=float)
    u = np.clip((z - Z8) / a_ELLIPSE, -1.0, 1.0)
    xi = (z - Z10) * (R0_KM + Z10) / (R0_KM + z)
    return np.select(
        [z <= Z8, z <= Z9, z <= Z10],
        [np.full_like(z, T7), T_C + A_ELLIPSE * np.sqrt(1.0 - u**2), T9 + LK9 * (z - Z9)],
        T_INF - (T_INF - T10) * np.exp(-LAMBDA * xi),
    )


def temperature_gradient(z):
    """dT/dZ [K/km] at geometric altitude z [km] (derivatives of standard eqs. 25-32)."""
    z = np.asarray(z, dtype=float)
    u = np.clip((z - Z8) / a_ELLIPSE, -0.999999, 0.999999)
    xi = (z - Z10) * (R0_KM + Z10) / (R0_KM + z)
    return np.select(
        [z <= Z8, z <= Z9, z <= Z10],
        [np.zeros_like(z), -(A_ELLIPSE / a_ELLIPSE) * u / np.sqrt(1.0 - u**2), np.full_like(z, LK9)],
        LAMBDA * (T_INF - T10) * ((R0_KM + Z10) / (R0_KM + z)) ** 2 * np.exp(-LAMBDA * xi),
    )


def gravity(z):
    """Acceleration of gravity [m/s^2] at geometric altitude z [km] (standard eq. 17)."""
    return G0 * (R0_KM / (R0_KM + z)) ** 2


def eddy_diffusion(z):
    """Eddy-diffusion coefficient K [m^2/s] at z [km] of the standard's high-altitude model."""
    if z < 95.0:
        return K7_EDDY
    if z >= 115.0:
        return 0.0
    return K7_EDDY * np.exp(1.0 - 400.0 / (400.0 - (z - 95.0) ** 2))


def flow_term(species, z):
    """Vertical-flow term v_i / (D_i + K) [1/km] of standard eq. 37; zero above 150 km."""
    if z > 150.0:
        return 0.0
    big_q, big_u, big_w, small_q, small_u, small_w = FLOW[species]
    term = big_q * (z - big_u) ** 2 * np.exp(-big_w * (z - big_u) ** 3)
    if z <= small_u:
        term += small_q * (small_u - z) ** 2 * np.exp(-small_w * (small_u - z) ** 3)
    return term


def _heavy_species_rhs(z, log_n):
    """d ln n_i / dZ [1/km] for N2, O, O2, Ar, He (diffusion equations, f_i of standard eq. 36)."""
    n = np.exp(log_n)
    t = float(temperature(z))
    dlog_t = float(temperature_gradient(z)) / t  # 1/km
    g = gravity(z)
    kk = eddy_diffusion(z)
    per_km = 1.0e3 * g / (R_STAR * t)  # g / (R* T) in kmol/kg per km
    n2_o_o2 = n[0] + n[1] + n[2]
    mixed = z <= 100.0
    m_n2 = M0 if mixed else MOLAR_MASS["N2"]
    m_n2_o_o2 = (
        M0
        if mixed
        else (n[0] * MOLAR_MASS["N2"] + n[1] * MOLAR_MASS["O"] + n[2] * MOLAR_MASS["O2"]) / n2_o_o2
    )
    background = {
        "O": (n[0], m_n2),
        "O2": (n[0], m_n2),
        "Ar": (n2_o_o2, m_n2_o_o2),
        "He": (n2_o_o2, m_n2_o_o2),
    }
    out = np.empty(5)
    out[0] = -dlog_t - per_km * m_n2
    for k, s in enumerate(("O", "O2", "Ar", "He"), start=1):
        n_background, m_background = background[s]
        d = A_DIFF[s] / n_background * (t / 273.15) ** B_DIFF[s]
        frac = d / (d + kk)
        f = per_km * frac * (MOLAR_MASS[s] + m_background * kk / d) + frac * ALPHA[s] * dlog_t
        out[k] = -dlog_t - f - flow_term(s, z)
    return out


def _integrate_piecewise(rhs, y0, z_start, z_end, breaks):
    """Integrate rhs from z_start to z_end, restarting at each break; returns a callable z -> y."""
    forward = z_end > z_start
    nodes = sorted({z_start, z_end, *[b for b in breaks if min(z_start, z_end) < b < max(z_start, z_end)]})
    if not forward:
        nodes = nodes[::-1]
    pieces = []
    y = np.asarray(y0, dtype=float)
    for a, b in zip(nodes[:-1], nodes[1:], strict=True):
        # Each piece starts just past a break so that the one-sided formula of the piece is used.
        eps = 1e-12 * (1.0 if b > a else -1.0)
        sol = solve_ivp(
            lambda z, yy, a=a, eps=eps: rhs(z if z != a else a + eps, yy),
            (a, b),
            y,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
            dense_output=True,
        )
        if not sol.success:
            raise RuntimeError(f"integration from {a} to {b} km failed: {sol.message}")
        pieces.append((min(a, b), max(a, b), sol.sol))
        y = sol.y[:, -1]

    def evaluate(z):
        for lo, hi, f in pieces:
            if lo <= z <= hi:
                return f(z)
        raise ValueError(f"z = {z} km is outside [{z_start}, {z_end}]")

    return evaluate


def number_densities(z_km):
    """Number densities [m^-3] of N2, O, O2, Ar, He, H at the altitudes z_km, shape (6, len(z_km))."""
    z_km = np.asarray(z_km, dtype=float)
    y0 = np.log([N_86KM[s] for s in ("N2", "O", "O2", "Ar", "He")])
    heavy = _integrate_piecewise(_heavy_species_rhs, y0, Z7, Z12, BREAKS)

    def hydrogen_rhs(z, state):
        # state = (ln n_H); standard eq. 39 written as an ODE: diffusion with escape flux phi below 500 km.
        n_h = np.exp(state[0])
        t = float(temperature(z))
        dlog_t = float(temperature_gradient(z)) / t
        others = np.exp(heavy(z)).sum()
        d = A_DIFF["H"] / others * (t / 273.15) ** B_DIFF["H"]
        flux = PHI_H if z < Z11 else 0.0
        return np.array(
            [
                -(1.0 + ALPHA["H"]) * dlog_t
                - 1.0e3 * gravity(z) * MOLAR_MASS["H"] / (R_STAR * t)
                - 1.0e3 * flux / (d * n_h)
            ]
        )

    h_below = _integrate_piecewise(hydrogen_rhs, [np.log(N_H_500KM)], Z11, 150.0, BREAKS)
    h_above = _integrate_piecewise(hydrogen_rhs, [np.log(N_H_500KM)], Z11, Z12, BREAKS)
    out = np.zeros((6, z_km.size))
    for j, z in enumerate(z_km):
        out[:5, j] = np.exp(heavy(z))
        if z >= 150.0:
            out[5, j] = np.exp((h_below(z) if z <= Z11 else h_above(z))[0])
    return out


def table(z_km=TABLE_Z_KM):
    """Rows (Z [km], T [K], P [Pa], rho [kg/m^3]) of the standard's high-altitude model at z_km."""
    n = number_densities(z_km)
    t = temperature(z_km)
    pressure = n.sum(axis=0) * K_BOLTZMANN * t
    masses = np.array([MOLAR_MASS[s] for s in SPECIES])
    density = (masses[:, None] * n).sum(axis=0) / N_A
    return np.stack([np.asarray(z_km, dtype=float), t, pressure, density], axis=1)


#: Where the library reads the table, relative to the repository root.
CSV_PATH = Path(__file__).resolve().parents[1] / "stagejax" / "physics" / "data" / "us1976_upper.csv"

CSV_HEADER = """\
# U.S. Standard Atmosphere, 1976 (NOAA-S/T 76-1562), high-altitude model, 86 to 1000 km geometric altitude.
# Kinetic temperature, pressure and mass density from the standard's temperature segments and species
# diffusion equations, integrated by tools/us1976_upper.py (its docstring states the equations and choices).
# Read by stagejax.physics.atmosphere, which replaces the 86 km row by the lower-atmosphere formulas.
z_km,temperature_K,pressure_Pa,density_kg_m3
"""


def csv_text(rows=None):
    """The table as the CSV text stored in the package (header comments, column names, one row per line)."""
    rows = table() if rows is None else rows
    body = "".join(f"{z:.2f},{t:.7f},{p:.9e},{rho:.9e}\n" for z, t, p, rho in rows)
    return CSV_HEADER + body


def main(argv=None):
    """Write the table to the package's CSV (or print it with --stdout)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stdout", action="store_true", help="print the CSV instead of writing the file")
    args = parser.parse_args(argv)
    text = csv_text()
    if args.stdout:
        sys.stdout.write(text)
    else:
        CSV_PATH.write_text(text, encoding="ascii")
        print(f"wrote {CSV_PATH}")


if __name__ == "__main__":
    main()
