"""Checks of a guess before and during a solve (stagejax/_checks.py, Status.nonfinite_guess).

References: NaN planted in one phase of a two-phase brachistochrone, in the guess or in the data (so the
message must name that phase and no other);
a clipped full-thrust guess of the Goddard rocket burns propellant at the constant rate T_MAX / c, so its
mass is the straight line m0 - T_MAX t / c (Tsiolkovsky's mass flow, independent of the integrator).
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers.brachistochrone import Brachistochrone, G
from helpers.goddard import M0, T_MAX, C, goddard_problem

import stagejax as sj
from stagejax._checks import check_data, check_guess, nonfinite_parts
from stagejax.problem import Free, Phase, Problem


def _two_phase(g_lower: float) -> Problem:
    """The brachistochrone split in two phases at half the guessed time; the lower one's gravity given."""

    def phase(name, g):
        law = (Free(guess=math.radians(45.0), lower=0.0, upper=math.pi),)
        return Phase(name, Brachistochrone(g=g), law, duration=1.0, duration_bounds=(0.1, 5.0))

    return Problem(
        (phase("upper", G), phase("lower", g_lower)),
        ("x", "y", "v"),
        ("theta",),
        x0=jnp.array([0.0, 10.0, 0.0]),
        objective=lambda b: b.t_end[-1],
        equality=lambda b: jnp.concatenate(
            [b.x_start[0] - jnp.array([0.0, 10.0, 0.0]), b.x_end[-1, :2] - jnp.array([10.0, 5.0])]
        ),
        state_scale=jnp.array([10.0, 10.0, 10.0]),
    )


def test_nonfinite_guess_is_named_before_compiling():
    # A guess as a forward simulation that overflowed in the lower phase leaves it: NaN from point 3 on.
    # (The test plants it: a forward simulation through NaN data is slow, each integration step being
    # rejected until diffrax's step limit.)
    tp = sj.transcribe(_two_phase(G), sj.HermiteSimpson(segments=4))
    z0 = np.asarray(tp.guess())
    start, size = tp.layout.states[1]
    broken = z0.copy()
    broken[start + 3 * 3 + 1 : start + size] = np.nan
    with pytest.raises(ValueError, match="the guess is not finite") as info:
        check_guess(tp, broken)
    text = str(info.value)
    assert "the states of phase 'lower' (NaN)" in text
    # Hermite-Simpson keeps the segment ends as state points (5 for 4 segments): point 3 is at tau = 3 / 4.
    assert "from point 3 of 5, tau = 0.75 of the phase, in y, v" in text
    assert "phase 'upper'" not in text
    # A non-finite duration is named as such.
    broken[tp.layout.durations[0]] = np.inf
    with pytest.raises(ValueError, match="the duration of phase 'upper' \\(inf\\)"):
        check_guess(tp, broken)
    # solve raises the same error before it compiles anything for the solver.
    with pytest.raises(ValueError, match="the states of phase 'lower'"):
        sj.solve(_two_phase(G), sj.HermiteSimpson(segments=4), guess=broken)


def test_nonfinite_data_at_a_finite_guess():
    good = sj.transcribe(_two_phase(G), sj.HermiteSimpson(segments=4))
    z0 = np.asarray(good.guess())
    check_guess(good, z0, evaluate=True)  # finite guess, finite data: no error
    bad = sj.transcribe(_two_phase(float("nan")), sj.HermiteSimpson(segments=4))
    check_guess(bad, z0)  # z0 itself is finite
    parts = nonfinite_parts(bad, z0)
    assert len(parts) == 1 and parts[0].startswith("the defects of phase 'lower'"), parts
    with pytest.raises(ValueError, match="the defects of phase 'lower'"):
        check_guess(bad, z0, evaluate=True)
    # The solver itself cannot start a restoration there, and says why (solve refuses NaN data before it
    # gets there, see below; the NLP of a data value that overflows only at run time reaches it).
    sol = sj.minimize(bad.nlp, z0, sj.ESGRA(), throw=False)
    assert sol.status == sj.Status.nonfinite_guess, sol.summary
    assert int(sol.iterations) == 0


def test_free_control_guess_is_clipped_before_the_forward_simulation():
    duration = 10.0
    tp = sj.transcribe(goddard_problem(2.0 * T_MAX, duration), sj.HermiteSimpson(segments=10))
    traj = tp.unpack(tp.guess())
    thrust = np.asarray(traj.phases[0].u[:, 0])
    np.testing.assert_array_equal(thrust, np.full_like(thrust, T_MAX))
    # Simulated at the clipped thrust, not at twice it (which would leave m0 - 2 T_MAX t / c); the mass is
    # linear in t, which Dopri8 at rtol 1e-9 integrates to round-off, hence 1e-9.
    t = np.asarray(traj.phases[0].t)
    np.testing.assert_allclose(np.asarray(traj.phases[0].x[:, 2]), M0 - T_MAX * t / C, rtol=1e-9)


def test_nan_data_is_named_before_the_forward_simulation():
    check_data(_two_phase(G))  # finite data (and infinite bounds): no error
    with pytest.raises(ValueError, match=r"problem\.phases\[1\]\.dynamics\.g"):
        check_data(_two_phase(float("nan")))
    # solve checks the data before it simulates the guess (which would crawl through NaN to the step limit).
    with pytest.raises(ValueError, match="the problem's data holds NaN"):
        sj.solve(_two_phase(float("nan")), sj.HermiteSimpson(segments=4))
