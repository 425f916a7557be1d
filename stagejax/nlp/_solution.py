"""Outcome of an NLP solve: status enumeration, multipliers, per-cycle history and the solution."""

import equinox as eqx
import numpy as np
from jaxtyping import Array

__all__ = ["History", "Multipliers", "Solution", "Status"]


class Status(eqx.Enumeration):
    """Outcome of a solve; each member's value is the message shown to the user.

    Under `jit`/`vmap` a member is an array of integer codes: compare with `sol.status == Status.converged`
    and read the text with `Status[sol.status]` (or `sol.message`) once the solve has returned.
    """

    converged = "converged: P <= eps_P and Q <= eps_Q"
    max_cycles = "maximum number of cycles reached: the point is feasible (P <= eps_P) but Q > eps_Q"
    restoration_failed = (
        "restoration failed: the constraints could not be satisfied from this start; the problem may be "
        "infeasible or the guess too far from a feasible point (improve the guess, or raise "
        "max_initial_restoration_steps)"
    )
    step_failed = (
        "gradient step failed: no step along the descent direction decreased f after restoration "
        "(max_restorations halvings); the point is feasible but Q > eps_Q, usually because eps_Q is below "
        "the round-off of this problem's scaling"
    )
    nonfinite = (
        "non-finite value of f, of its gradient, of the constraints or of their Jacobian at a feasible "
        "point; check the model for overflow or division by zero there"
    )


class Multipliers(eqx.Module):
    """Lagrange multipliers at the returned point.

    Sign convention: grad f + J_eq^T eq + J_ineq^T ineq - lower + upper = 0, with ineq >= 0, lower >= 0 and
    upper >= 0 at a KKT point, each zero where its constraint is inactive.

    Attributes:
        eq: (m_e,) multipliers of c(x) = 0.
        ineq: (m_i,) multipliers of d(x) <= 0 (>= 0 at the optimum, 0 where inactive).
        lower: (n,) multipliers of active lower bounds (>= 0 at the optimum, 0 on free variables).
        upper: (n,) multipliers of active upper bounds (>= 0 at the optimum, 0 on free variables).
    """

    eq: Array
    ineq: Array
    lower: Array
    upper: Array


class History(eqx.Module):
    """Per-cycle record; entry k is the k-th feasible point (k = 0 after the first restoration).

    Arrays have length max_cycles + 1 and are padded with NaN after the last cycle.

    Attributes:
        P: constraint error |g|^2 (equalities and slack-augmented inequalities).
        Q: optimality error |grad f + A^T lambda|^2 on the free variables.
        f: objective value.
        violation: max(|c(x)|, max(d(x), 0)), the largest constraint violation.
        alpha: step size accepted in the cycle that led to the point (NaN at k = 0).
    """

    P: Array
    Q: Array
    f: Array
    violation: Array
    alpha: Array


class Solution(eqx.Module):
    """The result of `minimize`.

    Attributes:
        x: (n,) the returned point.
        objective: f(x).
        success: True when the solve converged.
        status: a `Status` member (an integer code array under jit/vmap).
        iterations: number of gradient cycles performed.
        multipliers: `Multipliers` at x.
        violation: largest constraint violation at x.
        P: constraint error |g|^2 at x.
        Q: optimality error at x.
        history: `History` of P, Q, f and violation per cycle.
        restoration_steps: total number of restoration iterations (all trial steps included).
        jacobian_evaluations: total number of constraint-Jacobian evaluations.
    """

    x: Array
    objective: Array
    success: Array
    status: Status
    iterations: Array
    multipliers: Multipliers
    violation: Array
    P: Array
    Q: Array
    history: History
    restoration_steps: Array
    jacobian_evaluations: Array

    @property
    def message(self) -> str | np.ndarray:
        """The status message (an array of messages for a batch); only outside jit."""
        codes = np.asarray(self.status._value)
        if codes.ndim == 0:
            return Status._index_to_message[int(codes)]
        return np.vectorize(lambda c: Status._index_to_message[int(c)])(codes)

    @property
    def code(self) -> Array:
        """The status as an integer code (index of the member in `Status`)."""
        return self.status._value
