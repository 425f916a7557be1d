"""Problems: build-time errors, the VLM-1 problem against docs/model.md (phases, laws,
durations, NLP sizes counted by hand), its default guess against an independent tight forward
simulation and scipy's DOP853, and `simulate` re-flying a brachistochrone optimum.
"""

import math
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import nlp_cache as nc
from helpers.brachistochrone import Brachistochrone, brachistochrone_problem
from scipy.integrate import solve_ivp

from stagejax import simulate
from stagejax.problem import (
    AbstractControlLaw,
    Constant,
    Free,
    GravityTurn,
    Linear,
    Parameter,
    Phase,
    Problem,
    simulate_phases,
)
from stagejax.scenarios.vlm1 import vlm1_problem
from stagejax.transcription import HermiteSimpson, MultipleShooting, transcribe

# -- build-time errors ----------------------------------------------------------------------------


def one_phase(**changes):
    """The brachistochrone's arguments with some replaced, built into a Problem."""
    phase = Phase("slide", Brachistochrone(), (Free(guess=0.5),), duration=2.0, duration_bounds=(0.5, 10.0))
    args = dict(
        phases=(phase,),
        state_names=("x", "y", "v"),
        control_names=("theta",),
        x0=jnp.array([0.0, 10.0, 0.0]),
        objective=lambda b: b.t_end[0],
        parameters=(Parameter("g", 9.8, free=False),),
    )
    args.update(changes)
    return Problem(**args)


def test_unknown_phase_and_parameter_names():
    prob = one_phase()
    assert prob.phase_index("slide") == 0
    with pytest.raises(ValueError, match="unknown phase 'climb'"):
        prob.phase_index("climb")
    with pytest.raises(ValueError, match="unknown parameter 'mu'"):
        prob.parameter("mu")


def test_state_count_mismatch():
    wrong = Phase("slide", lambda t, x, u, p: x[:2], (Free(),), duration=1.0)
    with pytest.raises(ValueError, match=r"dynamics returns shape \(2,\).*must return \(3,\)"):
        one_phase(phases=(wrong,))
    with pytest.raises(ValueError, match=r"x0 has shape \(2,\) but the problem has 3 states"):
        one_phase(x0=jnp.zeros(2))


def test_control_law_errors():
    with pytest.raises(ValueError, match="GravityTurn has no velocity angle"):
        one_phase(phases=(Phase("slide", Brachistochrone(), (GravityTurn(),), duration=1.0),))
    two_laws = Phase("slide", Brachistochrone(), (Free(), Constant(0.1)), duration=1.0)
    with pytest.raises(ValueError, match="has 2 control laws but the problem has 1 control channels"):
        one_phase(phases=(two_laws,))


def test_phase_errors():
    a = Phase("slide", Brachistochrone(), (Linear(0.1, 0.2),), duration=1.0)
    with pytest.raises(ValueError, match="phase names must be unique"):
        one_phase(phases=(a, a))
    with pytest.raises(ValueError, match="duration must be positive"):
        one_phase(phases=(Phase("slide", Brachistochrone(), (Free(),), duration=-1.0),))
    with pytest.raises(ValueError, match="must lie in duration_bounds"):
        one_phase(phases=(Phase("s", Brachistochrone(), (Free(),), duration=20.0, duration_bounds=(1, 5)),))
    with pytest.raises(ValueError, match="parameter names must be unique"):
        one_phase(parameters=(Parameter("g", 1.0), Parameter("g", 2.0)))


def test_bad_segment_counts():
    prob = one_phase()
    with pytest.raises(ValueError, match="segments must be positive integers"):
        transcribe(prob, HermiteSimpson(segments=0))
    with pytest.raises(ValueError, match="segments must be positive integers"):
        transcribe(prob, MultipleShooting(segments=-1))
    with pytest.raises(ValueError, match="segments has 2 entries but the problem has 1 phases"):
        transcribe(prob, HermiteSimpson(segments=(4, 4)))
    with pytest.raises(ValueError, match="substeps must be a positive integer"):
        MultipleShooting(segments=4, substeps=0)


