"""Hock-Schittkowski test problems with their standard starting points and published optima.

Source for every problem: W. Hock and K. Schittkowski, "Test Examples for Nonlinear Programming Codes",
Lecture Notes in Economics and Mathematical Systems 187, Springer, 1981 (problem numbers as there).
Inequalities are written in the NLP convention d(x) <= 0 (the book writes g(x) >= 0, so d = -g).
Optima quoted as closed forms where the book's x* admits one (HS7, HS42, HS52, HS5, HS35, HS76, HS14);
otherwise to the digits the book prints (HS71), which is why the relative tolerance of the tests is 1e-6.
"""

import dataclasses
import functools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from stagejax.nlp import NLP

__all__ = ["PROBLEMS", "Problem", "problem", "shared_nlp", "slsqp"]


@dataclasses.dataclass(frozen=True)
class Problem:
    """One test problem.

    Attributes:
        name: "HS<number>".
        objective, eq, ineq: the NLP functions (eq(x) = 0, ineq(x) <= 0); None where absent.
        lower, upper: bounds or None.
        x0: standard starting point of the book.
        f_star: published optimal objective value.
        x_star: published optimiser (for reference; several problems have other optimisers with f_star).
        active_bounds: indices of variables at a bound at x_star (for the active-set tests).
        active_ineq: indices of inequalities active at x_star.
        kind: "equality", "bounds", "inequality" or "mixed".
    """

    name: str
    objective: Callable
    x0: tuple
    f_star: float
    x_star: tuple
    kind: str
    eq: Callable | None = None
    ineq: Callable | None = None
    lower: tuple | None = None
    upper: tuple | None = None
    active_bounds: tuple = ()
    active_ineq: tuple = ()

    def nlp_arrays(self):
        """(x0, lower, upper) as float64 arrays (bounds None where absent)."""
        lower = None if self.lower is None else jnp.asarray(self.lower, float)
        upper = None if self.upper is None else jnp.asarray(self.upper, float)
        return jnp.asarray(self.x0, float), lower, upper


# ---------------------------------------------------------------------------------------------- equality


def _hs6_f(x):
    return (1 - x[0]) ** 2


def _hs6_c(x):
    return jnp.array([10 * (x[1] - x[0] ** 2)])


def _hs7_f(x):
    return jnp.log(1 + x[0] ** 2) - x[1]


def _hs7_c(x):
    return jnp.array([(1 + x[0] ** 2) ** 2 + x[1] ** 2 - 4])


def _hs9_f(x):
    return jnp.sin(jnp.pi * x[0] / 12) * jnp.cos(jnp.pi * x[1] / 16)


def _hs9_c(x):
    return jnp.array([4 * x[0] - 3 * x[1]])


def _hs26_f(x):
    return (x[0] - x[1]) ** 2 + (x[1] - x[2]) ** 4


def _hs26_c(x):
    return jnp.array([(1 + x[1] ** 2) * x[0] + x[2] ** 4 - 3])


def _hs27_f(x):
    return 0.01 * (x[0] - 1) ** 2 + (x[1] - x[0] ** 2) ** 2


def _hs27_c(x):
    return jnp.array([x[0] + x[2] ** 2 + 1])


def _hs28_f(x):
    return (x[0] + x[1]) ** 2 + (x[1] + x[2]) ** 2


def _hs28_c(x):
    return jnp.array([x[0] + 2 * x[1] + 3 * x[2] - 1])


def _hs39_f(x):
    return -x[0]


def _hs39_c(x):
    return jnp.array([x[1] - x[0] ** 3 - x[2] ** 2, x[0] ** 2 - x[1] - x[3] ** 2])


def _hs40_f(x):
    return -x[0] * x[1] * x[2] * x[3]


def _hs40_c(x):
    return jnp.array([x[0] ** 3 + x[1] ** 2 - 1, x[0] ** 2 * x[3] - x[2], x[3] ** 2 - x[1]])


