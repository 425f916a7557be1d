"""Tests of derivatives through a whole optimal-control solve (`solve_transcribed`) on VLM-1.

VLM-1 scenarios 1 (k2 free) and 2 (the stage-1/2 propellant split) on a 4-segment Hermite-Simpson mesh:
the optimal payload, the stage-2 sizing factor k2 and the stage-2 burn time as functions of four numbers
of the problem, theta = (r2, ms02 [kg], Isp2 [s], target altitude [m]), differentiated by the implicit
adjoint, against the envelope theorem (`payload_gradient`, from the multipliers; the vehicle's numbers
only) and against central finite differences of re-solves. Both references are of the same discretised
problem, so the coarse mesh costs no accuracy in the comparison. Last, the optax design loop driven by
`jax.grad` through the solve (`optimize_stage2_propellant`) against scenario 1's optimum.

ESGRA stops at Q = |grad L|^2 <= eps_Q = 1e-10 on the free variables, which fixes the optimum only to
~1e-5 / (reduced curvature) along directions in which the payload is nearly flat (k2, the burn time). The
solutions here are therefore polished (`stagejax.nlp.polish`: Newton steps on the KKT conditions of the
active set, to Q ~ 1e-22), so that the re-solves of the finite differences, and the point at which the
implicit derivative is taken, are exact optima to round-off; the tolerances below follow from that. (The
polish runs as a program of its own rather than as `ESGRA(polish=2)` inside the derivative program, which
would hold a second Hessian of the Lagrangian and compile twice as long.)
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax._differentiate import solve_transcribed
from stagejax.nlp import ESGRA, polish
from stagejax.scenarios._vehicle_values import VehicleValues, find_vehicle, set_vehicle_values
from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_transcription
from stagejax.scenarios.vlm1_sweep import payload_gradient
from stagejax.transcription import transcribe

SEGMENTS = 4
SOLVER = ESGRA()
NAMES = ("r2", "ms02", "isp2", "altitude")
STAGE2_BURN = 4  # the phase index of the stage-2 burn
# Re-solve steps, about 2e-4 of each value (r2 = 0.136, ms02 ~ 380 kg, 750 km) and 5e-5 of Isp2 ~ 290 s:
# see test_sizing_and_burn_time_against_finite_differences for the error model.
STEPS = np.array([3e-5, 0.075, 0.015, 150.0])


def _with_theta(tp, base, theta):
    """The problem with (r2, ms02, Isp2, target altitude) set to theta."""
    values = eqx.tree_at(
        lambda v: (v.r, v.ms0, v.isp),
        base,
        (base.r.at[1].set(theta[0]), base.ms0.at[1].set(theta[1]), base.isp.at[1].set(theta[2])),
    )
    problem = set_vehicle_values(tp, values)

    def altitude(path, leaf):
        return theta[3] if jax.tree_util.keystr(path).endswith("target.altitude") else leaf

    return jax.tree_util.tree_map_with_path(altitude, problem)


def _theta0(tp, base):
    altitudes = [
        leaf
        for path, leaf in jax.tree_util.tree_leaves_with_path(tp)
        if jax.tree_util.keystr(path).endswith("target.altitude")
    ]
    assert altitudes, "the problem has no target altitude"
    return jnp.stack([base.r[1], base.ms0[1], base.isp[1], altitudes[0]])


def _head(problem, trajectory):
    """(payload [kg], k2, stage-2 burn time [s]) of a trajectory."""
    p = trajectory.p
    payload = find_vehicle(problem).payload_mass(p["kc"])
    return jnp.stack([payload, p["k2"], trajectory.durations[STAGE2_BURN]])


def _outputs(tp, base, theta, z0):
    """(payload [kg], k2, stage-2 burn time [s]) of the optimum at theta, and the NLP solution."""
    problem = _with_theta(tp, base, theta)
    opt = solve_transcribed(problem, z0, SOLVER)
    return _head(problem, opt.trajectory), opt.result


@eqx.filter_jit
def _polished(tp, base, theta, sol):
    """The solution at theta polished (`stagejax.nlp.polish`), and its (payload, k2, burn time)."""
    problem = _with_theta(tp, base, theta)
    sol = polish(problem.nlp, sol, steps=2)
    return _head(problem, problem.unpack(sol.x)), sol


@eqx.filter_jit
def _derivatives(tp, base, theta, z0):
    # One solve for all: jax.linearize gives the optimum and the forward-mode (JVP) map of the implicit
    # adjoint at it; its columns are the forward-mode Jacobian, and transposing the map for the payload is
    # reverse mode (what jax.grad does internally).
    values, jvp, sol = jax.linearize(lambda t: _outputs(tp, base, t, z0), theta, has_aux=True)
    forward = jax.vmap(jvp, out_axes=1)(jnp.eye(theta.shape[0], dtype=theta.dtype))  # (outputs, 4)
    (grad,) = jax.linear_transpose(lambda t: jvp(t)[0], theta)(jnp.ones_like(values[0]))
    return values, sol, forward, grad


@eqx.filter_jit
def _envelope_and_residual(tp, base, z, multipliers):
    envelope = payload_gradient(tp, base, z, multipliers)
    problem = set_vehicle_values(tp, base)

    def lagrangian(z):
        return problem.objective(z) + multipliers.eq @ problem.eq(z) + multipliers.ineq @ problem.ineq(z)

    return jnp.stack([envelope.r[1], envelope.ms0[1], envelope.isp[1]]), jax.grad(lagrangian)(z)


@functools.cache
def _case(scenario):
    tp = transcribe(vlm1_problem(scenario), vlm1_transcription("collocation", SEGMENTS))
    base = VehicleValues.of(find_vehicle(tp))
    return tp, base, _theta0(tp, base), tp.guess()


@functools.cache
def _derivatives_at_theta0(scenario):
    # Kept per scenario: the design-loop test takes scenario 1's optimum from here too. The optimum is
    # solved, polished, and the derivatives taken by a solve started at the polished point, which ESGRA
    # returns as it is (its P and Q are already below the tolerances), so they are those of the exact optimum.
    tp, base, theta, z0 = _case(scenario)
    _, sol, _, _ = _derivatives(tp, base, theta, z0)
    assert bool(sol.success)
    _, exact = _polished(tp, base, theta, sol)
    assert float(exact.Q) <= 1e-20, float(exact.Q)
    values, sol, forward, grad = _derivatives(tp, base, theta, exact.x)
    assert bool(sol.success) and int(sol.iterations) == 0
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(exact.x), rtol=0, atol=1e-12)
    # The polished solution stands for the optimum: the same x, and its multipliers are the exact ones
    # (ESGRA's least-squares estimate at that point leaves |grad L| ~ 1e-7 on the free variables).
    return values, exact, forward, grad


@pytest.fixture(scope="module", params=["1", "2"])
def scenario(request):
    return request.param


@pytest.fixture(scope="module")
def case(scenario):
    return _case(scenario)


@pytest.fixture(scope="module")
def derivatives(scenario):
    return _derivatives_at_theta0(scenario)


@pytest.fixture(scope="module")
def resolves(case, derivatives):
    """Per parameter, the outputs at theta + h e_i and theta - h e_i, warm-started at the optimum and
    polished. They are solved by the program of `derivatives`, whose primal part is the same solve (its
    derivatives are not used)."""
    tp, base, theta, _ = case
    _, sol, _, _ = derivatives
    out = []
    for i, h in enumerate(STEPS):
        pair = []
        for sign in (1.0, -1.0):
            shifted = theta.at[i].add(sign * h)
            _, solution, _, _ = _derivatives(tp, base, shifted, sol.x)
            assert bool(solution.success), (NAMES[i], sign)
            values, exact = _polished(tp, base, shifted, solution)
            assert float(exact.Q) <= 1e-20, (NAMES[i], sign, float(exact.Q))
            pair.append(np.asarray(values))
        out.append(pair)
    return out


def _central(resolves):
    """(3 outputs, 4 parameters) central differences."""
    return np.stack(
        [(plus - minus) / (2 * h) for (plus, minus), h in zip(resolves, STEPS, strict=True)], axis=1
    )


@pytest.mark.slow
def test_grad_equals_forward_mode(derivatives):
    _, _, forward, grad = derivatives
    # Reverse mode transposes the linear map that forward mode applies (the adjoint's KKT solve and its
    # transpose), so they differ by round-off amplified by the conditioning of the KKT matrix; 1e-9
    # allows cond ~ 1e7.
    np.testing.assert_allclose(grad, forward[0], rtol=1e-9)


@pytest.mark.slow
def test_payload_gradient_matches_envelope_theorem(case, derivatives):
    tp, base, _, _ = case
    values, sol, forward, grad = derivatives
    # At an exact KKT point the two agree exactly; at a returned point they differ by -mc_ref r . dz/dtheta,
    # r = grad f + J^T nu the stationarity residual (the implicit derivative is grad f . dz + df/dtheta, the
    # envelope df/dtheta + nu . dg/dtheta, and J dz = -dg/dtheta). The polish leaves |r| ~ 1e-11, so the
    # difference is round-off: measured 1e-11 to 5e-11 relative in both scenarios.
    envelope, residual = _envelope_and_residual(tp, base, sol.x, sol.multipliers)
    assert float(jnp.max(jnp.abs(residual))) <= 1e-9
    np.testing.assert_allclose(np.asarray(grad[:3]), np.asarray(envelope), rtol=1e-8)


@pytest.mark.slow
def test_payload_against_finite_differences(derivatives, resolves):
    _, _, forward, grad = derivatives
    fd = _central(resolves)[0]
    # The re-solves are exact optima to round-off (polished), so the central differences' error is their
    # truncation: measured at most 2.5e-8 relative in both scenarios at these steps.
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    np.testing.assert_allclose(forward[0], fd, rtol=1e-6)


@pytest.mark.slow
def test_sizing_and_burn_time_against_finite_differences(derivatives, resolves):
    _, _, forward, _ = derivatives
    fd = _central(resolves)[1:]
    # k2 and the burn time (proportional to the stage-2 propellant) move along a direction in which the
    # payload is nearly flat: unpolished re-solves (even at Q <= 1e-12) fix them only to ~3e-6 relative, which
    # over 2h made these differences uninformative beyond ~1e-2. Polished, the differences agree with the
    # implicit derivatives to at most 1.2e-7 relative (the altitude; 1e-10 to 4e-8 for the others) at these
    # steps, in both scenarios. The steps stay small because the model has breakpoints: between r2 + 3e-5
    # and r2 + 1e-4 a collocation point crosses one (the C1 CA(Mach) interpolant, the US 1976 layers), and
    # the k2 of the re-solve at r2 + 1e-4 leaves the tangent by 2.9e-6 against 1.5e-7 at r2 - 1e-4 (the
    # same active set on both sides): a difference over that step is off by 3.4e-3.
    np.testing.assert_allclose(forward[1:3], fd, rtol=1e-6)


@pytest.mark.slow
def test_warm_start_at_a_neighbouring_optimum_converges(case, derivatives):
    # Started at the exact optimum of a nearby problem (the target altitude 15 m and 45 m away), a solve
    # begins with Q just above eps_Q (3.9e-10 and 3.5e-9 in scenario 2). Its first trial step, sized to
    # lower f by 1 % of |f| along a slope of ~Q, was orders of magnitude too long, and those solves
    # stopped in cycle 0 with step_failed; the first step is now capped (`FIRST_STEP_CAP`).
    tp, base, theta, _ = case
    _, exact, _, _ = derivatives
    for dh in (15.0, 45.0, -15.0, -45.0):
        _, sol, _, _ = _derivatives(tp, base, theta.at[3].add(dh), exact.x)
        assert bool(sol.success), (dh, sol.summary)


@pytest.mark.slow
def test_design_loop_by_grad_reaches_scenario_1():
    # An optax loop over the nominal vehicle's stage-2 propellant factor k2 (fixed in each solve), driven by
    # jax.grad of the payload through the solve, against scenario 1, where k2 is a variable of one NLP:
    # the loop must end at scenario 1's k2 and payload, and the payload of a fixed k2 cannot exceed the
    # free-k2 optimum beyond the solver's tolerance.
    # Scenario 1's optimum is the one the derivative tests above use (polished, tighter than the loop's
    # own solves at vlm1_solver()'s eps_Q = 1e-8).
    from stagejax.scenarios.vlm1_design import optimize_stage2_propellant

    values, _, _, _ = _derivatives_at_theta0("1")
    payload_free, k2_free = float(values[0]), float(values[1])
    design = optimize_stage2_propellant(k0=1.0, segments=SEGMENTS)
    history = design.history
    assert design.converged, history
    assert abs(design.gradient) <= 0.5, history  # the loop stopped by its gradient test
    # From k2 = 1 (payload 20 kg below) to within 5e-3 of k2* and 1e-2 kg of the payload: the payload is
    # flat near its maximum (|d payload/d k2| <= 0.5 kg there).
    assert abs(design.k2 - k2_free) < 5e-3, (design.k2, k2_free, history)
    assert abs(design.payload_kg - payload_free) < 1e-2, (design.payload_kg, payload_free, history)
    assert design.payload_kg <= payload_free + 1e-4, (design.payload_kg, payload_free)
    assert history["payload_kg"][0] < payload_free - 10.0  # it started far from the optimum
