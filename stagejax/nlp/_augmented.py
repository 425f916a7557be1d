"""The slack-augmented problem in z = (x, s): min f(x) s.t. g(z) = (c(x), d(x) + s) = 0, lb <= z <= ub."""

import jax
import jax.numpy as jnp

from ._gram_solver import AbstractGram, DenseGram, StructuredGram
from ._jacobian import blocks_from_entries, gather_blocks
from ._nlp import NLP

__all__ = ["Augmented", "violation"]


class Augmented:
    """Closures over an NLP in the augmented variable z = (x, s); built inside the trace.

    Arguments:
        nlp: the problem.
        n, me, mi: the numbers of variables, equalities and inequalities.
        dtype: the floating dtype of the solve.
        gram: the Gram solver (default `StructuredGram()`); one that uses a block structure the NLP
            does not supply is replaced by the dense one.
        shift: optional (me + mi,) values subtracted from the constraint rows (c, d): the problem then asks
            for c(x) = shift_c and d(x) <= shift_d (the continuation's moved targets, `_continuation.py`).
    """

    def __init__(
        self, nlp: NLP, n: int, me: int, mi: int, dtype, gram: AbstractGram | None = None, shift=None
    ):
        self.n, self.me, self.mi, self.dtype = n, me, mi, dtype
        self.nlp = nlp
        gram = StructuredGram() if gram is None else gram
        self.structure = gram.structure(nlp, me, mi)
        self.gram = gram if self.structure is not None else DenseGram()
        self.shift = shift

    def shifted(self, shift) -> "Augmented":
        """The same problem with the constraint rows shifted by `shift` (the Jacobian is the same)."""
        return Augmented(self.nlp, self.n, self.me, self.mi, self.dtype, self.gram, shift)

    def x_of(self, z):
        return z[: self.n]

    def objective(self, z):
        return jnp.asarray(self.nlp.objective(self.x_of(z)), self.dtype)

    def eq(self, x):
        if self.me == 0:
            return jnp.zeros((0,), self.dtype)
        c = jnp.asarray(self.nlp.eq(x), self.dtype)
        return c if self.shift is None else c - self.shift[: self.me]

    def ineq(self, x):
        if self.mi == 0:
            return jnp.zeros((0,), self.dtype)
        d = jnp.asarray(self.nlp.ineq(x), self.dtype)
        return d if self.shift is None else d - self.shift[self.me :]

    def constraints(self, z):
        x = self.x_of(z)
        return jnp.concatenate([self.eq(x), self.ineq(x) + z[self.n :]])

    def gradient(self, z):
        return jax.grad(self.objective)(z)

    def jacobian(self, z):
        """The Jacobian of `constraints` at z: a `BlockJacobian` when the Gram solver uses a block
        structure (the entries it says may be nonzero), else dense (m, N)."""
        if self.structure is None:
            return self.dense_jacobian(z)
        if self.nlp.jac_entries is None:
            return gather_blocks(self.dense_jacobian(z), self.structure)
        n, me, mi = self.n, self.me, self.mi
        m, N = me + mi, n + mi
        get = self.nlp.jac_entries(self.x_of(z))

        def entry(r, c):
            # Rows of (c, d) on the columns of x from the NLP; the slack block is the identity.
            value = get(jnp.clip(r, 0, m - 1), jnp.clip(c, 0, n - 1)).astype(self.dtype)
            slack = (r >= me) & (c >= n) & (c - n == r - me)
            return jnp.where((r < m) & (c < n), value, jnp.where((r < m) & (c < N) & slack, 1.0, 0.0))

        return blocks_from_entries(entry, self.structure, (m, N))

    def dense_jacobian(self, z):
        """The Jacobian of `constraints` at z, dense (m, N)."""
        x = self.x_of(z)
        n, me, mi = self.n, self.me, self.mi
        if me == 0:
            je = jnp.zeros((0, n), self.dtype)
        elif self.nlp.eq_jac is not None:
            je = _checked_jacobian("eq_jac", self.nlp.eq_jac(x), (me, n), self.dtype)
        else:
            je = jax.jacfwd(self.eq)(x)
        if mi == 0:
            ji = jnp.zeros((0, n), self.dtype)
        elif self.nlp.ineq_jac is not None:
            ji = _checked_jacobian("ineq_jac", self.nlp.ineq_jac(x), (mi, n), self.dtype)
        else:
            ji = jax.jacfwd(self.ineq)(x)
        top = jnp.concatenate([je, jnp.zeros((me, mi), self.dtype)], axis=1)
        bottom = jnp.concatenate([ji, jnp.eye(mi, dtype=self.dtype)], axis=1)
        return jnp.concatenate([top, bottom], axis=0)


def _checked_jacobian(name: str, jac, shape: tuple[int, int], dtype):
    # Checked where the solve's own trace first meets it (a separate trace for the check alone would cost
    # as much as tracing the Jacobian again).
    if jnp.shape(jac) != shape:
        kind = "m_e" if name == "eq_jac" else "m_i"
        raise ValueError(f"NLP.{name} must return shape ({kind}, n) = {shape}; it returned {jnp.shape(jac)}.")
    return jnp.asarray(jac, dtype)


def violation(fn: Augmented, z, g):
    """max(|c(x)|, max(d(x), 0)) from z and g(z)."""
    c = g[: fn.me]
    d = g[fn.me :] - z[fn.n :]
    return jnp.maximum(jnp.max(jnp.abs(c), initial=0.0), jnp.max(d, initial=0.0))