def _hs42_f(x):
    return (x[0] - 1) ** 2 + (x[1] - 2) ** 2 + (x[2] - 3) ** 2 + (x[3] - 4) ** 2


def _hs42_c(x):
    return jnp.array([x[0] - 2, x[2] ** 2 + x[3] ** 2 - 2])


def _hs48_f(x):
    return (x[0] - 1) ** 2 + (x[1] - x[2]) ** 2 + (x[3] - x[4]) ** 2


def _hs48_c(x):
    return jnp.array([x[0] + x[1] + x[2] + x[3] + x[4] - 5, x[2] - 2 * (x[3] + x[4]) + 3])


def _hs49_f(x):
    return (x[0] - x[1]) ** 2 + (x[2] - 1) ** 2 + (x[3] - 1) ** 4 + (x[4] - 1) ** 6


def _hs49_c(x):
    return jnp.array([x[0] + x[1] + x[2] + 4 * x[3] - 7, x[2] + 5 * x[4] - 6])


def _hs50_f(x):
    return (x[0] - x[1]) ** 2 + (x[1] - x[2]) ** 2 + (x[2] - x[3]) ** 4 + (x[3] - x[4]) ** 4


def _hs50_c(x):
    return jnp.array(
        [x[0] + 2 * x[1] + 3 * x[2] - 6, x[1] + 2 * x[2] + 3 * x[3] - 6, x[2] + 2 * x[3] + 3 * x[4] - 6]
    )


def _hs51_f(x):
    return (x[0] - x[1]) ** 2 + (x[1] + x[2] - 2) ** 2 + (x[3] - 1) ** 2 + (x[4] - 1) ** 2


def _hs51_c(x):
    return jnp.array([x[0] + 3 * x[1] - 4, x[2] + x[3] - 2 * x[4], x[1] - x[4]])


def _hs52_f(x):
    return (4 * x[0] - x[1]) ** 2 + (x[1] + x[2] - 2) ** 2 + (x[3] - 1) ** 2 + (x[4] - 1) ** 2


def _hs52_c(x):
    return jnp.array([x[0] + 3 * x[1], x[2] + x[3] - 2 * x[4], x[1] - x[4]])


# ----------------------------------------------------------------------------------- bounds / inequalities


def _hs3_f(x):
    return x[1] + 1e-5 * (x[1] - x[0]) ** 2


def _hs4_f(x):
    return (x[0] + 1) ** 3 / 3 + x[1]


def _hs5_f(x):
    return jnp.sin(x[0] + x[1]) + (x[0] - x[1]) ** 2 - 1.5 * x[0] + 2.5 * x[1] + 1


def _hs10_f(x):
    return x[0] - x[1]


def _hs10_d(x):
    return jnp.array([-(-3 * x[0] ** 2 + 2 * x[0] * x[1] - x[1] ** 2 + 1)])


def _hs12_f(x):
    return 0.5 * x[0] ** 2 + x[1] ** 2 - x[0] * x[1] - 7 * x[0] - 7 * x[1]


def _hs12_d(x):
    return jnp.array([-(25 - 4 * x[0] ** 2 - x[1] ** 2)])


def _hs14_f(x):
    return (x[0] - 2) ** 2 + (x[1] - 1) ** 2


def _hs14_c(x):
    return jnp.array([x[0] - 2 * x[1] + 1])


def _hs14_d(x):
    return jnp.array([-(-(x[0] ** 2) / 4 - x[1] ** 2 + 1)])


def _hs21_f(x):
    return 0.01 * x[0] ** 2 + x[1] ** 2 - 100


def _hs21_d(x):
    return jnp.array([-(10 * x[0] - x[1] - 10)])


def _hs35_f(x):
    return (
        9
        - 8 * x[0]
        - 6 * x[1]
        - 4 * x[2]
        + 2 * x[0] ** 2
        + 2 * x[1] ** 2
        + x[2] ** 2
        + 2 * x[0] * x[1]
        + 2 * x[0] * x[2]
    )


