"""Tests of derivatives through a whole optimal-control solve (`solve_transcribed`) on VLM-1.

VLM-1 scenario 1 (k2 free) on a 4-segment Hermite-Simpson mesh (338 variables): the optimal payload and
stage-2 sizing factor k2 as functions of the stage-2 structural ratio r2, differentiated by the implicit
adjoint, against the envelope theorem (`payload_gradient`, from the multipliers) and against central
finite differences of re-solves. Both references are of the same discretised problem, so the coarse mesh
costs no accuracy in the comparison.

ESGRA stops at Q = |grad L|^2 <= eps_q on the free variables; 1e-12 is the tightest setting that converges
here (1e-16 ends in `step_failed` at Q ~ 1e-14, the round-off floor of this problem), and it bounds what
the references can confirm: the tolerances below follow from it.
"""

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
# Re-solve step in r2 (nominal 0.136): see test_k2_against_finite_differences for the error model.
H = 1e-4


@pytest.fixture(scope="module")
def case():
    tp = transcribe(vlm1_problem("1"), vlm1_transcription("collocation", SEGMENTS))
    base = VehicleValues.of(find_vehicle(tp))
    return tp, base, tp.guess()


def _outputs(tp, base, r2, z0):
    """(payload [kg], k2, z) of the optimum at stage-2 structural ratio r2, and the NLP solution."""
    problem = set_vehicle_values(tp, eqx.tree_at(lambda v: v.r, base, base.r.at[1].set(r2)))
    opt = solve_transcribed(problem, z0, SOLVER)
    p = opt.trajectory.p
    payload = find_vehicle(problem).payload_mass(p["kc"])
    return jnp.concatenate([jnp.stack([payload, p["k2"]]), opt.z]), opt.result


@eqx.filter_jit
def _derivatives(tp, base, r2, z0):
    # One solve for all three: jax.linearize gives the optimum and the forward-mode (JVP) map of the
    # implicit adjoint at it, and transposing that map is reverse mode (what jax.grad does internally).
    values, jvp, sol = jax.linearize(lambda r: _outputs(tp, base, r, z0), r2, has_aux=True)
    forward = jvp(jnp.ones_like(r2))
    (grad,) = jax.linear_transpose(lambda t: jvp(t)[0], r2)(jnp.ones_like(values[0]))
    return values, sol, forward, grad


@eqx.filter_jit
def _envelope_and_residual(tp, base, z, multipliers):
    envelope = payload_gradient(tp, base, z, multipliers).r[1]
    problem = set_vehicle_values(tp, base)

    def lagrangian(z):
        return problem.objective(z) + multipliers.eq @ problem.eq(z) + multipliers.ineq @ problem.ineq(z)

    return envelope, jax.grad(lagrangian)(z)


@pytest.fixture(scope="module")
def derivatives(case):
    tp, base, z0 = case
    values, sol, forward, grad = _derivatives(tp, base, base.r[1], z0)
    assert bool(sol.success)
    return values, sol, forward, grad


@pytest.fixture(scope="module")
def resolves(case, derivatives):
    """(payload, k2, z) and the solution at r2 + H and r2 - H, warm-started at the optimum. They are solved
    by the program of `derivatives`, whose primal part is the same solve (its derivatives are not used)."""
    tp, base, _ = case
    _, sol, _, _ = derivatives
    r2 = base.r[1]
    out = []
    for value in (r2 + H, r2 - H):
        values, solution, _, _ = _derivatives(tp, base, value, sol.x)
        out.append((values, solution))
    return out


@pytest.mark.slow
def test_grad_equals_forward_mode(derivatives):
    _, _, forward, grad = derivatives
    # Reverse mode transposes the linear map that forward mode applies (the adjoint's KKT solve and its
    # transpose), so they differ by round-off amplified by the conditioning of the KKT matrix; 1e-9
    # allows cond ~ 1e7.
    np.testing.assert_allclose(grad, forward[0], rtol=1e-9)


@pytest.mark.slow
def test_payload_gradient_matches_envelope_theorem(case, derivatives):
    tp, base, _ = case
    values, sol, forward, grad = derivatives
    # At an exact KKT point the two agree exactly. At the returned point they differ by exactly
    # -mc_ref r . dz/dr2, r = grad f + J^T nu the stationarity residual (|r| <= sqrt(Q)): the implicit
    # derivative is grad f . dz + df/dr2, the envelope df/dr2 + nu . dg/dr2, and J dz = -dg/dr2.
    envelope, residual = _envelope_and_residual(tp, base, sol.x, sol.multipliers)
    predicted = -find_vehicle(tp).mc_ref * jnp.dot(residual, forward[2:])
    # The residual's product is itself computed to round-off of terms ~|grad f| |dz|, far below 1e-3 of it.
    np.testing.assert_allclose(grad - envelope, predicted, rtol=1e-3)
    # And that difference is small: Q ~ 1e-14 makes it a few 1e-8 of the derivative.
    assert abs(grad - envelope) <= 2e-7 * abs(envelope), (grad, envelope)


@pytest.mark.slow
def test_payload_against_finite_differences(derivatives, resolves):
    values, sol, forward, grad = derivatives
    (plus, sp), (minus, sm) = resolves
    assert bool(sp.success) and bool(sm.success)
    fd = (plus[0] - minus[0]) / (2 * H)
    # The payload is the objective: first-order insensitive to the re-solves' error in z, so their noise
    # over 2h is ~1e-9 relative; the truncation at h = 1e-4 measured ~1e-8 (it grows to 9e-6 at 3e-4, the
    # piecewise-linear aerodynamic tables making the third derivative large). 1e-5 is the target.
    assert abs(grad - fd) <= 1e-5 * abs(fd), (grad, fd)


@pytest.mark.slow
def test_k2_against_finite_differences(derivatives, resolves):
    values, sol, forward, _ = derivatives
    (plus, _), (minus, _) = resolves
    fd = (plus[1] - minus[1]) / (2 * H)
    # k2 is a direction along which the payload is nearly flat, so the re-solves fix it only to ~3e-6
    # (|grad L| ~ 1e-7 over a small reduced curvature), and the central differences' relative error is
    # ~1e5 h^2 (truncation) + 3e-7 / h (noise), fitted to h = 1e-3, 3e-4, 1e-4 (errors 0.10, 0.011,
    # 0.0036): at most ~4e-3 at any h. 1e-2 leaves a margin and still fails for a wrong sign or term.
    assert abs(forward[1] - fd) <= 1e-2 * abs(fd), (forward[1], fd)
