"""Solvers for the Gram matrix A_F A_F^T of the free Jacobian columns: dense and structured Cholesky.

A Gram solver is a strategy in the manner of lineax: `init` factorises the Jacobi-scaled matrix plus a
ridge, `compute` solves with that factorisation. `factorize` wraps either in the scaling to unit diagonal
(equivalent to normalising the rows of A, which lowers its condition number, docs/solver.md), the retry
with a stronger ridge, and a rank-one update for a released column (`GramFactor`).
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, PyTree

from ._gram import GramStructure, augment, factor_blocks
from ._jacobian import BlockJacobian, dense, free_row_norms, gather_blocks
from ._linalg import cho_solve, cholesky
from ._nlp import NLP

__all__ = ["AbstractGram", "DenseGram", "GramFactor", "StructuredGram", "factorize"]


class AbstractGram(eqx.Module):
    """How ESGRA factorises and solves with M = D A_F A_F^T D + ridge I (D scales M to unit diagonal)."""

    @abc.abstractmethod
    def structure(self, nlp: NLP, num_eq: int, num_ineq: int) -> GramStructure | None:
        """The block structure of the slack-augmented Jacobian this solver uses, or None (dense).

        Arguments:
            nlp: the problem (its `structure`, when it supplies one).
            num_eq, num_ineq: the numbers of equality and inequality rows.

        Returns:
            A `GramStructure`, or None when the solver factorises densely.
        """

    @abc.abstractmethod
    def init(self, jac: Array, free: Array, scale: Array, ridge, structure: GramStructure | None) -> PyTree:
        """The factorisation of M.

        Arguments:
            jac: (m, N) the Jacobian A: a dense array, or a `BlockJacobian` when `structure` is given.
            free: (N,) mask of the free columns (A_F: the held columns zeroed).
            scale: (m,) the diagonal of D.
            ridge: the ridge added to the unit diagonal.
            structure: what `structure` returned.

        Returns:
            The factorisation (a PyTree of arrays), the `state` of `compute`.
        """

    @abc.abstractmethod
    def compute(self, state: PyTree, b: Array) -> Array:
        """M^{-1} b for b of shape (m, q).

        Arguments:
            state: a factorisation from `init`.
            b: (m, q) right-hand sides.

        Returns:
            (m, q) the solutions.
        """


def _with_ridge_retry(factor, finite, ridge):
    """factor(ridge), or factor(sqrt(ridge)) when that is not finite.

    A numerically singular Gram matrix can still break the factorisation with the first ridge. This is a
    loop of at most two passes rather than a cond, so that the program holds one factorisation.
    """

    def attempt(c):
        k, _ = c
        return k + 1, factor(jnp.where(k == 0, ridge, np.sqrt(ridge)))

    shapes = jax.eval_shape(factor, ridge)
    start = (jnp.asarray(0), jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes))
    _, base = lax.while_loop(lambda c: (c[0] == 0) | ((c[0] == 1) & ~finite(c[1])), attempt, start)
    return base


class _DenseFactor(eqx.Module):
    """The lower Cholesky factor of a dense SPD matrix."""

    chol: Array


class DenseGram(AbstractGram):
    """Dense Cholesky of M: O(m^3), for any Jacobian."""

    def structure(self, nlp: NLP, num_eq: int, num_ineq: int) -> GramStructure | None:
        return None

    def init(self, jac, free, scale, ridge, structure=None) -> _DenseFactor:
        af = dense(jac) * free[None, :]
        gram = af @ af.T
        scaled = scale[:, None] * gram * scale[None, :]
        eye = jnp.eye(af.shape[0], dtype=af.dtype)
        return _with_ridge_retry(
            lambda r: _DenseFactor(cholesky(scaled + r * eye)), lambda f: jnp.all(jnp.isfinite(f.chol)), ridge
        )

    def compute(self, state: _DenseFactor, b):
        return cho_solve(state.chol, b)


class StructuredGram(AbstractGram):
    """Factorisation of M by the block structure that the NLP supplies (`NLP.structure`: block-tridiagonal
    defect rows, a few global columns, a short border of other rows; stagejax.nlp._gram), O(m) instead of
    O(m^3) with the same linear algebra; a dense Cholesky when the NLP supplies no structure."""

    def structure(self, nlp: NLP, num_eq: int, num_ineq: int) -> GramStructure | None:
        if nlp.structure is None or num_eq == 0:
            return None
        return augment(nlp.structure, num_eq, num_ineq)

    def init(self, jac, free, scale, ridge, structure):
        def finite(f):
            parts = (f.Li, f.c_chol, f.s_chol)
            return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in parts]))

        # The scaling and the mask apply to the blocks only: no scaled m x N copy.
        blocks = jac if isinstance(jac, BlockJacobian) else gather_blocks(jac, structure)

        def factor(r):
            parts = (blocks.own, blocks.prev, blocks.glob, blocks.border)
            return factor_blocks(*parts, blocks.shape, structure, r, scale, free)

        return _with_ridge_retry(factor, finite, ridge)

    def compute(self, state, b):
        return state.solve(b)


class GramFactor(eqx.Module):
    """Solver for (A_F A_F^T + a a^T) y = b from one factorisation (Sherman-Morrison for a a^T)."""

    gram: AbstractGram = eqx.field(static=True)
    base: PyTree
    scale: Array
    v: Array
    u: Array
    denom: Array

    def solve(self, b):
        """M^{-1} b for b of shape (m,) or (m, q)."""
        if b.shape[0] == 0:
            return b
        vector = b.ndim == 1
        b = b[:, None] if vector else b
        y = self.gram.compute(self.base, self.scale[:, None] * b)
        y = y - self.u[:, None] * ((self.v @ y) / self.denom)[None, :]
        y = self.scale[:, None] * y
        return y[:, 0] if vector else y

    def add_column_solve(self, a, b):
        """(factor of M + a a^T, its solve of b), with one solve of this factorisation for both (valid on a
        factor without an update)."""
        if a.shape[0] == 0:
            return self, b
        v = self.scale * a
        both = self.gram.compute(self.base, jnp.stack([v, self.scale * b], axis=1))
        u, y = both[:, 0], both[:, 1]
        updated = GramFactor(self.gram, self.base, self.scale, v, u, 1.0 + jnp.dot(v, u))
        return updated, self.scale * (y - u * (jnp.dot(v, y) / updated.denom))


def factorize(jac, free, ridge, gram: AbstractGram, structure: GramStructure | None = None) -> GramFactor:
    """Factor of A_F A_F^T, A_F being the Jacobian columns of the free variables.

    Arguments:
        jac: (m, N) the Jacobian (dense, or a `BlockJacobian`).
        free: (N,) mask of the free variables.
        ridge: the ridge added to the unit-diagonal matrix.
        gram: the Gram solver.
        structure: `gram.structure(...)` of this Jacobian.

    Returns:
        A `GramFactor` without a rank-one update.
    """
    m = jac.shape[0]
    dtype = jac.dtype
    if m == 0:
        e = jnp.zeros((0,), dtype)
        return GramFactor(DenseGram(), _DenseFactor(jnp.zeros((0, 0), dtype)), e, e, e, jnp.ones((), dtype))
    diag = free_row_norms(jac, free)
    # A row whose free columns are all zero (every variable in it held) keeps scale 1 and then only the
    # ridge on its diagonal: its correction is irrelevant since A_F^T sigma has no entry from that row.
    scale = jnp.where(diag > 0, 1.0 / jnp.sqrt(jnp.where(diag > 0, diag, 1.0)), 1.0)
    base = gram.init(jac, free, scale, ridge, structure)
    zero = jnp.zeros((m,), dtype)
    return GramFactor(gram, base, scale, zero, zero, jnp.ones((), dtype))