def _hs35_d(x):
    return jnp.array([-(3 - x[0] - x[1] - 2 * x[2])])


def _hs43_f(x):
    return x[0] ** 2 + x[1] ** 2 + 2 * x[2] ** 2 + x[3] ** 2 - 5 * x[0] - 5 * x[1] - 21 * x[2] + 7 * x[3]


def _hs43_d(x):
    return -jnp.array(
        [
            8 - x[0] ** 2 - x[1] ** 2 - x[2] ** 2 - x[3] ** 2 - x[0] + x[1] - x[2] + x[3],
            10 - x[0] ** 2 - 2 * x[1] ** 2 - x[2] ** 2 - 2 * x[3] ** 2 + x[0] + x[3],
            5 - 2 * x[0] ** 2 - x[1] ** 2 - x[2] ** 2 - 2 * x[0] + x[1] + x[3],
        ]
    )


def _hs71_f(x):
    return x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2]


def _hs71_c(x):
    return jnp.array([x[0] ** 2 + x[1] ** 2 + x[2] ** 2 + x[3] ** 2 - 40])


def _hs71_d(x):
    return jnp.array([25 - x[0] * x[1] * x[2] * x[3]])


def _hs76_f(x):
    return (
        x[0] ** 2
        + 0.5 * x[1] ** 2
        + x[2] ** 2
        + 0.5 * x[3] ** 2
        - x[0] * x[2]
        + x[2] * x[3]
        - x[0]
        - 3 * x[1]
        + x[2]
        - x[3]
    )


def _hs76_d(x):
    return -jnp.array(
        [
            5 - x[0] - 2 * x[1] - x[2] - x[3],
            4 - 3 * x[0] - x[1] - 2 * x[2] + x[3],
            x[1] + 4 * x[2] - 1.5,
        ]
    )


_S2, _S3, _S7 = math.sqrt(2.0), math.sqrt(3.0), math.sqrt(7.0)