# -- VLM-1 against docs/model.md ---------------------------------------------------------------------

VLM1_PHASES = (
    "vertical climb",
    "pitch-over, first part",
    "pitch-over, second part",
    "stage-1 burn",
    "stage-2 burn",
    "coast",
    "stage-3 burn",
)
# The reference's phase table: pitch law, yaw law per phase (C constant, L linear, G gravity turn).
VLM1_LAWS = ("CC", "LC", "LC", "GC", "GC", "LL", "LL")
LAW_TYPES = {"C": Constant, "L": Linear, "G": GravityTurn}


@pytest.mark.parametrize("scenario", ["nominal", "1", "2"])
def test_vlm1_phases_laws_and_durations(scenario):
    prob = vlm1_problem(scenario)
    assert tuple(ph.name for ph in prob.phases) == VLM1_PHASES
    for ph, laws in zip(prob.phases, VLM1_LAWS, strict=True):
        assert tuple(type(law) for law in ph.controls) == tuple(LAW_TYPES[c] for c in laws), ph.name
    assert [ph.duration for ph in prob.phases[:3]] == [8.0, 7.0, 10.0]
    assert prob.phases[6].duration == 66.56
    assert [ph.free_duration for ph in prob.phases] == [False, False, False, True, True, True, False]
    assert math.isclose(prob.phases[0].controls[0].guess, math.pi / 2)
    free = {par.name for par in prob.parameters if par.free}
    assert free == {"nominal": {"kc"}, "1": {"k2", "kc"}, "2": {"k1", "k2", "kc"}}[scenario]


def expected_sizes(scenario, points, defect_rows):
    """Decision variables and equalities of VLM-1 counted from the reference table, by hand."""
    n, phases = 9, 7
    free_durations = 3  # phases 4-6
    free_params = {"1": 2, "2": 3}[scenario]  # (k2, kc) or (k1, k2, kc)
    # Law parameters per phase, pitch + yaw: Constant 1, Linear 2, gravity turn 0.
    law_params = (1 + 1) + (2 + 1) + (2 + 1) + (0 + 1) + (0 + 1) + (2 + 2) + (2 + 2)
    size = free_durations + free_params + law_params + phases * points * n
    # Control-continuity links (Eq. 23): every phase pair for yaw (6), for pitch all but the pair of
    # gravity turns 4-5 (5); the state links 6 x 9; the problem's equalities: the initial state (9), the
    # fixed 90 deg pitch of phase 1 (1), the final orbit (4) and in scenario 2 the total propellant (1).
    num_eq = defect_rows + (phases - 1) * n + 6 + 5 + 9 + 1 + 4 + (1 if scenario == "2" else 0)
    return size, num_eq


@pytest.mark.parametrize("scenario", ["1", "2"])
@pytest.mark.parametrize(
    ("transcription", "points", "defect_rows"),
    [
        (HermiteSimpson(segments=4), 5, 7 * 4 * 9),
        (HermiteSimpson(segments=4, compressed=False), 9, 7 * 4 * 18),
        (MultipleShooting(segments=4), 5, 7 * 4 * 9),
    ],
    ids=["hs", "hs-separated", "ms"],
)
def test_vlm1_nlp_sizes(scenario, transcription, points, defect_rows):
    tp = transcribe(vlm1_problem(scenario), transcription)
    size, num_eq = expected_sizes(scenario, points, defect_rows)
    assert tp.layout.size == size
    assert tp.layout.points == (points,) * 7
    assert tp.layout.free_durations == (3, 4, 5)
    assert tp.num_eq == num_eq
    assert tp.num_ineq == 2  # Eq. 22: burnt <= loaded propellant at stage-1 and stage-2 burnout
    assert tp.lower.shape == tp.upper.shape == (size,)
    # The NLP declares its row counts to the solver, and they are its functions' lengths.
    z = jax.ShapeDtypeStruct((size,), jnp.float64)
    assert tp.nlp.sizes == (jax.eval_shape(tp.eq, z).shape[0], jax.eval_shape(tp.ineq, z).shape[0])


