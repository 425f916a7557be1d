"""The nonlinear program container that transcriptions build and solvers consume."""

from collections.abc import Callable

import equinox as eqx
from jaxtyping import Array

from ._gram import GramStructure

__all__ = ["NLP"]


class NLP(eqx.Module):
    """A smooth nonlinear program: minimise f(x) subject to c(x) = 0, d(x) <= 0, lower <= x <= upper.

    The callables are stored as PyTree fields: a plain function is static (a new function object
    recompiles), while an `eqx.Module` with `__call__` or an `eqx.Partial` keeps its array parameters as
    leaves, so new parameter values reuse the compiled solve and can be vmapped over.

    Arguments:
        objective: f, (n,) -> scalar.
        eq: c, (n,) -> (m_e,) equality constraints c(x) = 0, or None.
        ineq: d, (n,) -> (m_i,) inequality constraints d(x) <= 0, or None.
        lower: (n,) lower bounds (may hold -inf), or None for none.
        upper: (n,) upper bounds (may hold +inf), or None for none.
        eq_jac: optional (n,) -> (m_e, n) dense Jacobian of `eq` (e.g. assembled by a transcription);
            when None the solver uses `jax.jacfwd(eq)`.
        ineq_jac: optional (n,) -> (m_i, n) dense Jacobian of `ineq`; when None, `jax.jacfwd(ineq)`.
        structure: optional `GramStructure` of the equality Jacobian (block-tridiagonal rows, global
            columns, border rows), which lets ESGRA factorise A A^T in O(m); a transcription supplies it.
        jac_entries: optional x -> (function of index arrays (r, c) -> the entries of the Jacobian of
            (eq, ineq), rows of eq then of ineq), with which ESGRA gathers the blocks of `structure`
            without forming the dense Jacobian; when None it gathers them from `eq_jac` and `ineq_jac`.
            It must agree with them.
        scale: optional reference magnitudes of the variables, (n,) or one for all: the solver then works
            in y = x / scale (bounds, steps, the quasi-Newton metric and Q are those of y), and it also
            scales down every constraint row and the objective whose gradient in y at the guess exceeds
            100 (to 100, as IPOPT's gradient-based scaling). It returns x, the objective, the multipliers
            and the violation in the NLP's own units; P, Q and the history are the scaled problem's,
            where eps_P and eps_Q apply. None (the default): the NLP is solved as given. (Transcribed
            problems scale themselves through their state scale, `stagejax.minimize_transcribed`.)
        sizes: optional (m_e, m_i), the lengths of `eq` and `ineq`, when the builder knows them (a
            transcription does): `minimize` then takes them as given instead of tracing `eq` and `ineq`
            once more to find them (a shape evaluation of a whole transcription's constraints). They must
            be right; None (the default) finds them, with clear errors for functions of the wrong shape.
    """

    objective: Callable[[Array], Array]
    eq: Callable[[Array], Array] | None = None
    ineq: Callable[[Array], Array] | None = None
    lower: Array | None = None
    upper: Array | None = None
    eq_jac: Callable[[Array], Array] | None = None
    ineq_jac: Callable[[Array], Array] | None = None
    structure: GramStructure | None = None
    jac_entries: Callable[[Array], Callable[[Array, Array], Array]] | None = None
    scale: Array | None = None
    sizes: tuple[int, int] | None = eqx.field(static=True, default=None)