PROBLEMS: tuple[Problem, ...] = (
    # ---- equality constraints only
    Problem("HS6", _hs6_f, (-1.2, 1.0), 0.0, (1.0, 1.0), "equality", eq=_hs6_c),
    Problem("HS7", _hs7_f, (2.0, 2.0), -_S3, (0.0, _S3), "equality", eq=_hs7_c),
    Problem("HS9", _hs9_f, (0.0, 0.0), -0.5, (-3.0, -4.0), "equality", eq=_hs9_c),
    Problem("HS26", _hs26_f, (-2.6, 2.0, 2.0), 0.0, (1.0, 1.0, 1.0), "equality", eq=_hs26_c),
    Problem("HS27", _hs27_f, (2.0, 2.0, 2.0), 0.04, (-1.0, 1.0, 0.0), "equality", eq=_hs27_c),
    Problem("HS28", _hs28_f, (-4.0, 1.0, 1.0), 0.0, (0.5, -0.5, 0.5), "equality", eq=_hs28_c),
    Problem("HS39", _hs39_f, (2.0, 2.0, 2.0, 2.0), -1.0, (1.0, 1.0, 0.0, 0.0), "equality", eq=_hs39_c),
    Problem(
        "HS40",
        _hs40_f,
        (0.8, 0.8, 0.8, 0.8),
        -0.25,
        (2 ** (-1 / 3), 2 ** (-1 / 2), 2 ** (-11 / 12), 2 ** (-1 / 4)),
        "equality",
        eq=_hs40_c,
    ),
    Problem(
        "HS42",
        _hs42_f,
        (1.0, 1.0, 1.0, 1.0),
        28 - 10 * _S2,
        (2.0, 2.0, 0.6 * _S2, 0.8 * _S2),
        "equality",
        eq=_hs42_c,
    ),
    Problem("HS48", _hs48_f, (3.0, 5.0, -3.0, 2.0, -2.0), 0.0, (1.0,) * 5, "equality", eq=_hs48_c),
    Problem("HS49", _hs49_f, (10.0, 7.0, 2.0, -3.0, 0.8), 0.0, (1.0,) * 5, "equality", eq=_hs49_c),
    Problem("HS50", _hs50_f, (35.0, -31.0, 11.0, 5.0, -5.0), 0.0, (1.0,) * 5, "equality", eq=_hs50_c),
    Problem("HS51", _hs51_f, (2.5, 0.5, 2.0, -1.0, 0.5), 0.0, (1.0,) * 5, "equality", eq=_hs51_c),
    Problem(
        "HS52",
        _hs52_f,
        (2.0,) * 5,
        1859 / 349,
        (-33 / 349, 11 / 349, 180 / 349, -158 / 349, 11 / 349),
        "equality",
        eq=_hs52_c,
    ),
    # ---- bounds only
    Problem("HS3", _hs3_f, (10.0, 1.0), 0.0, (0.0, 0.0), "bounds", lower=(-np.inf, 0.0), active_bounds=(1,)),
    Problem(
        "HS4", _hs4_f, (1.125, 0.125), 8 / 3, (1.0, 0.0), "bounds", lower=(1.0, 0.0), active_bounds=(0, 1)
    ),
    Problem(
        "HS5",
        _hs5_f,
        (0.0, 0.0),
        -_S3 / 2 - math.pi / 3,
        (0.5 - math.pi / 3, -0.5 - math.pi / 3),
        "bounds",
        lower=(-1.5, -3.0),
        upper=(4.0, 3.0),
    ),
    # ---- inequalities (with or without bounds)
    Problem("HS10", _hs10_f, (-10.0, 10.0), -1.0, (0.0, 1.0), "inequality", ineq=_hs10_d, active_ineq=(0,)),
    Problem("HS12", _hs12_f, (0.0, 0.0), -30.0, (2.0, 3.0), "inequality", ineq=_hs12_d, active_ineq=(0,)),
    Problem(
        "HS21",
        _hs21_f,
        (-1.0, -1.0),
        -99.96,
        (2.0, 0.0),
        "inequality",
        ineq=_hs21_d,
        lower=(2.0, -50.0),
        upper=(50.0, 50.0),
        active_bounds=(0,),
    ),
    Problem(
        "HS35",
        _hs35_f,
        (0.5, 0.5, 0.5),
        1 / 9,
        (4 / 3, 7 / 9, 4 / 9),
        "inequality",
        ineq=_hs35_d,
        lower=(0.0, 0.0, 0.0),
        active_ineq=(0,),
    ),
    Problem(
        "HS43",
        _hs43_f,
        (0.0, 0.0, 0.0, 0.0),
        -44.0,
        (0.0, 1.0, 2.0, -1.0),
        "inequality",
        ineq=_hs43_d,
        active_ineq=(0, 2),
    ),
    Problem(
        "HS76",
        _hs76_f,
        (0.5, 0.5, 0.5, 0.5),
        -103 / 22,
        (3 / 11, 23 / 11, 0.0, 6 / 11),
        "inequality",
        ineq=_hs76_d,
        lower=(0.0, 0.0, 0.0, 0.0),
        active_bounds=(2,),
        active_ineq=(0,),
    ),
    # ---- mixed: equalities, inequalities and bounds
    Problem(
        "HS14",
        _hs14_f,
        (2.0, 2.0),
        9 - 2.875 * _S7,
        (0.5 * (_S7 - 1), 0.25 * (_S7 + 1)),
        "mixed",
        eq=_hs14_c,
        ineq=_hs14_d,
        active_ineq=(0,),
    ),
    Problem(
        "HS71",
        _hs71_f,
        (1.0, 5.0, 5.0, 1.0),
        17.0140173,
        (1.0, 4.7429994, 3.8211503, 1.3794082),
        "mixed",
        eq=_hs71_c,
        ineq=_hs71_d,
        lower=(1.0,) * 4,
        upper=(5.0,) * 4,
        active_bounds=(0,),
        active_ineq=(0,),
    ),
)


