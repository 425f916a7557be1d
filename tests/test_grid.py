"""The transcription's index maps and the columns the control laws declare.

References: the decision vector and row blocks of the two-phase reference problem written out by hand,
the shapes of the NLP functions themselves (shape evaluation, nothing compiled), and the derivatives of
each law's value with respect to its parameters (a law's declared columns must hold every nonzero).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.reference_problems import two_phase_problem

from stagejax.problem import Constant, Free, GravityTurn, Linear
from stagejax.transcription import HermiteSimpson, MultipleShooting, transcribe
from stagejax.transcription._colouring import phase_global_columns
from stagejax.transcription._grid import grid

# The two-phase problem: n = 2 states, m = 2 controls. Phase "push" (fixed duration) has Linear (2
# parameters) and Free (one value per node) laws; phase "glide" (free duration) GravityTurn (none) and
# Constant (1). One free parameter (c; k is fixed). Both channels are linked across the junction.
N_STATES = 2


def _hand_layout(segments, points):
    # z: [glide duration | c | push Linear (2) | push Free (s0 + 1) | glide Constant (1) | states].
    s0, s1 = segments
    free0 = 2 + 2
    constant1 = free0 + s0 + 1
    states0 = constant1 + 1
    states1 = states0 + points[0] * N_STATES
    size = states1 + points[1] * N_STATES
    laws = (((2, 2), (free0, s0 + 1)), ((constant1, 0), (constant1, 1)))
    return laws, ((states0, points[0] * N_STATES), (states1, points[1] * N_STATES)), size


@pytest.mark.parametrize(
    "method, points, rows_per_segment",
    [
        (HermiteSimpson(segments=(3, 2)), (4, 3), N_STATES),
        (HermiteSimpson(segments=(3, 2), compressed=False), (7, 5), 2 * N_STATES),
        (MultipleShooting(segments=(3, 2)), (4, 3), N_STATES),
    ],
)
def test_index_maps_of_a_two_phase_problem_by_hand(method, points, rows_per_segment):
    prob = two_phase_problem()
    g = grid(prob, method)
    lay = g.layout
    laws, states, size = _hand_layout((3, 2), points)
    assert lay.free_durations == (1,) and lay.durations == (0, 1)
    assert lay.free_parameters == ("c",) and lay.parameters == (1, 1)
    assert lay.laws == laws
    assert lay.states == states
    assert lay.size == size
    assert lay.points == points
    # eq: defects (3 + 2 segments), continuity (n rows), 2 control links, the problem's 3 equalities;
    # ineq: the problem's 2 inequalities; no path rows.
    r = rows_per_segment
    assert g.defects == ((0, 3 * r), (3 * r, 2 * r))
    assert g.path is None
    assert g.continuity == (5 * r, N_STATES)
    assert g.control_links == (5 * r + N_STATES, 2)
    assert g.equalities == (5 * r + N_STATES + 2, 3)
    assert g.num_eq == 5 * r + N_STATES + 5
    assert g.inequalities == (0, 2) and g.num_ineq == 2
    # The NLP functions themselves have these lengths.
    tp = transcribe(prob, method)
    z = jax.ShapeDtypeStruct((lay.size,), jnp.float64)
    assert jax.eval_shape(tp.defect_eq, z).shape == (5 * r,)
    assert jax.eval_shape(tp.eq, z).shape == (g.num_eq,)
    assert jax.eval_shape(tp.ineq, z).shape == (g.num_ineq,)
    assert (tp.num_eq, tp.num_ineq) == (g.num_eq, g.num_ineq)
    assert tp.lower.shape == tp.upper.shape == (lay.size,)


def test_defect_rows_read_the_columns_of_their_segment():
    # Compressed Hermite-Simpson on (3, 2) segments (layout above): segment 1 of "push" reads the
    # duration and c (0, 1), the Linear law (2, 3), the Free values at its two nodes (5, 6) and state
    # points 1 and 2 (11 ... 14); segment 0 of "glide" reads 0, 1, the Constant (8) and its points 0 and 1.
    tp = transcribe(two_phase_problem(), HermiteSimpson(segments=(3, 2)))
    pattern = np.asarray(tp.eq_pattern.pattern)
    assert np.flatnonzero(pattern[2]).tolist() == [0, 1, 2, 3, 5, 6, 11, 12, 13, 14]
    assert np.flatnonzero(pattern[6]).tolist() == [0, 1, 8, 17, 18, 19, 20]
    # The boundary rows read the global columns, every Linear and Constant parameter, the Free law's end
    # values and the end points of both phases.
    assert np.asarray(tp.boundary_cols).tolist() == [0, 1, 2, 3, 4, 7, 8, 9, 10, 15, 16, 17, 18, 21, 22]
    # The Gram structure holds out the global columns and those of the laws that are not nodal (on a
    # mesh fine enough for blocks: 12 segments per phase, Free with 13 values, the Constant at 17).
    g = grid(two_phase_problem(), HermiteSimpson(segments=(3, 2)))
    assert [phase_global_columns(two_phase_problem(), g, i) for i in range(2)] == [[2, 3], [8]]
    fine = transcribe(two_phase_problem(), HermiteSimpson(segments=12))
    assert np.asarray(fine.structure.global_cols).tolist() == [0, 1, 2, 3, 17]


LAWS = [
    Constant(0.3),
    Linear(0.2, -0.1),
    GravityTurn(angle=lambda t, x, p: 0.1 * x[0]),
    Free(guess=0.1),
    Free(guess=0.1, midpoints=True),
]


@pytest.mark.parametrize(
    "law", LAWS, ids=lambda law: type(law).__name__ + ("-mid" if getattr(law, "midpoints", 0) else "")
)
def test_declared_columns_hold_every_nonzero_derivative(law):
    nodes = 6
    k = law.num_params(nodes)
    params = jnp.asarray(np.random.default_rng(0).uniform(-1.0, 1.0, k))
    x = jnp.asarray([0.4, -0.2])
    grad = jax.grad(lambda a, tau: law.value(a, tau, 0.0, x, {}))
    spans = [(0.0, 0.0), (1.0, 1.0), (0.4, 0.6), (0.5, 0.5), (0.0, 0.2), (0.13, 0.37)]
    for start, end in spans:
        cols = law.columns(nodes, start, end)
        assert np.all(np.diff(cols) > 0) and np.all((cols >= 0) & (cols < k))
        for tau in np.linspace(start, end, 7):
            nonzero = np.flatnonzero(np.asarray(grad(params, tau)) != 0.0)
            assert set(nonzero.tolist()) <= set(cols.tolist()), (start, end, tau)


def test_free_law_columns_are_its_values_around_the_span():
    # 6 nodes, 5 segments: segment 2 spans tau in [0.4, 0.6], nodes 2 and 3 (and, with midpoints, the
    # 11 values' 4, 5, 6); a point between nodes reads the two around it, a node only itself.
    law, mid = Free(), Free(midpoints=True)
    assert law.nodal and mid.nodal
    assert not any(other.nodal for other in LAWS[:3])
    assert law.columns(6, 0.4, 0.6).tolist() == [2, 3]
    assert mid.columns(6, 0.4, 0.6).tolist() == [4, 5, 6]
    assert law.columns(6, 0.5, 0.5).tolist() == [2, 3]
    assert law.columns(6, 0.4, 0.4).tolist() == [2]
    assert mid.columns(6, 0.5, 0.5).tolist() == [5]
    assert law.columns(6, 0.0, 1.0).tolist() == list(range(6))
    assert Linear(0.0, 1.0).columns(6, 0.5, 0.5).tolist() == [0, 1]
    assert GravityTurn().columns(6, 0.0, 1.0).tolist() == []


class _OffByOne(Constant):
    """A Constant whose declared columns point past its one parameter."""

    def columns(self, nodes, start, end):
        return np.array([1])


def test_a_law_declaring_columns_outside_its_parameters_is_refused():
    prob = two_phase_problem()
    glide = prob.phases[1]
    prob = prob.replace_phase(glide.name, controls=(glide.controls[0], _OffByOne(0.05)))
    with pytest.raises(ValueError, match=r"phase 'glide', control 1: _OffByOne.columns.*outside the law's 1"):
        transcribe(prob, HermiteSimpson(segments=3))
