"""Textbook problems (stagejax/scenarios/textbook) against their published optima, on small meshes.

Published optima: the brachistochrone 1.8016 s (the cycloid); Goddard's rocket, COPS 3.0, h(t_f) =
1.01283; Betts' Delta III, m(t_f) = 7529.71 kg at t_f = 924.14 s; the Shuttle's maximum crossrange
34.1412 deg (Betts 2010). The issue's acceptance tolerance is 1e-5 relative (Goddard 1e-4); each test
states the mesh error it expects at its mesh, which the tolerance must cover together with the rounding
of the published digits. benchmarks/textbook.py runs the full table (both transcriptions, finer meshes).
"""

import math

import numpy as np
import pytest

import stagejax as sj
from stagejax.scenarios.textbook import brachistochrone as B
from stagejax.scenarios.textbook import delta3 as D
from stagejax.scenarios.textbook import goddard as G
from stagejax.scenarios.textbook import shuttle as S
from stagejax.transcription import transcribe


@pytest.mark.parametrize("kind", ["hs", "ms"])
def test_brachistochrone_with_a_fixed_initial_state(kind):
    # x0_bounds fixes the start (a constraint, not a guess): the first state point sits on its bounds.
    # 20 segments are accurate to < 1e-5 s; 1.8016 is rounded to 5e-5 s: 1e-4 s covers both.
    method = sj.HermiteSimpson(segments=20) if kind == "hs" else sj.MultipleShooting(segments=20)
    sol = sj.solve(B.brachistochrone_problem(), method)
    assert sol.success, sol.result.message
    assert abs(float(sol.trajectory.durations[0]) - B.PUBLISHED_TIME) < 1e-4
    np.testing.assert_array_equal(np.asarray(sol.trajectory.phases[0].x[0]), np.asarray(B.X0))


def test_goddard_cops():
    # Bang-singular-bang thrust: Hermite-Simpson with 50 segments is within ~2e-6 of 1.01283 (the
    # published value's rounding is 5e-6 relative); the 1e-4 covers both. The default
    # quasi-Newton direction stops at 1e-3 from the optimum (benchmarks/textbook.py); the conjugate-
    # gradient direction converges.
    sol = sj.solve(
        G.goddard_problem(),
        sj.HermiteSimpson(segments=50),
        sj.ESGRA(max_cycles=500, direction=sj.FletcherReeves()),
    )
    assert sol.success, sol.result.message
    h = float(sol.trajectory.phases[0].x[-1, 0])
    assert abs(h / G.PUBLISHED_HEIGHT - 1) < 1e-4
    # The thrust respects its bounds at every node and the final mass is the dry mass.
    thrust = np.asarray(sol.trajectory.phases[0].u[:, 0])
    assert thrust.min() >= 0.0 and thrust.max() <= G.T_MAX
    assert float(sol.trajectory.phases[0].x[-1, 2]) == pytest.approx(G.M_C, abs=1e-9)


def test_delta3_with_mass_drops_and_unit_thrust_direction():
    # Hermite-Simpson with 10 segments per phase: m(t_f) and t_f within ~5e-6 of Betts' values (which
    # are rounded to 7e-7 and 5e-6 relative); 1e-5 is the tolerance.
    sol = sj.solve(D.delta3_problem(), sj.HermiteSimpson(segments=10))
    assert sol.success, sol.result.message
    traj = sol.trajectory
    mf, tf = float(traj.phases[-1].x[-1, 6]), float(traj.phases[-1].t[-1])
    assert abs(mf / D.PUBLISHED_FINAL_MASS - 1) < 1e-5
    assert abs(tf / D.PUBLISHED_FINAL_TIME - 1) < 1e-5
    # The mass drops are the phase links: each phase starts with the previous one's final mass less the
    # dropped hardware (exact up to the solver's feasibility, P <= 1e-20 on masses scaled by 3e5 kg).
    drops = [6 * (D.SRB_TOTAL - D.SRB_PROP), 3 * (D.SRB_TOTAL - D.SRB_PROP), D.FIRST_TOTAL - D.FIRST_PROP]
    for k, drop in enumerate(drops):
        jump = float(traj.phases[k].x[-1, 6] - traj.phases[k + 1].x[0, 6])
        assert jump == pytest.approx(drop, abs=1e-5)
    # |u| = 1 at the nodes (the path equality; at the midpoints too, not unpacked here).
    norms = np.concatenate([np.linalg.norm(np.asarray(ph.u), axis=1) for ph in traj.phases])
    np.testing.assert_allclose(norms, 1.0, atol=1e-9)


@pytest.mark.slow
def test_delta3_multiple_shooting_thrusts_along_the_unit_direction():
    # Multiple shooting, 10 segments per phase: the controls are linear between the nodes, where
    # |u| = 1 holds, and the thrust acts along u / |u| (delta3_problem(midpoints=False)). Along u itself
    # |u| < 1 between nodes cost 1.3e-3 of the final mass at this mesh.
    sol = sj.solve(D.delta3_problem(midpoints=False), sj.MultipleShooting(segments=10))
    assert sol.success, sol.result.message
    traj = sol.trajectory
    mf, tf = float(traj.phases[-1].x[-1, 6]), float(traj.phases[-1].t[-1])
    assert abs(mf / D.PUBLISHED_FINAL_MASS - 1) < 1e-5
    assert abs(tf / D.PUBLISHED_FINAL_TIME - 1) < 1e-5
    norms = np.concatenate([np.linalg.norm(np.asarray(ph.u), axis=1) for ph in traj.phases])
    np.testing.assert_allclose(norms, 1.0, atol=1e-9)


def test_shuttle_maximum_crossrange():
    # Hermite-Simpson with 40 segments: ~2e-6 from 34.1412 deg (20 segments: 1e-4), from a guess built
    # in physical units (straight lines between the entry and terminal states, `guess_from`).
    prob = S.shuttle_problem(False)
    method = sj.HermiteSimpson(segments=40)
    sol = sj.solve(prob, method, guess=S.shuttle_guess(transcribe(prob, method)))
    assert sol.success, sol.result.message
    lat = math.degrees(float(sol.trajectory.phases[0].x[-1, 2]))
    assert abs(lat / S.PUBLISHED_CROSSRANGE_DEG - 1) < 1e-5