def problem(name: str) -> Problem:
    """The problem called `name` ("HS71")."""
    for p in PROBLEMS:
        if p.name == name:
            return p
    raise ValueError(f"unknown problem {name!r}; known: {[p.name for p in PROBLEMS]}")


@functools.cache
def _scipy_functions(p: Problem):
    """Jitted numpy-facing objective, gradient and constraints of `p` (cached: jit compiles once)."""

    def numpy_fn(f):
        jf = jax.jit(f)
        return lambda x: np.asarray(jf(jnp.asarray(x)), dtype=float)

    def minus_ineq(x):
        return -p.ineq(x)

    constraints = []
    if p.eq is not None:
        constraints.append({"type": "eq", "fun": numpy_fn(p.eq), "jac": numpy_fn(jax.jacfwd(p.eq))})
    if p.ineq is not None:
        # scipy's convention is fun(x) >= 0.
        constraints.append(
            {"type": "ineq", "fun": numpy_fn(minus_ineq), "jac": numpy_fn(jax.jacfwd(minus_ineq))}
        )
    f = numpy_fn(p.objective)
    return (lambda x: float(f(x))), numpy_fn(jax.grad(p.objective)), constraints


def slsqp(p: Problem, tol: float = 1e-12, maxiter: int = 500):
    """Solve `p` with scipy's SLSQP from the same start, with jitted jax gradients and Jacobians.

    Returns:
        scipy's OptimizeResult.
    """
    from scipy.optimize import Bounds, minimize

    x0, lower, upper = p.nlp_arrays()
    n = x0.shape[0]
    objective, gradient, constraints = _scipy_functions(p)
    bounds = None
    if lower is not None or upper is not None:
        lo = np.full(n, -np.inf) if lower is None else np.asarray(lower)
        hi = np.full(n, np.inf) if upper is None else np.asarray(upper)
        bounds = Bounds(lo, hi)
    return minimize(
        objective,
        np.asarray(x0),
        jac=gradient,
        method="SLSQP",
        bounds=bounds,
        constraints=constraints,
        options={"ftol": tol, "maxiter": maxiter},
    )


class _Dispatch(eqx.Module):
    """Calls functions[index](x); index is an array, so problems of one shape share a compiled solve."""

    index: jax.Array
    functions: tuple = eqx.field(static=True)

    def __call__(self, x):
        return jax.lax.switch(self.index, self.functions, x)


def _signature(p: Problem):
    x0 = jnp.asarray(p.x0, float)
    me = 0 if p.eq is None else jax.eval_shape(p.eq, x0).shape[0]
    mi = 0 if p.ineq is None else jax.eval_shape(p.ineq, x0).shape[0]
    return x0.shape[0], me, mi


def shared_nlp(p: Problem):
    """`p` as an NLP whose compiled ESGRA solve is shared by all problems with the same (n, m_e, m_i).

    Compiling the solver dominates the test time (a compile costs far more than a solve), so the
    problems of one shape are dispatched by an array index inside one program (`lax.switch`), with
    infinite bounds where a problem has none.

    Returns:
        (nlp, x0).
    """
    group = [q for q in PROBLEMS if _signature(q) == _signature(p)]
    index = jnp.asarray(group.index(p))
    n, me, mi = _signature(p)

    def dispatch(attr):
        if getattr(p, attr) is None:
            return None
        return _Dispatch(index, tuple(getattr(q, attr) for q in group))

    x0, lower, upper = p.nlp_arrays()
    return (
        NLP(
            _Dispatch(index, tuple(q.objective for q in group)),
            eq=dispatch("eq"),
            ineq=dispatch("ineq"),
            lower=jnp.full(n, -jnp.inf) if lower is None else lower,
            upper=jnp.full(n, jnp.inf) if upper is None else upper,
        ),
        x0,
    )