@pytest.fixture(scope="module")
def vlm1_guess_and_tight_simulation():
    """The default guess (HS, 4 segments) unpacked, and a Dopri8 re-simulation (rtol 1e-11) of its laws."""
    tp, z = nc.vlm1("1", "hs")
    traj = tp.unpack(z)
    taus = tuple(jnp.asarray(tp.method.point_taus(s)) for s in tp.layout.segments)
    hist, ok = simulate_phases(
        tp.problem,
        traj.durations,
        traj.law_params,
        traj.p,
        tp.problem.x0,
        taus,
        rtol=1e-11,
        atol=1e-12,
        solver=diffrax.Dopri8(),
        max_steps=100_000,
    )
    return tp, traj, hist, np.asarray(ok)


def test_vlm1_guess_reproduces_the_forward_simulation(vlm1_guess_and_tight_simulation):
    # The guess is a Tsit5 simulation with rtol 1e-9, atol 1e-11 on scaled states; its global error over
    # the ~470 s flight is a few hundred times the local tolerance at most, so its mesh states must agree
    # with the Dopri8 (rtol 1e-11) re-simulation to 1e-6 in scaled units (6 m in radius, 8 mm/s, 0.03 kg).
    tp, traj, hist, ok = vlm1_guess_and_tight_simulation
    assert ok.all()
    scale = np.asarray(tp.problem.state_scale)
    worst = 0.0
    for ph, h in zip(traj.phases, hist, strict=True):
        np.testing.assert_allclose(np.asarray(ph.t), np.asarray(h.t), rtol=0, atol=1e-9)
        worst = max(worst, float(np.abs((np.asarray(ph.x) - np.asarray(h.x)) / scale).max()))
    print("VLM-1 guess vs Dopri8, max scaled state difference", worst)
    assert worst < 1e-6
    # The guess starts on the pad and flies out of the atmosphere by the end of the stage-2 burn.
    np.testing.assert_allclose(np.asarray(traj.phases[0].x[0]), np.asarray(tp.problem.x0), rtol=0, atol=1e-9)
    radius = float(tp.problem.phases[0].dynamics.earth.radius)
    altitude = float(traj.phases[4].x[-1, 0]) - radius
    print(f"VLM-1 guess: altitude at stage-2 burnout {altitude / 1e3:.1f} km")
    assert altitude > 80e3
    # The multiple-shooting transcription builds the same guess (same mesh points, same simulation).
    tp_ms = transcribe(tp.problem, MultipleShooting(segments=nc.VLM1_SEGMENTS))
    np.testing.assert_allclose(
        np.asarray(tp_ms.guess()), np.asarray(nc.vlm1("1", "hs")[1]), rtol=0, atol=1e-12
    )


def test_vlm1_integration_agrees_with_scipy_dop853(vlm1_guess_and_tight_simulation):
    # Phases 1-5 (lift-off to stage-2 burnout: thrust, drag through Mach 1, the gravity turn, staging)
    # integrated by scipy's DOP853 with rtol = atol = 1e-12 on scaled states, with the control laws
    # written out here; each phase starts from the library's state at its start, so the per-phase end
    # states compare two integrators only. Both are tight (1e-11 and 1e-12 local tolerances), so their
    # ends agree to ~1e-9 scaled; 1e-8 (6 cm, 8e-5 m/s) is the bound.
    tp, traj, hist, _ = vlm1_guess_and_tight_simulation
    prob = tp.problem
    scale = np.asarray(prob.state_scale)
    p = {k: jnp.asarray(v) for k, v in traj.p.items()}
    rhs = jax.jit(lambda dyn, t, x, u, p: dyn(t, x, u, p))
    angle = jax.jit(lambda law, t, x, p: law.angle(t, x, p))
    worst = 0.0
    for i in range(5):
        ph, h = prob.phases[i], hist[i]
        t_start, duration = float(h.t[0]), float(traj.durations[i])
        params = [np.asarray(a) for a in traj.law_params[i]]

        def f(t, y, ph=ph, params=params, t_start=t_start, duration=duration):
            x = y * scale
            tau = (t - t_start) / duration
            u = []
            for law, a in zip(ph.controls, params, strict=True):
                if isinstance(law, Constant):
                    u.append(a[0])
                elif isinstance(law, Linear):
                    u.append(a[0] + (a[1] - a[0]) * tau)
                else:
                    u.append(float(angle(law, t, x, p)))
            return np.asarray(rhs(ph.dynamics, t, x, np.asarray(u), p)) / scale

        y0 = np.asarray(h.x[0]) / scale
        sol = solve_ivp(f, (t_start, t_start + duration), y0, method="DOP853", rtol=1e-12, atol=1e-12)
        assert sol.success
        worst = max(worst, float(np.abs(sol.y[:, -1] - np.asarray(h.x[-1]) / scale).max()))
    print("VLM-1 phases 1-5, Dopri8 vs scipy DOP853, max scaled end-state difference", worst)
    assert worst < 1e-8


