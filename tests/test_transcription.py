"""Transcriptions against independent references: exactness on cubics and the observed order of
Hermite-Simpson, multiple-shooting defects against scipy's DOP853, Jacobians against central finite
differences and against the dense jax.jacfwd, the brachistochrone optimum through scipy SLSQP, and no
recompilation when array values of the problem change.
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from helpers import nlp_cache as nc
from helpers.brachistochrone import T_MIN, G
from helpers.reference_problems import (
    T0,
    T_END,
    T_SPLIT,
    TWO_PHASE_T0,
    TWO_PHASE_X0,
    U0,
    U1,
    W0,
    W1,
    cubic_exact,
    cubic_problem,
    free_guess,
    oscillator_problem,
    two_phase_problem,
)
from scipy.integrate import solve_ivp

from stagejax.scenarios.vehicle_data import load_vehicle_data
from stagejax.scenarios.vlm1 import vlm1_problem
from stagejax.transcription import HermiteSimpson, MultipleShooting, transcribe


def brachistochrone_exact_time(x1=10.0, drop=5.0, g=G):
    """Minimum time along the cycloid x = r (phi - sin phi), drop = r (1 - cos phi) through the end point."""
    phi = scipy.optimize.brentq(
        lambda f: (f - math.sin(f)) / (1 - math.cos(f)) - x1 / drop, 1e-3, 2 * math.pi - 1e-3
    )
    r = drop / (1 - math.cos(phi))
    return phi * math.sqrt(r / g)


def central_fd(fun, z, step):
    """Central finite-difference Jacobian of fun at z, one column per variable."""
    z = np.asarray(z, dtype=float)
    cols = []
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = step
        cols.append((np.asarray(fun(z + e)) - np.asarray(fun(z - e))) / (2 * step))
    return np.stack(cols, axis=1)


# -- Hermite-Simpson ------------------------------------------------------------------------------


@pytest.mark.parametrize("compressed", [True, False])
def test_hermite_simpson_is_exact_on_cubics(compressed):
    # Simpson's rule integrates the quadratic derivative of a cubic exactly and the Hermite cubic
    # reproduces the cubic's midpoint, so every defect vanishes; the trajectory (two phases, t0 != 0,
    # non-autonomous, a state chain and controls linear in time through Linear and Free laws) also makes
    # continuity and boundary rows vanish. What is left is round-off: states are O(1-10), each defect
    # sums ~6 terms, so ~1e-14; 1e-12 leaves margin while the truncation error of any degree-4 term would
    # be ~h^5 ~ 1e-3.
    prob = cubic_problem()
    segs = (3, 5)
    tp = transcribe(prob, HermiteSimpson(segments=segs, compressed=compressed))
    spans = [(T0, T_SPLIT), (T_SPLIT, T_END)]
    states = [
        cubic_exact(a + (b - a) * tp.method.point_taus(s)) for (a, b), s in zip(spans, segs, strict=True)
    ]
    law_params = [
        [np.array([U0 + U1 * a, U0 + U1 * b]), W0 + W1 * np.linspace(a, b, s + 1)]
        for (a, b), s in zip(spans, segs, strict=True)
    ]
    z = tp.encode([b - a for a, b in spans], {}, law_params, states)
    residual = np.asarray(nc.eq(tp, z))
    assert residual.shape == (tp.num_eq,)
    assert np.abs(residual).max() < 1e-12


def solve_collocation(tp, z):
    """Newton's method on the square system eq(z) = 0 (the oscillator's equations are linear: 1 step)."""
    z = np.asarray(z, dtype=float)
    for _ in range(3):
        z = z - np.linalg.solve(np.asarray(nc.eq_jac(tp, z)), np.asarray(nc.eq(tp, z)))
    return z


def test_hermite_simpson_state_error_is_fourth_order():
    # x'' = -x on [0, 2]: the collocation equations (defects, initial state) are solved by Newton for
    # 4, 8, 16, 32 segments and the node states compared with (cos t, -sin t). Hermite-Simpson is the
    # 3-stage Lobatto IIIA method, of order 4 at the nodes; from h = 0.5 down the error is in the
    # asymptotic regime (the h^6 term is < 5 % of the h^4 term), so each halving must give an observed
    # order within 0.5 of 4; round-off (1e-16) is far below the smallest error (~4e-8).
    prob = oscillator_problem()
    errors = []
    for segments in (4, 8, 16, 32):
        tp = transcribe(prob, HermiteSimpson(segments=segments))
        z = solve_collocation(tp, jnp.zeros(tp.layout.size))
        assert np.abs(np.asarray(nc.eq(tp, z))).max() < 1e-13
        ph = tp.unpack(z).phases[0]
        t = np.asarray(ph.t)
        exact = np.stack([np.cos(t), -np.sin(t)], axis=1)
        errors.append(np.abs(np.asarray(ph.x) - exact).max())
    orders = np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))
    print("Hermite-Simpson state errors", errors, "observed orders", orders)
    assert np.all((orders > 3.5) & (orders < 4.5)), orders


# -- Multiple shooting ----------------------------------------------------------------------------

TWO_PHASE_SEGMENTS = (4, 3)
TWO_PHASE_DURATIONS = (1.2, 0.9)
TWO_PHASE_C = 0.7


def two_phase_reference_states():
    """Segment-boundary states of one long DOP853 integration (rtol = atol = 1e-13) of the two-phase
    problem under the laws below, restarted at each segment boundary where the free control has a kink.
    The control laws are written out here, independently of the library's laws."""
    nodes = free_guess(np.linspace(0.0, 1.0, TWO_PHASE_SEGMENTS[0] + 1))
    damping = (0.0, 0.2)

    def controls(i, tau, x):
        if i == 0:
            return 0.2 - 0.3 * tau, np.interp(tau, np.linspace(0.0, 1.0, nodes.size), nodes)
        return 0.1 * x[0] + 0.05 * x[1], 0.05

    states, x, t_start = [], np.array(TWO_PHASE_X0, dtype=float), TWO_PHASE_T0
    for i, (segs, dur) in enumerate(zip(TWO_PHASE_SEGMENTS, TWO_PHASE_DURATIONS, strict=True)):

        def rhs(t, y, i=i, t_start=t_start, dur=dur):
            u0, u1 = controls(i, (t - t_start) / dur, y)
            acc = -y[0] - damping[i] * y[1] + u0 + TWO_PHASE_C * u1 + 0.3 * np.cos(t)
            return [y[1], acc]

        points = [x]
        for k in range(segs):
            span = (t_start + dur * k / segs, t_start + dur * (k + 1) / segs)
            x = solve_ivp(rhs, span, x, method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
            points.append(x)
        states.append(np.array(points))
        t_start += dur
    law_params = [[np.array([0.2, -0.1]), nodes], [np.zeros(0), np.array([0.05])]]
    return states, law_params


def test_multiple_shooting_defects_vanish_on_an_accurate_trajectory():
    # With segment starts from an accurate integration, each defect is the fixed-step Tsit5 error over
    # one segment (H = 0.3 s, 4 substeps: ~C (H/4)^5 H ~ 1e-11 here) plus the reference's ~1e-13. Order 5
    # means doubling the substeps divides the defects by ~2^5 = 32; an observed order in (4.5, 6) shows
    # that what is left is truncation error, not a wrong time offset or control (those do not shrink).
    prob = two_phase_problem()
    states, law_params = two_phase_reference_states()
    p = {"k": 1.0, "c": TWO_PHASE_C}
    n_defects = sum(TWO_PHASE_SEGMENTS) * prob.num_states
    worst = {}
    for substeps in (4, 8):
        tp = transcribe(prob, MultipleShooting(segments=TWO_PHASE_SEGMENTS, substeps=substeps))
        z = tp.encode(TWO_PHASE_DURATIONS, p, law_params, states)
        worst[substeps] = np.abs(np.asarray(nc.eq(tp, z))[:n_defects]).max()
    order = math.log2(worst[4] / worst[8])
    print("multiple-shooting defects", worst, "observed order", order)
    assert worst[4] < 1e-9
    assert 4.5 < order < 6.0


# -- Jacobians ------------------------------------------------------------------------------------

# Central differences with step 1e-6 in the scaled decision variables: truncation error ~h^2 |f'''| ~
# 1e-12 and round-off ~eps |f| / h ~ 1e-10 for O(1) scaled constraints. The tolerance, 1e-6 of each
# column's size (plus 1e-8 absolute), leaves room for the stiffer VLM-1 columns (thrust / mass terms of
# a few hundred in scaled units) and for a difference that straddles a kink of the piecewise-linear
# CA(Mach) or atmosphere tables, while a wrong entry or a missing sparsity entry is O(column).
FD_STEP = 1e-6


def assert_matches_fd(jac, fd, what):
    scale = 1.0 + np.abs(fd).max(axis=0, keepdims=True)
    err = np.abs(np.asarray(jac) - fd)
    print(f"{what}: max |AD - FD| = {err.max():.2e}, max relative to column = {(err / scale).max():.2e}")
    assert np.all(err <= 1e-6 * scale + 1e-8), what


def check_nlp_derivatives(tp, z, what):
    z = np.asarray(z, dtype=float)
    assert_matches_fd(nc.eq_jac(tp, z), central_fd(lambda v: nc.eq(tp, v), z, FD_STEP), f"{what} eq_jac")
    if tp.num_ineq:
        fd = central_fd(lambda v: nc.ineq(tp, v), z, FD_STEP)
        assert_matches_fd(nc.ineq_jac(tp, z), fd, f"{what} ineq_jac")
    fd = central_fd(lambda v: jnp.atleast_1d(nc.objective(tp, v)), z, FD_STEP)
    assert_matches_fd(nc.objective_grad(tp, z)[None, :], fd, f"{what} grad objective")


def small_problem_methods():
    return {
        "hs": HermiteSimpson(segments=TWO_PHASE_SEGMENTS),
        "hs-separated": HermiteSimpson(segments=TWO_PHASE_SEGMENTS, compressed=False),
        "ms": MultipleShooting(segments=TWO_PHASE_SEGMENTS),
    }


@pytest.fixture(scope="module", params=["hs", "hs-separated", "ms"])
def two_phase_at_random_point(request):
    tp = transcribe(two_phase_problem(), small_problem_methods()[request.param])
    rng = np.random.default_rng(3)
    z = np.asarray(tp.guess()) + 0.05 * rng.standard_normal(tp.layout.size)
    return request.param, tp, z


def test_coloured_jacobian_equals_dense_jacfwd(two_phase_at_random_point):
    # The coloured Jacobian sums, per colour, columns that share no row, and scatters them back; that is
    # exact arithmetic on the same forward-mode products as jacfwd, so they agree to round-off (1e-12)
    # unless the sparsity pattern misses an entry. The two-phase problem has every kind of column: a free
    # duration, a free parameter, Linear/Free/Constant law parameters, states, and boundary rows.
    kind, tp, z = two_phase_at_random_point
    dense = np.asarray(nc.eq_jacfwd(tp, z))
    assert tp.eq_pattern.num_colors < tp.layout.size
    np.testing.assert_allclose(np.asarray(nc.eq_jac(tp, z)), dense, rtol=0, atol=1e-12)


def test_two_phase_jacobians_match_finite_differences(two_phase_at_random_point):
    kind, tp, z = two_phase_at_random_point
    check_nlp_derivatives(tp, z, f"two-phase {kind}")


@pytest.mark.parametrize("kind", ["hs", "ms"])
def test_brachistochrone_jacobians(kind):
    # At a random point near the guess: the coloured Jacobian against jacfwd (exact, see above) and all
    # derivatives against central differences (see FD_STEP).
    tp, z0 = nc.brachistochrone(kind)
    z = np.asarray(z0) + 0.02 * np.random.default_rng(1).standard_normal(z0.shape)
    np.testing.assert_allclose(
        np.asarray(nc.eq_jac(tp, z)), np.asarray(nc.eq_jacfwd(tp, z)), rtol=0, atol=1e-12
    )
    check_nlp_derivatives(tp, z, f"brachistochrone {kind}")


@pytest.mark.parametrize(("scenario", "kind"), [("1", "hs"), ("2", "hs"), ("2", "ms")])
def test_vlm1_jacobians_match_finite_differences(scenario, kind):
    # At the default guess (a flown trajectory, so the atmosphere, the gravity turn and the tables are
    # all exercised), 4 segments per phase. Each case compiles a full VLM-1 Jacobian, the dearest step of
    # this file, so multiple shooting runs on scenario 2 only: it has every column and row kind of
    # scenario 1 plus k1 and Eq. 28 (a fixed parameter is covered by the two-phase problem).
    tp, z = nc.vlm1(scenario, kind)
    check_nlp_derivatives(tp, z, f"VLM-1 scenario {scenario} {kind}")


# -- the brachistochrone through scipy SLSQP ------------------------------------------------------


def test_brachistochrone_reference_time():
    # The helper's 1.8016 s is the cycloid's time rounded to 4 decimals.
    assert abs(brachistochrone_exact_time() - T_MIN) < 5e-5


@pytest.mark.parametrize("kind", ["hs", "ms"])
def test_brachistochrone_slsqp_reaches_the_cycloid_time(kind):
    # 20 segments, free control piecewise linear between nodes: the optimal time's discretisation error
    # is second order in the control error (the optimum is stationary), ~(h / T)^2 * T ~ 1e-4 s at most;
    # 1e-3 s is the bound. The constraints must hold to SLSQP's precision.
    tp, result = nc.brachistochrone_slsqp(kind)
    exact = brachistochrone_exact_time()
    t_opt = float(nc.objective(tp, result.x))
    print(f"brachistochrone {kind}: T = {t_opt:.6f} s (exact {exact:.6f}), {result.nit} iterations")
    assert result.success, result.message
    assert abs(t_opt - exact) < 1e-3
    assert np.abs(np.asarray(nc.eq(tp, result.x))).max() < 1e-8


# -- no recompilation when array values change ----------------------------------------------------


def test_vlm1_eq_does_not_retrace_for_new_array_values():
    # vlm1_eq_once may trace once: the second problem differs only in the CA(Mach) table (rebuilt through
    # vlm1_problem) and in ms0 (swapped into the dynamics with eqx.tree_at), both array leaves.
    tp, z = nc.vlm1("1", "hs")
    data = load_vehicle_data()
    other = vlm1_problem("1", data=data.with_values(ca=data.vehicle.aero.ca * 1.2))
    other = eqx.tree_at(
        lambda p: [ph.dynamics.vehicle.ms0 for ph in p.phases],
        other,
        replace=[data.vehicle.ms0 + 50.0] * len(other.phases),
    )
    tp_other = transcribe(other, HermiteSimpson(segments=nc.VLM1_SEGMENTS))
    first = np.asarray(nc.vlm1_eq_once(tp, z))
    second = np.asarray(nc.vlm1_eq_once(tp_other, z))
    assert np.abs(first - second).max() > 1e-6


def static_part(tp):
    return eqx.partition(tp, eqx.is_array)[1]


@pytest.mark.parametrize("change", ["ms0", "isp"])
def test_vlm1_rebuilt_with_new_sizing_values_keeps_its_static_part(change):
    # filter_jit reuses a compiled function when the non-array part of its arguments is equal, so this
    # equality is exactly the no-recompile condition (checked without compiling).
    data = load_vehicle_data()
    tp = transcribe(vlm1_problem("1"), HermiteSimpson(segments=nc.VLM1_SEGMENTS))
    value = getattr(data.vehicle, change) * 1.05
    tp_other = transcribe(
        vlm1_problem("1", data=data.with_values(**{change: value})), HermiteSimpson(segments=nc.VLM1_SEGMENTS)
    )
    assert static_part(tp) == static_part(tp_other)
