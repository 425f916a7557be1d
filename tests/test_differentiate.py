"""Tests of derivatives through a whole optimal-control solve (`solve_transcribed`) on VLM-1.

VLM-1 scenarios 1 (k2 free) and 2 (the stage-1/2 propellant split) on a 4-segment Hermite-Simpson mesh:
the optimal payload, the stage-2 sizing factor k2 and the stage-2 burn time as functions of four numbers
of the problem, theta = (r2, ms02 [kg], Isp2 [s], target altitude [m]), differentiated by the implicit
adjoint, against the envelope theorem (`payload_gradient`, from the multipliers; the vehicle's numbers
only) and against central finite differences of re-solves. Both references are of the same discretised
problem, so the coarse mesh costs no accuracy in the comparison. Last, the optax design loop driven by
`jax.grad` through the solve (`optimize_stage2_propellant`) against scenario 1's optimum.

ESGRA stops at Q = |grad L|^2 <= eps_q on the free variables; 1e-12 is the tightest setting that converges
here (1e-16 ends in `step_failed` at Q ~ 1e-14, the round-off floor of this problem), and it bounds what
the references can confirm: the tolerances below follow from it.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax._differentiate import solve_transcribed
from stagejax.nlp import ESGRA
from stagejax.scenarios._vehicle_values import VehicleValues, find_vehicle, set_vehicle_values
from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_transcription
from stagejax.scenarios.vlm1_sweep import payload_gradient
from stagejax.transcription import transcribe

SEGMENTS = 4
SOLVER = ESGRA(eps_q=1e-12)
NAMES = ("r2", "ms02", "isp2", "altitude")
STAGE2_BURN = 4  # the phase index of the stage-2 burn
# Re-solve steps, about 7e-4 of each value (r2 = 0.136, ms02 ~ 380 kg, 750 km) and 1.7e-4 of Isp2 ~ 290 s:
# see test_sizing_and_burn_time_against_finite_differences for the error model and the Isp2 step.
STEPS = np.array([1e-4, 0.25, 0.05, 500.0])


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


def _outputs(tp, base, theta, z0):
    """(payload [kg], k2, stage-2 burn time [s], z) of the optimum at theta, and the NLP solution."""
    problem = _with_theta(tp, base, theta)
    opt = solve_transcribed(problem, z0, SOLVER)
    p = opt.trajectory.p
    payload = find_vehicle(problem).payload_mass(p["kc"])
    head = jnp.stack([payload, p["k2"], opt.trajectory.durations[STAGE2_BURN]])
    return jnp.concatenate([head, opt.z]), opt.result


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
    # Kept per scenario: the design-loop test takes scenario 1's optimum from here too.
    tp, base, theta, z0 = _case(scenario)
    values, sol, forward, grad = _derivatives(tp, base, theta, z0)
    assert bool(sol.success)
    return values, sol, forward, grad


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
    """Per parameter, the outputs at theta + h e_i and theta - h e_i, warm-started at the optimum. They are
    solved by the program of `derivatives`, whose primal part is the same solve (its derivatives are not
    used)."""
    tp, base, theta, _ = case
    _, sol, _, _ = derivatives
    out = []
    for i, h in enumerate(STEPS):
        pair = []
        for sign in (1.0, -1.0):
            values, solution, _, _ = _derivatives(tp, base, theta.at[i].add(sign * h), sol.x)
            assert bool(solution.success), (NAMES[i], sign)
            pair.append(np.asarray(values[:3]))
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
    # At an exact KKT point the two agree exactly. At the returned point they differ by exactly
    # -mc_ref r . dz/dtheta, r = grad f + J^T nu the stationarity residual (|r| <= sqrt(Q)): the implicit
    # derivative is grad f . dz + df/dtheta, the envelope df/dtheta + nu . dg/dtheta, and J dz = -dg/dtheta.
    envelope, residual = _envelope_and_residual(tp, base, sol.x, sol.multipliers)
    implicit = np.asarray(grad[:3])
    predicted = -find_vehicle(tp).mc_ref * (residual @ forward[3:, :3])
    # The residual's product is itself computed to round-off of terms ~|grad f| |dz|, far below 1e-3 of it.
    np.testing.assert_allclose(implicit - np.asarray(envelope), predicted, rtol=1e-3, atol=1e-12)
    # And that difference is small: Q ~ 1e-14 makes it a few 1e-8 of each derivative.
    np.testing.assert_allclose(implicit, envelope, rtol=2e-7)


@pytest.mark.slow
def test_payload_against_finite_differences(derivatives, resolves):
    _, _, forward, grad = derivatives
    fd = _central(resolves)[0]
    # The payload is the objective: first-order insensitive to the re-solves' error in z, so their noise
    # over 2h is ~1e-9 relative; the truncation at steps of 7e-4 relative measured ~1e-8 for r2 (it grows to
    # 9e-6 at three times the step, the aerodynamic tables making the third derivative large). 1e-5 is the
    # issue's target.
    np.testing.assert_allclose(grad, fd, rtol=1e-5)
    np.testing.assert_allclose(forward[0], fd, rtol=1e-5)


@pytest.mark.slow
def test_sizing_and_burn_time_against_finite_differences(derivatives, resolves):
    _, _, forward, _ = derivatives
    fd = _central(resolves)[1:]
    # k2 and the burn time (proportional to the stage-2 propellant) move along a direction in which the
    # payload is nearly flat, so the re-solves fix them only to ~3e-6 relative (|grad L| ~ 1e-7 over a
    # small reduced curvature), and the central differences' relative error is truncation (~1e5 h^2 for r2)
    # plus 3e-7 / h_rel, fitted to r2 steps 1e-3, 3e-4, 1e-4 (errors 0.10, 0.011, 0.0036): at most ~4e-3
    # at the steps above. 1e-2 leaves a margin and still fails for a wrong sign or a missing term.
    # With respect to Isp2 the re-solves' k2 is noisier: in scenario 1 the central difference of k2 is
    # 0.0041101 at h = 0.05 s (the implicit derivative 0.0041105), but 0.00429, 0.00361 and 0.00349 at
    # h = 0.2, 1 and 3 s, not converging as a truncation error would, while the payload's differences
    # converge smoothly at every h (2.51528 -> 2.51676 from h = 0.05 to 3 s): where each re-solve stops
    # along the flat direction, not the derivative; hence the small Isp2 step.
    np.testing.assert_allclose(forward[1:3], fd, rtol=1e-2)


@pytest.mark.slow
def test_design_loop_by_grad_reaches_scenario_1():
    # An optax loop over the nominal vehicle's stage-2 propellant factor k2 (fixed in each solve), driven by
    # jax.grad of the payload through the solve, against scenario 1, where k2 is a variable of one NLP:
    # the loop must end at scenario 1's k2 and payload, and the payload of a fixed k2 cannot exceed the
    # free-k2 optimum beyond the solver's tolerance.
    # Scenario 1's optimum is the one the derivative tests above use (eps_q = 1e-12, tighter than the
    # loop's own solves at vlm1_solver()'s 1e-8).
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