# -- simulate() on an optimum ---------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["hs", "ms"])
def test_simulate_reproduces_the_brachistochrone_optimum(kind):
    # The SLSQP optimum (20 segments) re-flown by simulate (Dopri8, rtol 1e-11) from its initial state
    # under its piecewise-linear control. Hermite-Simpson's state error is O(h^4): with h = T / 20 and
    # states of size 10, (1/20)^4 * 10 ~ 6e-4, so 1e-3 bounds the end-state error (multiple shooting,
    # Tsit5 with 4 substeps per segment, is far more accurate). The end conditions then hold on the
    # re-simulation to the same level.
    tp, result = nc.brachistochrone_slsqp(kind)
    traj = tp.unpack(jnp.asarray(result.x))
    res = simulate(brachistochrone_problem(), traj)
    err = float(jnp.abs(res.end_state_error).max())
    print(f"brachistochrone {kind}: re-simulated minus transcribed end state {err:.2e}")
    assert bool(jnp.all(res.integrated))
    assert err < 1e-3
    assert float(jnp.abs(res.equality).max()) < 1e-3
    np.testing.assert_allclose(np.asarray(res.phases[0].t[-1]), float(traj.durations[0]), rtol=1e-12)


class _FastOscillator(eqx.Module):
    """x'' = -omega^2 x with omega = 2000 rad/s: a 10 s phase takes thousands of periods."""

    def __call__(self, t, x, u, p):
        return jnp.stack([x[1], -(2000.0**2) * x[0]])


def test_a_guess_that_does_not_integrate_is_reported():
    # About 3 200 periods in 10 s: far more than MAX_STEPS Dopri8 steps at the guess's tolerance. The
    # guess is still returned (finite), but not silently: the warning names the phase.
    phase = Phase("ringing", _FastOscillator(), (Constant(guess=0.0),), duration=10.0)
    problem = Problem((phase,), ("x", "v"), ("u",), x0=jnp.array([1.0, 0.0]), objective=lambda b: b.t_end[0])
    tp = transcribe(problem, HermiteSimpson(segments=4))
    with pytest.warns(RuntimeWarning, match=r"did not integrate phase\(s\) \['ringing'\]"):
        tp.guess()
    # The same limit reaches the re-simulation as its `integrated` flags.
    hist, ok = simulate_phases(problem, [10.0], [[np.zeros(1)]], {}, problem.x0, (np.linspace(0, 1, 3),))
    assert not bool(np.asarray(ok)[0])


# -- control laws evaluated by group --------------------------------------------------------------


class _Gain(AbstractControlLaw):
    """A law of the user's own with data (an array) and no `for_value`: u = gain * x[0] + params[0]."""

    nodal: ClassVar[bool] = False
    gain: jax.Array

    def num_params(self, nodes):
        return 1

    def initial_params(self, nodes):
        return np.zeros(1)

    def param_bounds(self, nodes):
        return np.full(1, -np.inf), np.full(1, np.inf)

    def columns(self, nodes, start, end):
        return np.arange(1)

    def value(self, params, tau, t, x, p):
        return self.gain * x[0] + params[0]


