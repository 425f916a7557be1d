"""VLM-1 end to end on a small mesh: every case solves, the burnout inequalities are active, a perturbed
guess converges by continuation to the same optimum, and an orbit
beyond the vehicle's energy ends with a restoration failure instead of a number.

Five segments per phase keep the compile and solve short (the CLI tests compile the same scenario-1
program, which the persistent compilation cache then shares). The payload on this mesh differs from the
default-mesh one by about 0.5 kg, so the checks here are structural (convergence, active constraints,
statuses) rather than the paper's numbers, which the README's report reproduces at 20 segments. (With
the piecewise-linear CA(Mach) curve of docs/model.md, four segments stalled both ESGRA and IPOPT on the
curve's kinks; the monotone cubic now used is C1.)
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax import Status
from stagejax.scenarios.vehicle_data import load_vehicle_data
from stagejax.scenarios.vlm1 import solve_vlm1

SEGMENTS = 5


@pytest.fixture(scope="module", params=["nominal", "1", "2"])
def case(request):
    return request.param, solve_vlm1(request.param, "collocation", SEGMENTS)


@pytest.mark.slow
def test_case_converges_with_active_burnout_inequalities(case):
    scenario, sol = case
    assert sol.success, sol.status
    tp = sol.transcribed
    d = np.asarray(tp.ineq(sol.z))
    # Eq. 22: the optimum burns every kilogram of stage-1 and stage-2 propellant (paper: "active").
    np.testing.assert_allclose(d, 0.0, atol=1e-9)
    assert np.all(np.asarray(sol.result.multipliers.ineq) > 0)
    p = sol.trajectory.p
    if scenario == "2":
        # Eq. 28 holds: mp1 + mp2 = 24 080 kg.
        assert 12040.0 * (float(p["k1"]) + float(p["k2"])) == pytest.approx(24080.0, abs=1e-6)
    if scenario == "nominal":
        assert "k2" not in tp.layout.free_parameters


# A perturbed guess of each case (TranscribedProblem.perturbed_guess, +-10 % on every guessed value) whose
# first restoration fails on this mesh, and from which the continuation reaches the case's own optimum.
PERTURBED_SEED = {"nominal": 1, "1": 1, "2": 1}


@pytest.mark.slow
def test_perturbed_guess_converges_by_continuation(case):
    scenario, ref = case
    tp = ref.transcribed
    sol = solve_vlm1(scenario, "collocation", SEGMENTS, guess=tp.perturbed_guess(PERTURBED_SEED[scenario]))
    assert sol.success, sol.status
    # Stages > 0 only when the first restoration from the guess failed (stagejax/nlp/_continuation.py).
    assert int(sol.result.stages) > 0
    assert float(sol.result.reached) == 1.0
    assert "continuation stages" in str(sol.result.summary)
    # The same local optimum: the payload agrees to the solver's accuracy (kc in units of 100 kg). The
    # payload is flat in the sizing factors near the optimum, so Q <= eps_Q = 1e-8 fixes them only to about
    # sqrt(eps_Q) over a small reduced curvature (docs/solver.md, the Newton polish): 1e-4 here.
    assert float(sol.trajectory.p["kc"]) == pytest.approx(float(ref.trajectory.p["kc"]), abs=1e-7)
    for name in tp.layout.free_parameters:
        assert float(sol.trajectory.p[name]) == pytest.approx(float(ref.trajectory.p[name]), abs=1e-4)


@pytest.mark.slow
def test_unreachable_orbit_fails_with_restoration_status():
    data = load_vehicle_data()
    # A 40 000 km circular orbit needs far more energy than VLM-1 has: no feasible point exists.
    far = eqx.tree_at(lambda d: d.target.altitude, data, jnp.asarray(4.0e7))
    sol = solve_vlm1("1", "collocation", SEGMENTS, data=far)
    assert not sol.success
    assert sol.result.status == Status.restoration_failed
    assert sol.status_name == "restoration_failed"
    assert "constraints could not be satisfied" in str(sol.status)
    assert np.all(np.isfinite(np.asarray(sol.z)))
