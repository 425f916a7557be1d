"""The structured factorisation of A A^T (stagejax.nlp._gram) against the dense Cholesky and numpy.

References: numpy's dense solve of the same matrix, ESGRA's dense factorisation; the structure builder must
refuse a pattern that is not block tridiagonal. The Jacobian's blocks (stagejax.nlp._jacobian), which the
solver holds instead of the dense array, against the dense Jacobian and numpy's products.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax.nlp import ESGRA, minimize
from stagejax.nlp._augmented import Augmented
from stagejax.nlp._gram import gram_structure, structured_gram
from stagejax.nlp._gram_solver import DenseGram, StructuredGram, factorize
from stagejax.nlp._jacobian import (
    BlockJacobian,
    column,
    dense,
    free_row_norms,
    gather_blocks,
    matvec,
    rmatvec,
)
from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_transcription
from stagejax.transcription import transcribe


@pytest.fixture(scope="module", params=["collocation", "shooting"])
def vlm1_jacobian(request):
    tp = transcribe(vlm1_problem("1"), vlm1_transcription(request.param, 4))
    z0 = tp.guess()
    fn = Augmented(tp.nlp, z0.shape[0], tp.num_eq, tp.num_ineq, z0.dtype)
    z = jnp.concatenate([z0, jnp.maximum(-fn.ineq(z0), 0.0)])
    return fn, jax.jit(fn.dense_jacobian)(z)


def test_transcriptions_supply_a_structure(vlm1_jacobian):
    fn, _ = vlm1_jacobian
    s = fn.structure
    assert s is not None
    nb, b = s.banded_rows.shape
    # Every equality and inequality row is either banded or in the border, exactly once.
    m = fn.me + fn.mi
    rows = np.concatenate([np.asarray(s.banded_rows).ravel(), np.asarray(s.border_rows)])
    rows = rows[rows < m]
    assert sorted(rows.tolist()) == list(range(m))


def test_structured_solves_match_dense(vlm1_jacobian):
    fn, jac = vlm1_jacobian
    m = jac.shape[0]
    # Hold a few variables (a state, a global column, a slack) as ESGRA's active set would.
    free = jnp.ones(jac.shape[1], bool).at[jnp.array([3, 40, jac.shape[1] - 1])].set(False)
    structured = factorize(jac, free, 1e-14, StructuredGram(), fn.structure)
    dense = factorize(jac, free, 1e-14, DenseGram())
    af = np.asarray(jac * free)
    scale = np.asarray(structured.scale)
    scaled = scale[:, None] * (af @ af.T) * scale[None, :] + 1e-14 * np.eye(m)
    x = np.random.default_rng(0).standard_normal((m, 3))
    b = (scaled @ x) / scale[:, None]  # so that M^{-1} b = scale * x
    y = np.asarray(structured.solve(jnp.asarray(b)))
    y_dense = np.asarray(dense.solve(jnp.asarray(b)))
    bs = b * scale[:, None]

    def residual(sol):
        return np.linalg.norm(scaled @ (sol / scale[:, None]) - bs) / np.linalg.norm(bs)

    resid, resid_dense = residual(y), residual(y_dense)
    # The dense Cholesky reaches ~3e-16 here; the structured solve ~1e-14 since the phase junctions joined
    # the band (its Woodbury step for the global columns loses about cond(B) eps, cond(B) ~ 3e3 at the
    # guess): far below what ESGRA's corrections and multipliers need, and still checked tightly.
    assert resid_dense < 1e-14
    assert resid < 1e-13
    # The rank-one update (releasing a held variable) through both.
    a = jac[:, 3]
    _, u = structured.add_column_solve(a, jnp.asarray(b[:, 0]))
    _, u_dense = dense.add_column_solve(a, jnp.asarray(b[:, 0]))
    a1 = np.asarray(jac * free.at[3].set(True))
    M1 = a1 @ a1.T + 1e-14 * np.diag(1.0 / scale**2)
    # M1 is nearly singular at the guess (condition ~1e14), so the solutions are compared by residual.
    for sol in (u, u_dense):
        assert np.linalg.norm(M1 @ np.asarray(sol) - b[:, 0]) <= 1e-9 * np.linalg.norm(b[:, 0])


def test_block_jacobian_holds_every_entry_and_its_products_match_numpy(vlm1_jacobian):
    fn, jac = vlm1_jacobian
    blocks = gather_blocks(jac, fn.structure)
    assert isinstance(blocks, BlockJacobian)
    a = np.asarray(jac)
    # Every nonzero of the Jacobian lies in the blocks: put back together they are the Jacobian exactly.
    np.testing.assert_array_equal(np.asarray(dense(blocks)), a)
    # ... and they are a part of it: on this 4-segment mesh the border rows, held whole, are most of the
    # blocks (28 % of the dense entries); the share falls with the mesh (7 % at 20 segments).
    held = sum(x.size for x in (blocks.own, blocks.prev, blocks.glob, blocks.border))
    assert held < 0.4 * a.size, (held, a.size)
    rng = np.random.default_rng(1)
    m, N = a.shape
    v, y = rng.standard_normal((N, 3)), rng.standard_normal((m, 3))
    scale = np.abs(a).max()
    # Sums of at most N products of O(scale) terms: round-off well below 1e-12 of scale * |v|.
    np.testing.assert_allclose(
        np.asarray(matvec(blocks, jnp.asarray(v))), a @ v, rtol=0, atol=1e-12 * scale * N
    )
    np.testing.assert_allclose(
        np.asarray(rmatvec(blocks, jnp.asarray(y))), a.T @ y, rtol=0, atol=1e-12 * scale * m
    )
    np.testing.assert_allclose(
        np.asarray(rmatvec(blocks, jnp.asarray(y[:, 0]))), a.T @ y[:, 0], rtol=0, atol=1e-12 * scale * m
    )
    for j in (0, 40, N - 1):
        np.testing.assert_array_equal(np.asarray(column(blocks, j)), a[:, j])
    free = jnp.ones(N, bool).at[jnp.array([3, 40, N - 1])].set(False)
    np.testing.assert_allclose(
        np.asarray(free_row_norms(blocks, free)), (a * np.asarray(free)) ** 2 @ np.ones(N), rtol=1e-13
    )
    # The factorisation from the blocks is the one from the dense Jacobian, to round-off.
    b = jnp.asarray(rng.standard_normal(m))
    from_blocks = factorize(blocks, free, 1e-14, StructuredGram(), fn.structure).solve(b)
    from_dense = factorize(jac, free, 1e-14, StructuredGram(), fn.structure).solve(b)
    np.testing.assert_allclose(
        np.asarray(from_blocks), np.asarray(from_dense), rtol=0, atol=1e-9 * float(jnp.abs(from_dense).max())
    )


def test_non_tridiagonal_pattern_is_refused():
    # Row 0 and row 8 share column 0 but fall in blocks two apart: no block-tridiagonal structure.
    rows = [np.array([0, 1])] + [np.array([i, i + 1]) for i in range(1, 8)] + [np.array([0, 9])]
    assert gram_structure(rows, [1] * 9, 12, 10, np.array([], int), target_block=1) is None
    # The same rows without the long-range coupling are accepted.
    rows[-1] = np.array([8, 9])
    s = gram_structure(rows, [1] * 9, 12, 10, np.array([], int), target_block=1)
    assert s is not None and s.banded_rows.shape == (9, 1)


def test_structured_and_dense_esgra_agree():
    tp = transcribe(vlm1_problem("nominal"), vlm1_transcription("collocation", 4))
    z0 = tp.guess()
    a = minimize(tp.nlp, z0, solver=ESGRA(eps_q=1e-8))
    b = minimize(tp.nlp, z0, solver=ESGRA(eps_q=1e-8, gram=DenseGram()))
    assert bool(a.success) and bool(b.success)
    np.testing.assert_allclose(float(a.objective), float(b.objective), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), atol=1e-6)


@pytest.mark.parametrize("num_rows", [12, 9], ids=["border", "no-border"])
@pytest.mark.parametrize("glob", [[], [10, 11]], ids=["no-globals", "globals"])
def test_small_patterns_against_numpy(num_rows, glob):
    # A chain of 9 rows (row i on columns i, i + 1, plus the global columns), then dense border rows.
    rng = np.random.default_rng(1)
    N = 15
    rows = [np.array([i, i + 1, *glob]) for i in range(9)]
    s = gram_structure(rows, [1] * 9, num_rows, N, np.array(glob, int), target_block=1)
    assert s is not None
    A = np.zeros((num_rows, N))
    for i, c in enumerate(rows):
        A[i, c] = rng.standard_normal(len(c))
    A[9:] = rng.standard_normal((num_rows - 9, N))
    b = rng.standard_normal((num_rows, 2))
    y = np.asarray(structured_gram(jnp.asarray(A), s, 1e-14).solve(jnp.asarray(b)))
    np.testing.assert_allclose(
        y, np.linalg.solve(A @ A.T + 1e-14 * np.eye(num_rows), b), rtol=1e-9, atol=1e-12
    )