class _Offset(Constant):
    """A subclass of a built-in law whose `value` reads its guess: it must not share with other guesses."""

    def value(self, params, tau, t, x, p):
        return params[0] + self.guess


def test_a_subclass_of_a_built_in_law_keeps_its_own_fields():
    from stagejax.problem._controls import control_groups

    law = _Offset(1.0)
    assert law.for_value() is law
    phases = (
        Phase("a", Brachistochrone(), (_Offset(1.0),), 1.0),
        Phase("b", Brachistochrone(), (_Offset(2.0),), 1.0),
    )
    problem = Problem(
        phases, ("x", "y", "v"), ("u",), x0=jnp.array([0.0, 10.0, 0.0]), objective=lambda b: b.t_end[-1]
    )
    assert len(control_groups(problem, [[np.zeros(1)], [np.zeros(1)]])) == 2


def _mixed_problem():
    # Four phases, two controls: laws alike in structure but with other guesses, bounds and data, and Free
    # laws on meshes of different sizes (their parameters differ in shape, so they do not share).
    dyn = Brachistochrone()
    angle = lambda t, x, p: 0.1 * x[2] + p["g"]  # noqa: E731
    phases = (
        Phase("a", dyn, (Constant(0.3, lower=-1.0), Linear(0.1, 0.2)), duration=1.0),
        Phase("b", dyn, (Linear(0.5, 0.7, upper=3.0), _Gain(jnp.asarray(2.0))), duration=1.0),
        Phase("c", dyn, (GravityTurn(angle=angle), Constant(-0.2)), duration=1.0),
        Phase("d", dyn, (Free(guess=0.4), _Gain(jnp.asarray(-3.0))), duration=1.0),
    )
    return Problem(
        phases=phases,
        state_names=("x", "y", "v"),
        control_names=("u", "w"),
        x0=jnp.array([0.0, 10.0, 0.0]),
        objective=lambda b: b.t_end[-1],
        parameters=(Parameter("g", 9.8, free=False),),
    )


def test_grouped_control_laws_equal_each_law_on_its_own():
    from stagejax.problem._controls import control_groups, controls_at_points, controls_of_phase

    problem = _mixed_problem()
    rng = np.random.default_rng(3)
    law_params = [
        [np.asarray(rng.normal(size=law.num_params(k)), dtype=float) for law in ph.controls]
        for ph, k in zip(problem.phases, (5, 5, 5, 7), strict=True)
    ]
    sizes = (3, 6, 1, 4)  # unequal point counts: the members are padded inside the group's call
    taus = [np.sort(rng.uniform(size=k)) for k in sizes]
    ts = [rng.uniform(size=k) for k in sizes]
    xs = [rng.normal(size=(k, 3)) for k in sizes]
    p = {"g": 0.5}
    groups = control_groups(problem, law_params)
    # Constant (a, c), Linear (a, b), the gravity turn, the Free law, and _Gain twice: its data are
    # arrays, stacked in one group.
    assert sorted(sorted(g) for g in groups) == [
        [(0, 0), (2, 1)],
        [(0, 1), (1, 0)],
        [(1, 1), (3, 1)],
        [(2, 0)],
        [(3, 0)],
    ]
    us = eqx.filter_jit(controls_at_points)(problem, law_params, taus, ts, xs, p)
    at_phase = jax.jit(lambda i, tau, t, x: controls_of_phase(problem, law_params, p)(i, tau, t, x))
    for i, ph in enumerate(problem.phases):
        want = np.array(
            [
                [
                    float(law.value(jnp.asarray(law_params[i][c]), taus[i][k], ts[i][k], xs[i][k], p))
                    for c, law in enumerate(ph.controls)
                ]
                for k in range(sizes[i])
            ]
        )
        np.testing.assert_allclose(np.asarray(us[i]), want, rtol=1e-14, atol=1e-14)
        for k in range(sizes[i]):
            got = np.asarray(at_phase(i, taus[i][k], ts[i][k], xs[i][k]))
            np.testing.assert_allclose(got, want[k], rtol=1e-14, atol=1e-14)
