"""Tests of the ascent dynamics (paper Eqs. 7-14) against independent formulations."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax.physics import (
    AscentDynamics,
    Earth,
    air_flight_path_angle,
    j2_gravity,
    local_frame_rates,
    orbit_of,
    us1976,
)
from stagejax.scenarios.vehicle_data import load_vehicle_data

DATA = load_vehicle_data()
EARTH = DATA.earth
VEHICLE = DATA.vehicle
MU = float(EARTH.mu)
RE = float(EARTH.radius)
OMEGA = float(EARTH.omega)
J2 = float(EARTH.j2)


def _dynamics(attached, burning, aero_on, earth=EARTH):
    return AscentDynamics(earth=earth, vehicle=VEHICLE, attached=attached, burning=burning, aero_on=aero_on)


def _random_states(rng, n):
    """States spread over the ascent envelope: 0-400 km, |lat| < 60 deg, speeds up to ~8 km/s."""
    R = RE + rng.uniform(0.0, 400e3, n)
    lon = rng.uniform(-np.pi, np.pi, n)
    lat = np.radians(rng.uniform(-60.0, 60.0, n))
    v_r = rng.uniform(-500.0, 2000.0, n)
    v_l = rng.uniform(-3000.0, 8000.0, n)
    v_lat = rng.uniform(-3000.0, 3000.0, n)
    dmp = rng.uniform(0.0, 1.0, (n, 3)) * np.asarray(VEHICLE.mp_ref)
    return np.column_stack([R, lon, lat, v_r, v_l, v_lat, dmp])


# ---------------------------------------------------------------------------------------------------------
# An independent formulation in Earth-centred inertial Cartesian coordinates, at t = 0 (inertial and
# Earth-fixed longitude coincide). Nothing here uses Eq. 7, Eq. 9 or the local-frame drag code.


def _local_basis(lon, lat):
    up = jnp.array([jnp.cos(lat) * jnp.cos(lon), jnp.cos(lat) * jnp.sin(lon), jnp.sin(lat)])
    east = jnp.array([-jnp.sin(lon), jnp.cos(lon), 0.0])
    north = jnp.array([-jnp.sin(lat) * jnp.cos(lon), -jnp.sin(lat) * jnp.sin(lon), jnp.cos(lat)])
    return up, east, north


def _to_cartesian(x):
    R, lon, lat, v_r, v_l, v_lat = x[:6]
    up, east, north = _local_basis(lon, lat)
    return R * up, v_r * up + v_l * east + v_lat * north


def _to_spherical(r, v):
    R = jnp.linalg.norm(r)
    lon = jnp.arctan2(r[1], r[0])
    lat = jnp.arcsin(r[2] / R)
    up, east, north = _local_basis(lon, lat)
    return jnp.stack([R, lon, lat, v @ up, v @ east, v @ north])


def _potential(r, mu=MU, j2=J2):
    """Point mass plus J2: U = mu/r [1 - J2 (R_E/r)^2 P2(z/r)]; the acceleration is grad U."""
    rn = jnp.linalg.norm(r)
    p2 = 0.5 * (3.0 * (r[2] / rn) ** 2 - 1.0)
    return mu / rn * (1.0 - j2 * (RE / rn) ** 2 * p2)


def _cartesian_rates(x, u, attached, burning, aero_on, kc):
    """(R, l, lat, V_R, V_l, V_lat)' from Newton's law in the inertial frame, pushed through the
    Cartesian-to-spherical map with a Jacobian-vector product."""
    r, v = _to_cartesian(x)
    mp = np.asarray(VEHICLE.mp_ref)
    ms = np.asarray(VEHICLE.ms0) + np.asarray(VEHICLE.r) * mp
    mass = jnp.sum(attached * (ms + mp - x[6:])) + kc * float(VEHICLE.mc_ref)
    pitch, yaw = u
    up, east, north = _local_basis(x[1], x[2])
    axis = jnp.sin(pitch) * up + jnp.cos(pitch) * (jnp.cos(yaw) * east + jnp.sin(yaw) * north)
    v_air = v - jnp.cross(jnp.array([0.0, 0.0, OMEGA]), r)
    atm = us1976(jnp.linalg.norm(r) - RE)
    mach = jnp.linalg.norm(v_air) / atm.speed_of_sound
    ca = VEHICLE.aero.coefficient(mach)  # the interpolant itself is checked in test_aero.py
    drag = aero_on * 0.5 * atm.density * (v_air @ v_air) * ca * float(VEHICLE.aero.sref)
    thrust = jnp.sum(burning * np.asarray(VEHICLE.thrust_vac))
    accel = jax.grad(_potential)(r) + (thrust - drag) / mass * axis
    _, rates = jax.jvp(_to_spherical, (r, v), (v, accel))
    return rates - jnp.array([0.0, OMEGA, 0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "attached, burning, aero_on",
    [
        ([1, 1, 1], [1, 0, 0], 1.0),
        ([0, 1, 1], [0, 1, 0], 1.0),
        ([0, 0, 1], [0, 0, 0], 0.0),
        ([0, 0, 1], [0, 0, 1], 0.0),
    ],
)
def test_eq7_matches_inertial_cartesian_newton(attached, burning, aero_on):
    # Both sides are float64 evaluations of the same physics in different coordinates; they differ by a few
    # ulps amplified by the trigonometric conversions (~1e-13). 1e-9 is far above that and far below the
    # smallest physical term a mistake would change (J2 terms are 1e-3 g, Earth-rate terms 1e-4 of V/R).
    attached, burning = np.asarray(attached, float), np.asarray(burning, float)
    dyn = _dynamics(attached, burning, aero_on)
    rng = np.random.default_rng(7)
    states = _random_states(rng, 50)
    controls = np.column_stack([rng.uniform(-0.5, 1.6, 50), rng.uniform(-np.pi, np.pi, 50)])
    p = {"kc": 1.3}
    f_eq7 = jax.jit(jax.vmap(lambda x, u: dyn(0.0, x, u, p)))(states, controls)
    f_ref = jax.jit(jax.vmap(lambda x, u: _cartesian_rates(x, u, attached, burning, aero_on, 1.3)))(
        states, controls
    )
    speed = np.linalg.norm(states[:, 3:6], axis=1)
    g = MU / states[:, 0] ** 2
    scale = np.column_stack([speed, speed / states[:, 0], speed / states[:, 0], g, g, g])
    error = np.abs(np.asarray(f_eq7[:, :6]) - np.asarray(f_ref)) / (np.abs(np.asarray(f_ref)) + scale)
    assert np.max(error) < 1e-9, np.max(error, axis=0)
    # Eq. 14 by hand: mass flow T / (g0 Isp) of the burning stage only.
    flow = burning * np.asarray(VEHICLE.thrust_vac) / (float(EARTH.g0) * np.asarray(VEHICLE.isp))
    np.testing.assert_allclose(f_eq7[:, 6:], np.broadcast_to(flow, (50, 3)), rtol=1e-15)


def test_j2_gravity_is_the_gradient_of_the_zonal_potential():
    # Eq. 9 against jax.grad of the J2 potential at random points, projected on the local axes; float64
    # roundoff only, hence 1e-12 of |g|.
    rng = np.random.default_rng(3)
    for _ in range(20):
        R, lon, lat = RE + rng.uniform(0, 2e6), rng.uniform(-3, 3), rng.uniform(-1.4, 1.4)
        up, east, north = _local_basis(lon, lat)
        g_cart = jax.grad(_potential)(R * up)
        expected = jnp.array([g_cart @ up, g_cart @ east, g_cart @ north])
        np.testing.assert_allclose(j2_gravity(EARTH, R, lat), expected, rtol=0, atol=1e-12 * MU / R**2)


def test_circular_orbit_has_no_radial_motion():
    # Point mass (J2 = 0), equatorial, R = R_E + 300 km, horizontal speed sqrt(mu/R): R' = 0 exactly and
    # V_R' = -mu/R^2 + V^2/R cancels to roundoff (1e-15 of g). The rounded speed 7725.8 m/s (paper Eq. 27)
    # leaves a residual 2 dV/V g with |dV| <= 0.05 m/s, i.e. < 1.3e-5 g.
    earth = Earth(mu=MU, radius=RE, j2=0.0, omega=OMEGA, g0=float(EARTH.g0))
    R = RE + 300e3
    v_circ = np.sqrt(MU / R)
    assert abs(v_circ - 7725.8) < 0.05
    g = MU / R**2
    for speed, tol in [(v_circ, 1e-14), (7725.8, 1.3e-5)]:
        x = jnp.array([R, 0.3, 0.0, 0.0, speed, 0.0])
        rates = local_frame_rates(earth, x, j2_gravity(earth, R, 0.0))
        assert rates[0] == 0.0
        assert abs(rates[3]) < tol * g
        # the orbit stays in the equatorial plane: no north acceleration
        assert abs(rates[5]) < 1e-15 * g
    # Full dynamics in a coast give the same zero radial acceleration.
    dyn = _dynamics(np.array([0, 0, 1.0]), np.zeros(3), 0.0, earth=earth)
    x = jnp.array([R, 0.3, 0.0, 0.0, v_circ, 0.0, 0.0, 0.0, 0.0])
    assert abs(dyn(0.0, x, jnp.zeros(2), {"kc": 1.0})[3]) < 1e-14 * g


def _coast(earth):
    return _dynamics(np.array([0, 0, 1.0]), np.zeros(3), 0.0, earth=earth)


def _simulate(dyn, x0, t1, ts):
    term = diffrax.ODETerm(lambda t, x, args: dyn(t, x, jnp.zeros(2), {"kc": 1.0}))
    sol = diffrax.diffeqsolve(
        term,
        diffrax.Dopri8(),
        0.0,
        t1,
        dt0=10.0,
        y0=x0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
        max_steps=100_000,
    )
    return sol.ys


def _energy_and_momentum(ys):
    R, v_r, v_l, v_lat = ys[:, 0], ys[:, 3], ys[:, 4], ys[:, 5]
    energy = 0.5 * (v_r**2 + v_l**2 + v_lat**2) - MU / R
    momentum = R * jnp.sqrt(v_l**2 + v_lat**2)
    return energy, momentum


# An eccentric (e ~ 0.028), inclined (~44 deg) low orbit (a ~ 6650 km): every term of Eq. 7 is exercised
# and the poles, where Eq. 7 is singular, are avoided.
X_ORBIT = jnp.array([RE + 400e3, 0.2, np.radians(20.0), 150.0, 5800.0, 4900.0, 0.0, 0.0, 0.0])


def test_vacuum_coast_conserves_energy_and_angular_momentum():
    # Dopri8 at rtol = atol = 1e-12 keeps the global error of one orbit near 1e-11 relative; the invariants
    # are checked at 1e-8 relative, so only a wrong term in Eq. 7 (which breaks them at O(1e-3) or more)
    # can fail. The return of R, V and the inertial longitude after one period checks the -Omega_E in l'.
    earth = eqx.tree_at(lambda e: e.j2, EARTH, jnp.asarray(0.0))
    orbit = orbit_of(earth, X_ORBIT)
    period = 2 * np.pi * np.sqrt(float(orbit.semi_major_axis) ** 3 / MU)
    ts = jnp.linspace(0.0, period, 101)
    ys = jax.jit(_simulate)(_coast(earth), X_ORBIT, period, ts)
    energy, momentum = _energy_and_momentum(ys)
    np.testing.assert_allclose(energy, energy[0], rtol=1e-8)
    np.testing.assert_allclose(momentum, momentum[0], rtol=1e-8)
    final, start = np.asarray(ys[-1]), np.asarray(X_ORBIT)
    np.testing.assert_allclose(final[[0, 3, 4, 5]], start[[0, 3, 4, 5]], rtol=1e-7, atol=1e-4)
    inertial_lon = final[1] + OMEGA * period
    assert abs(np.angle(np.exp(1j * (inertial_lon - start[1])))) < 1e-9
    np.testing.assert_allclose(final[2], start[2], atol=1e-9)


def _raan(x, t):
    r, v = _to_cartesian(jnp.concatenate([x[:1], x[1:2] + OMEGA * t, x[2:]]))
    h = jnp.cross(r, v)
    return jnp.arctan2(h[0], -h[1])


def test_j2_inclination_has_no_secular_drift_and_the_node_regresses():
    # J2 perturbs the inclination periodically only (secular di/dt = 0) and regresses the node at
    # dOmega/dt = -1.5 n J2 (R_E/p)^2 cos i. The short-period inclination wobble is of order
    # J2 (R_E/a)^2 ~ 1e-3 rad (observed 6e-4): whole excursion < 2e-3 rad. The orbit-averaged inclination of
    # the last of 10 orbits must be within 2e-6 rad of the first's: integration drift at rtol 1e-12 is
    # ~1e-10 rad and the e-dependent long-period terms move the average by ~1e-7 rad (observed 1.5e-7),
    # whereas a spurious secular term of relative size J2 would give ~1e-3 rad. The fitted nodal rate must
    # match the mean-element formula to 2 %: osculating-versus-mean differences of a, e, i are O(J2) ~ 0.1 %
    # and the short-period node wobble biases a 10-orbit slope by < 1 % (observed 0.3 %).
    orbit = orbit_of(EARTH, X_ORBIT)
    a, e, i = float(orbit.semi_major_axis), float(orbit.eccentricity), float(orbit.inclination)
    period = 2 * np.pi * np.sqrt(a**3 / MU)
    n_orbits, per_orbit = 10, 200
    ts = jnp.linspace(0.0, n_orbits * period, n_orbits * per_orbit + 1)
    ys = jax.jit(_simulate)(_coast(EARTH), X_ORBIT, n_orbits * period, ts)
    inclination = jax.vmap(lambda x: orbit_of(EARTH, x).inclination)(ys)
    assert np.max(np.abs(inclination - i)) < 2e-3
    first = np.mean(inclination[:per_orbit])
    last = np.mean(inclination[-per_orbit - 1 : -1])
    assert abs(last - first) < 2e-6

    raan = np.unwrap(np.asarray(jax.vmap(_raan)(ys, ts)))
    rate = np.polyfit(np.asarray(ts), raan, 1)[0]
    p = a * (1 - e**2)
    expected = -1.5 * np.sqrt(MU / a**3) * J2 * (RE / p) ** 2 * np.cos(i)
    assert rate < 0.0
    np.testing.assert_allclose(rate, expected, rtol=2e-2)


def test_vmap_equals_a_loop_of_jitted_calls():
    # Same arithmetic, batched or not: agreement to a few ulps (rtol 1e-12 leaves room for XLA fusing
    # the batched computation differently).
    dyn = _dynamics(np.ones(3), np.array([1.0, 0, 0]), 1.0)
    rng = np.random.default_rng(11)
    states = _random_states(rng, 1000)
    controls = np.column_stack([rng.uniform(0, 1.6, 1000), rng.uniform(-1, 1, 1000)])
    p = {"kc": 1.2, "k1": 1.1, "k2": 0.9}
    batched = jax.jit(jax.vmap(lambda x, u: dyn(0.0, x, u, p)))(states, controls)
    single = jax.jit(lambda x, u: dyn(0.0, x, u, p))
    looped = np.stack([single(x, u) for x, u in zip(states, controls, strict=True)])
    np.testing.assert_allclose(batched, looped, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("altitude", [1.0e3, 5.0e3, 15.0e3, 27.0e3, 40.0e3, 60.0e3, 78.0e3])
def test_density_gradient_matches_central_difference(altitude):
    # The altitudes sit inside layers, away from the kinks of the US 1976 temperature profile. With a 1 m
    # step the central difference's truncation error is (1 m / H)^2 / 6 ~ 1e-9 of the slope for a scale
    # height H of 6-8 km, and roundoff eps H / 1 m ~ 1e-12: 1e-7 relative is safe.
    step = 1.0
    grad = jax.grad(lambda h: us1976(h).density)(altitude)
    fd = (us1976(altitude + step).density - us1976(altitude - step).density) / (2 * step)
    np.testing.assert_allclose(grad, fd, rtol=1e-7)


def _jacobian_check_state():
    # Stage-1 flight at 12 km, Mach ~1.3 (away from the CA table's kink at 1.2 and 1.4), so that the small
    # finite-difference steps never cross a kink of the piecewise-linear CA(Mach) or of the atmosphere.
    lat = np.radians(-2.0)
    return jnp.array([RE + 12e3, np.radians(-44.0), lat, 300.0, 460.0 + 250.0, 40.0, 3000.0, 0.0, 0.0])


def test_dynamics_jacobian_matches_central_differences():
    # Steps per variable are ~1e-6 of its scale; the truncation error of a central difference is then
    # ~1e-12 of the scale's curvature and roundoff ~1e-10 relative, so 1e-6 of each column's size suffices
    # (observed worst 6e-8).
    # Derivatives with respect to the controls and the sizing/payload parameters are checked the same way.
    dyn = _dynamics(np.ones(3), np.array([1.0, 0, 0]), 1.0)
    x0 = _jacobian_check_state()
    u0 = jnp.array([0.9, 0.2])
    q0 = jnp.array([1.1, 0.95, 1.3])

    @jax.jit
    def f(x, u, q):
        return dyn(0.0, x, u, {"k1": q[0], "k2": q[1], "kc": q[2]})

    for argnum, point, steps in [
        (0, x0, np.array([1.0, 1e-7, 1e-7, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])),
        (1, u0, np.array([1e-6, 1e-6])),
        (2, q0, np.array([1e-6, 1e-6, 1e-6])),
    ]:
        args = [x0, u0, q0]
        jac = jax.jit(jax.jacrev(f, argnums=argnum))(*args)
        for j, h in enumerate(steps):
            plus, minus = list(args), list(args)
            plus[argnum] = point.at[j].add(h)
            minus[argnum] = point.at[j].add(-h)
            fd = (f(*plus) - f(*minus)) / (2 * h)
            np.testing.assert_allclose(
                jac[:, j], fd, rtol=1e-6, atol=1e-6 * float(jnp.max(jnp.abs(fd))) + 1e-14
            )


def test_no_nan_on_the_pad():
    # On the pad the air velocity is exactly zero: |V_A| and the air flight-path angle have 0/0
    # derivatives unless guarded. Value and both AD modes must stay finite.
    dyn = _dynamics(np.ones(3), np.array([1.0, 0, 0]), 1.0)
    x_pad = DATA.launch_site.initial_state(EARTH, 3)
    u = jnp.array([np.pi / 2, 0.1])
    p = {"kc": 1.0}
    rhs = lambda x: dyn(0.0, x, u, p)
    assert np.all(np.isfinite(jax.jit(rhs)(x_pad)))
    assert np.all(np.isfinite(jax.jit(jax.jacfwd(rhs))(x_pad)))
    assert np.all(np.isfinite(jax.jit(jax.jacrev(rhs))(x_pad)))
    assert float(air_flight_path_angle(EARTH, x_pad)) == pytest.approx(np.pi / 2)
    assert np.all(np.isfinite(jax.grad(lambda x: air_flight_path_angle(EARTH, x))(x_pad)))
    # Just off the pad, climbing vertically, the air flight-path angle is 90 deg, as a gravity turn needs.
    x_up = x_pad.at[3].set(10.0)
    assert float(air_flight_path_angle(EARTH, x_up)) == pytest.approx(np.pi / 2, abs=1e-12)


def test_dynamics_reject_bad_structure():
    dyn = _dynamics(np.ones(3), np.array([1.0, 0, 0]), 1.0)
    x_pad = DATA.launch_site.initial_state(EARTH, 3)
    with pytest.raises(ValueError, match="kc"):
        dyn(0.0, x_pad, jnp.zeros(2), {"k1": 1.0})
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        dyn(0.0, x_pad[:6], jnp.zeros(2), {"kc": 1.0})


def test_new_array_values_do_not_retrace():
    # Phases and sweeps change only array values (masks, ms0, r, ...): one trace serves them all.
    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def rhs(dyn, x):
        return dyn(0.0, x, jnp.array([1.0, 0.0]), {"kc": 1.0})

    x = _jacobian_check_state()
    for phase in DATA.phases:
        rhs(DATA.dynamics(phase), x)
    swept = DATA.with_values(ms0=jnp.array([10.0, 400.0, 150.0]), r=jnp.array([0.1, 0.12, 0.0]))
    rhs(swept.dynamics("stage-1 burn"), x)
